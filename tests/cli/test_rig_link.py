"""The rig commands share one block of link options (``with_rig_link``), listed alike in each."""

from __future__ import annotations

import inspect

import pytest

from deadbeat._cli import hardware as hw

COMMANDS = {"test-run": hw.test_run_cmd, "identify": hw.identify_cmd, "move": hw.move_cmd,
            "session": hw.session_cmd}
LINK = ["port", "config", "dt"]
LOOP = ["realtime", "max_overruns", "timeout", "retries", "watchdog", "top_speed"]


@pytest.mark.parametrize("name", COMMANDS)
def test_the_link_options_stand_where_link_is_and_the_loop_before_force(name):
    params = list(inspect.signature(COMMANDS[name]).parameters)
    assert "link" not in params
    i = params.index("port")
    assert params[i:i + 3] == LINK
    loop = [p for p in LOOP if name != "session" or p != "max_overruns"]
    j = params.index("force")
    assert params[j - len(loop):j] == loop
    for option in LINK + loop:
        assert params.count(option) == 1


def test_the_command_receives_one_rig_link():
    seen = {}

    @hw.with_rig_link
    def probe(name: str = "x", link: hw.RigLink = hw.RIG_LINK, force: bool = False):
        seen.update(name=name, link=link, force=force)

    kwargs = {p: v.default.default if hasattr(v.default, "default") else v.default
              for p, v in inspect.signature(probe).parameters.items()}
    kwargs.update(port="socket://127.0.0.1:1", dt=0.002, max_overruns=7, force=True)
    probe(**kwargs)
    link = seen["link"]
    assert isinstance(link, hw.RigLink) and seen["force"] is True
    assert (link.port, link.dt, link.max_overruns, link.retries) == (
        "socket://127.0.0.1:1", 0.002, 7, hw.RETRIES_OPTION.default)
