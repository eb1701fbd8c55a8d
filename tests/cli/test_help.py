"""Every command and every option says what it does."""

import typer.main
from typer.testing import CliRunner

from deadbeat.cli import app


def _commands(group, prefix=()):
    # typer's command objects (click's, or typer's vendored copy): groups have .commands
    for name, cmd in group.commands.items():
        yield (*prefix, name), cmd
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, (*prefix, name))


def test_every_command_and_option_has_help():
    root = typer.main.get_command(app)
    missing = []
    names = []
    for path, cmd in _commands(root):
        names.append(" ".join(path))
        if not (cmd.help or cmd.short_help):
            missing.append(f"{' '.join(path)}: no help")
        for p in cmd.params:
            if type(p).__name__.endswith("Option") and not p.help:
                missing.append(f"{' '.join(path)} {p.opts[0]}: no help")
    assert missing == []
    for must in ("derive", "identify", "gains", "sequence", "saturate", "limit-cycle",
                 "robustness", "shaper", "export-c", "rig", "demo", "reproduce", "library",
                 "sweep"):
        assert must in names, must


def test_help_runs_for_every_command():
    runner = CliRunner()
    root = typer.main.get_command(app)
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0 and "reproduce" in result.output
    for path, _ in _commands(root):
        result = runner.invoke(app, [*path, "--help"])
        assert result.exit_code == 0, path
        assert "Usage" in result.output
