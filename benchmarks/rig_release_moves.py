"""The release controller's moves on the simulated rig (issue 14): ``deadbeat rig move
--controller saturating`` on a model identified from the rig, for several rigs, moves and
starts.

Each rig is identified (``identify_rig``: the drive's grey box, the Coulomb level, the
backlash) and moved by :func:`deadbeat.hardware.move` with the model it found (the belt rows
keep the default rig's model: the belt stiffness the controller believes is 10 % off). The
start is the motor side's place in the backlash (``mid``: mid-gap, the power-up state;
``near``: on the driving flank; ``far``: on the braking flank) and the move's direction.
Printed per move: the settled sample (the rig's judge: 25 counts, 2 counts per sample, 0.25
s), the linear bound and the ratio, the final error of both encoders after the coast, whether
the command was constant after the settled step, the plan (horizon, reversal, crossing) and
the largest time of one sample of the controller (its re-plan).

First the speed of the plan's programs against the study's cvxpy formulation (the baseline,
same process). Run: ``python benchmarks/rig_release_moves.py [RIG ...]`` (a rig name's first
word to run only those rows; about 5 min for all on a 2-core machine; ``--speed``: the timing
alone).
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from deadbeat.hardware import SimRig, load_simrig_config, move
from deadbeat.hardware._rig_control import identify_rig

#: (pulley, load) targets in counts, and where the motor side starts in the gap.
MOVES = [
    ((3000, 1000), "mid"),
    ((3000, 1000), "near"),
    ((3000, 1000), "far"),
    ((-3000, -1000), "mid"),
    ((9000, 3000), "mid"),
    ((6000, 2000), "far"),
    ((15000, 5000), "mid"),
    ((300, 100), "mid"),
]


def configs():
    base = load_simrig_config()
    return [
        ("default", base, None),
        ("friction -30%", replace(base, kinetic_friction_counts=224, static_friction_counts=245),
         None),
        ("friction +30%", replace(base, kinetic_friction_counts=416, static_friction_counts=455),
         None),
        ("belt +10%", replace(base, belt_stiffness=base.belt_stiffness * 1.1), "default"),
        ("belt -10%", replace(base, belt_stiffness=base.belt_stiffness * 0.9), "default"),
        ("backlash 0.25 deg", replace(base, backlash_deg=0.25), None),
        ("backlash 1.0 deg", replace(base, backlash_deg=1.0), None),
    ]


class Timed:
    """The controller with the time of each of its samples recorded."""

    def __init__(self, ctrl):
        self.ctrl, self.times = ctrl, []

    def make_step(self, e):
        t = time.perf_counter()
        u = self.ctrl.make_step(e)
        self.times.append(time.perf_counter() - t)
        return u

    def __getattr__(self, name):
        return getattr(self.ctrl, name)


def place(rig, cfg, start: str, direction: float) -> None:
    """Put the motor side at ``start`` in the gap for a move of the counts' ``direction``."""
    half = 0.5 * math.radians(cfg.backlash_deg)
    forward = direction * cfg.encoder_sign  # the plant's sense of the move
    rig.plant.th_m = rig.plant.th_p + {"mid": 0.0, "near": forward * half,
                                       "far": -forward * half}[start]


def speed(model) -> None:
    """The plan's programs against the study's cvxpy formulation of the same problem
    (``rig_stop_study.plan``, the baseline), in the same process: one schedule's plan, and a
    braking re-plan (the per-sample set-up against a fresh solve)."""
    import warnings

    import rig_stop_study as study

    from deadbeat.synthesis import ReleaseController
    from deadbeat.synthesis import _release as rl
    from deadbeat.synthesis import _release_plan as rp

    warnings.filterwarnings("ignore", module="cvxpy")
    ctrl = ReleaseController(model, umax=1300)
    plan = ctrl.prepare(np.array([-3000.0, -1000.0, 0.0, 0.0]))
    d = ref = ctrl.drive  # the study's Drive is the library's HybridDrive
    opts = {"end_samples": rl.TAIL, "end_torque": rl.TAIL_TORQUE, "end_command": None}
    N, kr, m = plan.steps, plan.reversal, plan.crossing
    umax = 1300.0 - rl.PLAN_RESERVE

    def best(f, n=5):
        times = []
        for _ in range(n):
            t = time.perf_counter()
            out = f()
            times.append(time.perf_counter() - t)
        return min(times), out

    prob = rp.PlanProblem(d, N, kr, m, umax, rl.TAIL, rl.TAIL_TORQUE)
    t_ours, u_ours = best(lambda: rp.solve_plan(prob, plan.start, plan.release,
                                                end_command=None))
    t_ref, u_ref = best(lambda: study.plan(ref, N, kr, m, plan.start, plan.release, umax=umax,
                                           **opts), 3)
    print(f"plan of one schedule (N = {N}): condensed + Clarabel {1e3 * t_ours:.2f} ms, "
          f"cvxpy {1e3 * t_ref:.0f} ms: {t_ref / t_ours:.0f}x "
          f"(commands agree to {np.abs(u_ours - u_ref).max():.1e} DAC counts)")
    k = plan.braking_start
    z = plan.release.copy()
    z[2] -= 400 * ctrl.rad
    z[0], z[1], z[3] = z[2] - d.half_gap, 40 * ctrl.rad / d.dt, 40 * ctrl.rad / d.dt
    z[4] = z[2] / d.rho
    small = rp.PlanProblem(d, N - k, 0, 0, 1300.0, rl.TAIL, rl.TAIL_TORQUE)
    replan = rp.Replan(small, plan.release)
    t_set, u_set = best(lambda: replan.solve(z, -200.0), 20)
    t_fresh, u_fresh = best(lambda: rp.solve_plan(small, z, plan.release, u_start=-200.0,
                                                  end_command=None, soft=True), 20)
    t_cvx, u_cvx = best(lambda: study.plan(ref, N - k, 0, 0, z, plan.release, u_start=-200.0,
                                           soft=True, **opts), 3)
    print(f"braking re-plan ({N - k} samples): set up once {1e3 * t_set:.2f} ms, fresh "
          f"Clarabel {1e3 * t_fresh:.2f} ms ({t_fresh / t_set:.1f}x), cvxpy "
          f"{1e3 * t_cvx:.0f} ms ({t_cvx / t_set:.0f}x); agree to "
          f"{max(np.abs(u_set - u_fresh).max(), np.abs(u_set - u_cvx).max()):.1e} DAC counts")


def main(argv: list[str]) -> int:
    from deadbeat.hardware import _move_controllers as mc

    t0 = time.perf_counter()
    rigs = configs()
    if argv and argv != ["--speed"]:
        rigs = [r for r in rigs if r[0] == "default" or any(r[0].startswith(a) for a in argv)]
    models = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg, model_of in rigs:
            if model_of is None:
                with SimRig(cfg) as rig:
                    models[name] = identify_rig(rig, Path(tmp) / f"{len(models)}.json",
                                                force=True).model
            else:
                models[name] = models[model_of]
    print(f"identified {len(models)} rigs in {time.perf_counter() - t0:.0f} s")
    speed(models["default"])
    if argv == ["--speed"]:
        return 0
    print(f"{'rig':18} {'move':>13} {'start':5} {'settled':>7} {'bound':>5} {'x bound':>7} "
          f"{'pulley':>6} {'load':>5} {'const':>5} {'plan':>10} {'ms/sample':>9}")
    build = mc.Release.build

    timed = {}

    def timed_build(self, model, settings, dt):
        law = build(self, model, settings, dt)
        timed["ctrl"] = Timed(law.controller)
        return mc.MoveLaw(timed["ctrl"], law.schedule, law.meta)

    mc.Release.build = timed_build
    tally = {"moves": 0, "settled": 0, "bound": 0, "within 5": 0, "within 10": 0}
    for name, cfg, _ in rigs:
        for target, start in MOVES:
            with SimRig(cfg) as rig:
                place(rig, cfg, start, math.copysign(1.0, target[0]))
                res = move(rig, models[name], target=target, controller="saturating",
                           duration=3.0)
            ctrl = timed["ctrl"]
            plan = res.meta.get("plan") or {}
            steps = (f"{plan['steps']}/{plan['reversal']}/{plan['crossing']}"
                     if plan.get("release") else plan.get("controller", "-"))
            settled = res.settled_step
            const = (settled is not None
                     and int(np.ptp(res.commands[settled:])) <= 2 if res.commands.size else False)
            ratio = res.times_bound
            print(f"{name:18} {target[0]:>6}/{target[1]:<6} {start:5} {str(settled):>7} "
                  f"{res.bound_steps:>5} {'-' if ratio is None else f'{ratio:.2f}':>7} "
                  f"{res.final_error[0]:6.0f} {res.final_error[1]:5.0f} {str(const):>5} "
                  f"{steps:>10} {1e3 * max(ctrl.times):9.2f}", flush=True)
            if plan.get("release"):
                error = float(np.abs(res.final_error).max())
                tally["moves"] += 1
                tally["settled"] += settled is not None and const
                tally["bound"] += ratio is not None and ratio <= 2.5
                tally["within 5"] += settled is not None and error <= 5
                tally["within 10"] += settled is not None and error <= 10
    print(f"release moves: {tally['moves']}; settled with the command constant "
          f"{tally['settled']}, within 2.5 x bound {tally['bound']}, stopped within 5 counts "
          f"{tally['within 5']}, within 10 {tally['within 10']}; "
          f"total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
