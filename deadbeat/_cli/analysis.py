"""``deadbeat saturate``, ``robustness`` and ``limit-cycle``: the saturation analysis commands."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import typer

from ..analysis import MAX_DRAWS, MAX_STEPS
from ..synthesis import MAX_SEQUENCE_STEPS
from .common import (
    CSV_OPTION,
    DT_OPTION,
    FORCE_OPTION,
    JSON_OPTION,
    TRAJECTORY_OPTION,
    BadInput,
    at_most,
    choice,
    cli_errors,
    emit,
    parse_vector,
    progress,
    renamed_option,
    resolve_model,
    trajectory_json,
    write_trajectory_csv,
)

__all__ = ["register", "make_saturating_controller"]

_CONTROLLERS = ("deadbeat", "saturating")
_MODES = ("robust", "time-optimal")


def make_saturating_controller(model, *, umax: float, mode: str,
                               terminal_horizon: int | None):
    """Build ``deadbeat.synthesis.SaturatingController`` for ``--controller saturating``.

    Imported lazily, so the other commands work without it.

    Raises
    ------
    RuntimeError
        The class is not available in this installation.
    """
    try:
        from ..synthesis import SaturatingController
    except ImportError:
        raise RuntimeError(
            "--controller saturating needs deadbeat.synthesis.SaturatingController "
            "(the saturation-aware controller), which this installation does not provide yet"
        ) from None
    return SaturatingController(model, umax=umax, mode=mode, terminal_horizon=terminal_horizon)


def _gain(model):
    from ..synthesis import deadbeat_gain

    return deadbeat_gain(model.A, model.B).G


def _model_limit(model):
    """The input limits the model records (``meta['umax']``, or the rig's ``dac_limit``)."""
    arr = model.recorded_limits()
    if arr is None:
        raise BadInput(
            f"--umax is required: model '{model.name}' records no input limit "
            "(meta 'umax' or 'dac_limit')"
        )
    return arr if model.m > 1 else float(arr[0])


def bracket_digits(lower: float, upper: float) -> int:
    """Significant digits that tell ``lower`` from ``upper`` apart (at least 6).

    One more than the bracket's relative width needs, so that rounding never
    prints both ends alike.

    Examples
    --------
    >>> from deadbeat._cli.analysis import bracket_digits
    >>> bracket_digits(4.7299990, 4.7300037)
    9
    >>> f"{4.7299990:.9g} {4.7300037:.9g}"
    '4.729999 4.7300037'
    """
    width = abs(upper - lower)
    scale = max(abs(upper), abs(lower))
    if width == 0 or scale == 0:
        return 6
    return max(6, math.ceil(math.log10(scale / width)) + 2)


def _run_csv(path, run, model, *, force: bool, meta: dict):
    """Write a :class:`SaturationRun`'s trajectory (``--csv``)."""
    return write_trajectory_csv(path, [(run.states, run.commands, run.statuses)], dt=run.dt,
                                state_names=model.states, input_names=model.inputs,
                                force=force, meta=meta)


def _check_csv(path, force: bool) -> None:
    """Refuse an existing ``--csv`` file before any work (not after a long run)."""
    from pathlib import Path

    if path is not None and Path(path).exists() and not force:
        raise FileExistsError(f"{path} exists; pass --force to overwrite it")


def _positive(value, name: str):
    if value is None:
        return None
    if not math.isfinite(value) or value <= 0:
        raise BadInput(f"{name} must be a positive number, got {value!r}")
    return value


def _run_json(run) -> dict:
    return {
        "settled_step": run.settled_step,
        "limit_cycle": run.limit_cycle,
        "period_samples": run.period_samples,
        "period_s": run.period_s,
        "amplitude": run.amplitude,
        "command_amplitude": run.command_amplitude,
        "peak_command": run.peak_command,
        "outcome": run.outcome,
        "tol": run.tol,
        "steps": run.steps,
        "umax": run.umax,
        "limit": run.umax,
        "statuses": list(run.statuses),
    }


@cli_errors
def saturate(
    model: str = typer.Argument(..., help="Model JSON, energy model .toml, or a built-in name."),
    x0: str = typer.Option(..., "--x0", help="Initial error x(0) - x_target, comma-separated."),
    umax: float = typer.Option(
        None, "--umax",
        help="Saturation level S (every input); default: the limits the model file records.",
    ),
    limit: float = typer.Option(None, "--limit", hidden=True, help="Old name of --umax."),
    controller: str = typer.Option(
        "deadbeat", "--controller",
        help="deadbeat (u = sat(G e)) or saturating (the saturation-aware controller).",
    ),
    mode: str = typer.Option(
        "robust", "--mode", help="Saturating controller mode: robust or time-optimal."
    ),
    horizon: int = typer.Option(None, "--horizon", hidden=True,
                                help="Old name of --terminal-horizon."),
    terminal_horizon: int = typer.Option(
        None, "--terminal-horizon", help="Saturating controller terminal horizon (default: its "
        f"own; at most {MAX_SEQUENCE_STEPS})."
    ),
    plant: str = typer.Option(
        None, "--plant", help="Drive this model instead of the design model (model error)."
    ),
    tol: float = typer.Option(
        None, "--tol", help="Settling tolerance on every error; default 1e-3 * max|x0|."
    ),
    steps: int = typer.Option(1000, "--steps", help=f"Steps to simulate (at most {MAX_STEPS:,}; "
                              "the trajectories must also fit in 1 GiB)."),
    find_onset_: bool = typer.Option(
        False, "--find-onset", help="Search the level below which the loop no longer settles."
    ),
    rtol: float = typer.Option(1e-6, "--rtol", help="Relative precision of --find-onset."),
    certify: bool = typer.Option(
        False, "--certify",
        help="Also prove convergence: the largest alpha with alpha * x0 in a Hu-Lin ellipsoid.",
    ),
    dt: float = DT_OPTION,
    csv: Path = CSV_OPTION,
    trajectory: bool = TRAJECTORY_OPTION,
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Run the saturated closed loop: settling step, limit cycle, its period and amplitude."""
    from ..analysis import (
        bisect_onset,
        certified_region,
        find_onset,
        saturated_deadbeat,
        simulate_closed_loop,
    )

    choice(controller, "--controller", _CONTROLLERS)
    choice(mode, "--mode", _MODES)
    # umax, tol, steps and rtol are checked where they are used (the message names the
    # option); the terminal horizon's cap is the command line's own
    umax = renamed_option(umax, limit, "--umax", "--limit")
    terminal_horizon = renamed_option(terminal_horizon, horizon, "--terminal-horizon", "--horizon")
    if terminal_horizon is not None and terminal_horizon < 1:
        raise BadInput(f"--terminal-horizon must be a positive integer, got {terminal_horizon}")
    at_most(terminal_horizon, "--terminal-horizon", MAX_SEQUENCE_STEPS, "the longest sequence")
    if find_onset_ and (umax is not None or certify):
        raise BadInput("--find-onset searches the level itself; --umax and --certify do not "
                       "apply to it")
    if find_onset_ and (csv is not None or trajectory):
        raise BadInput("--csv and --trajectory give one run's trajectory; --find-onset runs "
                       "many (give the level it finds as --umax to see that run)")
    _check_csv(csv, force)
    m = resolve_model(model, dt)
    e0 = parse_vector(x0, "--x0", m.n)
    p = resolve_model(plant, dt) if plant is not None else None
    G = _gain(m)

    if find_onset_:
        if controller == "deadbeat":
            with progress("onset search (deadbeat)", quiet=as_json) as bar:
                r = find_onset(m, G, e0, rtol=rtol, steps=steps, tol=tol, plant=p,
                               progress=bar.callback)
        else:
            peak = saturated_deadbeat(m, G, e0, steps=steps, tol=tol, plant=p).peak_command
            with progress("onset search (saturating controller)", quiet=as_json) as bar:
                done = 0

                def settles(level: float) -> bool:
                    nonlocal done
                    c = make_saturating_controller(m, umax=level, mode=mode,
                                                   terminal_horizon=terminal_horizon)
                    bar.update(description=f"onset search (saturating): S = {level:,.6g}")
                    run = simulate_closed_loop(
                        m, c, e0, steps=steps, tol=tol, plant=p,
                        progress=lambda k, n: bar.update(done=done + k / n))
                    done += 1
                    return run.settled

                lo, hi = peak * 1e-6, peak * (1 + 1e-12)
                if settles(lo):
                    r = None
                    note = f"the loop settles at every level down to {lo:g}"
                else:
                    r = bisect_onset(settles, lo, hi, rtol=rtol,
                                     progress=lambda k, n: bar.update(total=n))
        if controller == "deadbeat" or r is not None:
            data = {"onset": r.onset, "lower": r.lower, "upper": r.upper, "rtol": r.rtol,
                    "evaluations": r.evaluations, "monotone": r.monotone, "note": r.note}
        else:
            data = {"onset": None, "lower": None, "upper": lo, "rtol": rtol,
                    "evaluations": 1, "monotone": True, "note": note}
        data["controller"] = controller

        def human(con):
            if data["onset"] is None:
                con.print(f"no onset: {data['note']}")
            else:
                d = bracket_digits(data["lower"], data["upper"])
                con.print(
                    f"onset of sustained oscillation: S = {data['onset']:,.{d}g} "
                    f"(settles at {data['upper']:,.{d}g}, not at {data['lower']:,.{d}g}; "
                    f"{data['evaluations']} runs)"
                )

        emit(data, human, as_json)
        return

    if umax is None:
        umax = _model_limit(m)
    if certify and controller != "deadbeat":
        raise BadInput("--certify applies to --controller deadbeat (u = sat(G e))")
    if controller == "deadbeat":
        run = saturated_deadbeat(m, G, e0, umax=umax, steps=steps, tol=tol, plant=p)
    else:
        c = make_saturating_controller(m, umax=umax, mode=mode,
                                       terminal_horizon=terminal_horizon)
        with progress("saturating controller", total=steps, quiet=as_json) as bar:
            run = simulate_closed_loop(m, c, e0, steps=steps, tol=tol, plant=p,
                                       progress=bar.callback)
    data = _run_json(run)
    data["controller"] = controller
    if trajectory:
        data["trajectory"] = trajectory_json(run.states, run.commands, run.dt, run.statuses)
    if csv is not None:
        data["csv"] = _run_csv(csv, run, m, force=force, meta={
            "procedure": "saturate", "model": m.name, "controller": controller,
            "umax": np.atleast_1d(umax).tolist(), "coordinates": "error x - x_target"})
    if certify:
        region = certified_region(m, G, e0, umax=umax)
        data["certified_alpha"] = region.alpha
        data["certified"] = region.alpha >= 1.0

    def human(con):
        level = ", ".join(f"{v:,.6g}" for v in np.atleast_1d(umax))
        con.print(f"{controller} control of {m.name} at limit {level} from x0 = {e0.tolist()}")
        # saturated_deadbeat reports the command requested before the limit (|G e|)
        what = "peak requested command |G e|" if controller == "deadbeat" else "peak command"
        con.print(f"  {what}: {run.peak_command:,.6g}")
        if run.settled:
            con.print(f"  settled at step {run.settled_step} (tol {run.tol:.3g})")
        elif run.limit_cycle:
            con.print(
                f"  limit cycle: period {run.period_samples:.2f} samples ({run.period_s:.4g} s), "
                f"{'requested ' if controller == 'deadbeat' else ''}command swings to "
                f"{float(np.max(run.command_amplitude)):,.6g}"
            )
            con.print(f"  state amplitude: {np.round(run.amplitude, 3).tolist()}")
        else:
            con.print(f"  did not settle in {run.steps} steps: {run.outcome}")
        if certify:
            verdict = "x0 is certified" if data["certified"] else "x0 is not certified"
            con.print(f"  certified region: alpha * x0 converges for alpha <= "
                      f"{data['certified_alpha']:.4g} ({verdict})")
        if csv is not None:
            con.print(f"  trajectory: {data['csv']}", markup=False, highlight=False)

    emit(data, human, as_json)


@cli_errors
def robustness(
    model: str = typer.Argument(..., help="Model JSON, energy model .toml, or a built-in name."),
    x0: str = typer.Option(..., "--x0", help="Initial error, comma-separated."),
    perturb: float = typer.Option(
        ..., "--perturb", help="Largest relative change of each entry of A and B (0.1 = 10%)."
    ),
    draws: int = typer.Option(..., "--draws", help=f"Number of perturbed models (at most "
                              f"{MAX_DRAWS:,}; draws x steps at most 1e8)."),
    seed: int = typer.Option(0, "--seed", help="Random seed, 0 or more (same seed, same "
                             "study)."),
    umax: float = typer.Option(None, "--umax", help="Saturation level (default: none)."),
    limit: float = typer.Option(None, "--limit", hidden=True, help="Old name of --umax."),
    tol: float = typer.Option(None, "--tol", help="Settling tolerance; default 1e-3 * max|x0|."),
    steps: int = typer.Option(1000, "--steps", help=f"Steps to simulate per draw (at most "
                              f"{MAX_STEPS:,})."),
    design: str = typer.Option(
        "nominal", "--design",
        help="nominal: the nominal gain drives each perturbed model; perturbed: a gain "
        "designed on each perturbed model drives the nominal one (the paper's wording).",
    ),
    dt: float = DT_OPTION,
    csv: Path = typer.Option(
        None, "--csv", help="Write two trajectories to this CSV file (a 'run' column): 0 the "
        "nominal loop, 1 the slowest or failed draw."),
    trajectory: bool = typer.Option(
        False, "--trajectory", help="With --json: include those two trajectories."),
    force: bool = FORCE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Deadbeat feedback with a wrong model: extra steps to settle, fraction that fail."""
    from ..analysis import robustness_study

    # umax, tol, design, perturb, draws and steps are checked by robustness_study (the
    # message names the option); the seed's sign is the command line's (numpy's says less)
    umax = renamed_option(umax, limit, "--umax", "--limit")
    if seed < 0:
        raise BadInput(f"--seed must be 0 or more, got {seed}")
    _check_csv(csv, force)
    m = resolve_model(model, dt)
    e0 = parse_vector(x0, "--x0", m.n)
    G = _gain(m)
    with progress(f"robustness study, {draws:,} draws", total=draws, quiet=as_json) as bar:
        r = robustness_study(m, G, e0, perturb=perturb, draws=draws, seed=seed,
                             umax=umax, steps=steps, tol=tol, design=design,
                             progress=bar.callback)
    data = {
        "extra_steps": r.extra_steps,
        "failed_fraction": r.failed_fraction,
        "nominal_settled_step": r.nominal_settled_step,
        "max_extra_steps": r.max_extra_steps,
        "histogram": {str(k): v for k, v in r.histogram().items()},
        "perturb": r.perturb,
        "design": design,
        "draws": r.draws,
        "seed": r.seed,
        "tol": r.tol,
    }
    if csv is not None or trajectory:
        worst, runs = _robustness_runs(m, G, e0, r, umax=umax, steps=steps, design=design)
        if trajectory:
            data["trajectory"] = {
                "nominal": trajectory_json(runs[0].states, runs[0].commands, m.dt),
                "worst": {"draw": worst, **trajectory_json(runs[1].states, runs[1].commands,
                                                           m.dt)},
            }
        if csv is not None:
            data["csv"] = write_trajectory_csv(
                csv, [(run.states, run.commands) for run in runs], dt=m.dt,
                state_names=m.states, input_names=m.inputs, force=force,
                meta={"procedure": "robustness", "model": m.name, "runs": {
                    "0": "nominal", "1": f"draw {worst} (the slowest or failed)"},
                    "perturb": perturb, "seed": seed, "design": design})

    def human(con):
        nominal = ("nominal settles at step " + str(r.nominal_settled_step)
                   if r.nominal_settled_step is not None else
                   f"the nominal loop does not settle within {steps} steps, so no draw's extra "
                   "steps are counted")
        con.print(f"{draws} models with every entry of A, B changed by up to {perturb:.0%} "
                  f"(seed {seed}); {nominal}")
        con.print(f"  failed to settle: {r.failed_fraction:.1%}")
        if r.extra_steps.size:
            q = np.percentile(r.extra_steps, [50, 90])
            con.print(f"  extra steps: median {q[0]:g}, 90th percentile {q[1]:g}, "
                      f"max {r.max_extra_steps}")
        if csv is not None:
            con.print(f"  trajectories: {data['csv']}", markup=False, highlight=False)

    emit(data, human, as_json)


def _robustness_runs(m, G, e0, r, *, umax, steps: int, design: str):
    """The nominal run and the slowest (or a failed) draw's run, re-simulated."""
    from ..analysis import perturbed_models, saturated_deadbeat
    from ..synthesis import deadbeat_gain

    tol = r.tol
    nominal = saturated_deadbeat(m, G, e0, umax=umax, steps=steps, tol=tol)
    settled = np.asarray(r.settled_steps)
    worst = int(np.argmax(np.where(settled < 0, np.iinfo(int).max, settled)))
    Ap, Bp = perturbed_models(m, perturb=r.perturb, draws=r.draws, seed=r.seed)
    if design == "nominal":
        plant = m.replace(A=Ap[worst], B=Bp[worst])
        run = saturated_deadbeat(m, G, e0, umax=umax, steps=steps, tol=tol, plant=plant)
    else:
        from ..errors import NotControllableError

        try:
            Gw = deadbeat_gain(Ap[worst], Bp[worst]).G
        except NotControllableError:
            Gw = np.zeros_like(G)
        run = saturated_deadbeat(m, Gw, e0, umax=umax, steps=steps, tol=tol)
    return worst, (nominal, run)


@cli_errors
def limit_cycle(
    model: str = typer.Argument(..., help="Model JSON, energy model .toml, or a built-in name."),
    channel: int = typer.Option(
        None, "--channel", help="Saturating input (others linear); default: each in turn."
    ),
    umax: float = typer.Option(
        None, "--umax", help="With --x0: simulate at this level and name the candidate it finds."
    ),
    limit: float = typer.Option(None, "--limit", hidden=True, help="Old name of --umax."),
    x0: str = typer.Option(None, "--x0", help="With --umax: initial error, comma-separated."),
    dt: float = DT_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Describing-function limit-cycle candidates, each judged stable or not."""
    from ..analysis import limit_cycle_candidates, matching_candidate, saturated_deadbeat

    umax = _positive(renamed_option(umax, limit, "--umax", "--limit"), "--umax")
    if (umax is None) != (x0 is None):
        raise BadInput("--umax and --x0 go together (they set up the simulation to compare)")
    m = resolve_model(model, dt)
    if channel is not None and not (0 <= channel < m.m):
        raise BadInput(f"--channel must be an input index in 0..{m.m - 1}, got {channel}")
    G = _gain(m)
    cands = limit_cycle_candidates(m, G, channel=channel)
    rows = [
        {
            "omega_N": c.omega_N, "omega": c.omega, "period_s": c.period_s,
            "period_samples": c.period_samples, "DF": c.DF, "amplitude_ratio": c.amplitude_ratio,
            "stable": c.stable, "re_L": c.re_L, "loeb_slope": c.loeb_slope, "nyquist": c.nyquist,
            "channel": c.channel, "simulated_period_samples": c.simulated_period_samples,
            "attracting": c.attracting,
        }
        for c in cands
    ]
    data: dict = {"candidates": rows}
    if umax is not None:
        e0 = parse_vector(x0, "--x0", m.n)
        run = saturated_deadbeat(m, G, e0, umax=umax)
        match = matching_candidate(cands, run)
        data["simulation"] = {
            "limit_cycle": run.limit_cycle, "period_samples": run.period_samples,
            "settled_step": run.settled_step,
            "matches": None if match is None else cands.index(match),
        }

    def human(con):
        if not cands:
            con.print("no limit-cycle candidate (no real crossing with L >= 1)")
        for i, c in enumerate(cands):
            where = "Nyquist z = -1" if c.nyquist else f"w_N = {c.omega_N:.6g}"
            con.print(
                f"[{i}] {where}: w = {c.omega:.4g} rad/s, period {c.period_s:.4g} s "
                f"({c.period_samples:.2f} samples), L = {c.re_L:.6g}, DF = {c.DF:.4g}, "
                f"M/S = {c.amplitude_ratio:.4g}, {'stable' if c.stable else 'unstable'} (Loeb)"
                + ("" if c.attracting is None else
                   "; a simulation started on it settles into it" if c.attracting else
                   "; a simulation started on it leaves it")
            )
        if "simulation" in data:
            s = data["simulation"]
            if s["limit_cycle"]:
                which = "none" if s["matches"] is None else f"candidate [{s['matches']}]"
                con.print(f"simulation: limit cycle of {s['period_samples']:.2f} samples, "
                          f"matches {which}")
            else:
                con.print(f"simulation: no limit cycle (settled at step {s['settled_step']})")

    emit(data, human, as_json)


def register(app: typer.Typer) -> None:
    """Add ``saturate``, ``robustness`` and ``limit-cycle`` to the ``deadbeat`` command."""
    app.command("saturate")(saturate)
    app.command("robustness")(robustness)
    app.command("limit-cycle")(limit_cycle)
