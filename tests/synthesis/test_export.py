"""Generated C: compiled with the system compiler here and compared with the Python controllers.

Each export is compiled under ``-std=c99 -Wall -Wextra -Werror -pedantic -O2`` together
with a small harness that reads commands from stdin and prints the step's
results, so one process answers a whole batch of states.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path
from string import Template

import numpy as np
import pytest

from deadbeat.errors import ExportError
from deadbeat.models import DiscreteModel, load_model
from deadbeat.synthesis import (
    CountsController,
    LinearFeedback,
    deadbeat_gain,
    deadbeat_sequence,
    export_c,
    min_time_sequence,
    round_half_away,
)

STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
F32 = 2.0**-24  # unit roundoff of IEEE single precision
MOVES = ([-30.0, -10.0, 0.0, 0.0], [-3000.0, -1000.0, 0.0, 0.0])

# ----------------------------------------------------------------------------- harness
_HARNESS = Template(r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "$P.h"

#define MAXTOK 256

int main(void) {
    static char line[65536];
    while (fgets(line, sizeof line, stdin)) {
        char *tok[MAXTOK];
        int nt = 0, i, rc = 0;
        char *t = strtok(line, " \t\r\n");
        while (t && nt < MAXTOK) { tok[nt++] = t; t = strtok(NULL, " \t\r\n"); }
        if (nt == 0) continue;
        if (tok[0][0] == 'S') {
            $REAL x[${P}_NX], u[${P}_NU];
            for (i = 0; i < ${P}_NX; ++i) x[i] = ($REAL)strtod(tok[1 + i], NULL);
            rc = ${P}_step(x, u);
            printf("%d", rc);
            for (i = 0; i < ${P}_NU; ++i) printf(" $FMT", (double)u[i]);
            printf("\n");
        } else if (tok[0][0] == 'Z') {
            ${P}_reset();
            printf("ok\n");
#ifdef ${P}_NPOS
        } else if (tok[0][0] == 'R') {
            int32_t c[${P}_NPOS], d[${P}_NU];
            for (i = 0; i < ${P}_NPOS; ++i) c[i] = (int32_t)strtol(tok[1 + i], NULL, 10);
            rc = ${P}_rig_step(c, d);
            printf("%d", rc);
            for (i = 0; i < ${P}_NU; ++i) printf(" %ld", (long)d[i]);
            printf("\n");
        } else if (tok[0][0] == 'A') {
            $REAL a[${P}_NPOS];
            for (i = 0; i < ${P}_NPOS; ++i) a[i] = ($REAL)strtod(tok[1 + i], NULL);
            ${P}_rig_set_aim(a);
            printf("ok\n");
        } else if (tok[0][0] == 'Q') {
            ${P}_rig_reset();
            printf("ok\n");
#endif
#ifdef ${P}_HAS_STATUS
        } else if (tok[0][0] == 'T') {
            printf("%d %d %d %d\n", ${P}_status(), ${P}_horizon(), ${P}_solves(),
                   ${P}_iterations());
#endif
        } else {
            printf("?\n");
        }
        fflush(stdout);
    }
    return 0;
}
""")


@pytest.fixture(scope="module")
def cc() -> str:
    """The system C compiler; the test is skipped, saying so, only where there is none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    pytest.skip("no C compiler on this machine (looked for $CC, cc, gcc, clang)")


def _run(cmd: list[str]) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, f"compile failed: {' '.join(cmd)}\n{proc.stdout}{proc.stderr}"
    assert not proc.stderr.strip(), f"compiler diagnostics: {proc.stderr}"


def build_harness(result, cc: str, workdir: Path) -> Path:
    P = result.prefix
    src = workdir / f"harness_{P}.c"
    src.write_text(_HARNESS.substitute(
        P=P, REAL="float" if result.use_float else "double",
        FMT="%.9g" if result.use_float else "%.17g"))
    exe = workdir / f"harness_{P}"
    _run([cc, *STRICT, "-I", str(result.out_dir), str(result.source), str(src), "-o", str(exe),
          "-lm"])
    return exe


def build_example(result, cc: str, workdir: Path) -> Path:
    P, d = result.prefix, result.out_dir
    exe = workdir / f"example_{P}"
    _run([cc, *STRICT, "-I", str(d), str(d / f"{P}.c"), str(d / f"{P}_plant.c"),
          str(d / "example_main.c"), "-o", str(exe), "-lm"])
    return exe


def drive(exe: Path, lines: list[str]) -> list[list[str]]:
    proc = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True,
                          text=True, check=True, timeout=120)
    out = [line.split() for line in proc.stdout.splitlines()]
    assert len(out) == len(lines)
    return out


def c_steps(exe: Path, X) -> tuple[np.ndarray, np.ndarray]:
    """``NAME_step`` on each row of ``X`` (after one reset): return codes, commands."""
    lines = ["Z"] + ["S " + " ".join(repr(float(v)) for v in x) for x in np.atleast_2d(X)]
    out = drive(exe, lines)[1:]
    return (np.array([int(r[0]) for r in out]),
            np.array([[float(v) for v in r[1:]] for r in out]))


def run_example(exe: Path, nsteps: int, x0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``example_main``: states (nsteps+1, n), commands (nsteps, m), return codes."""
    proc = subprocess.run([str(exe), str(nsteps), *[repr(float(v)) for v in x0]],
                          capture_output=True, text=True, check=True, timeout=120)
    rows = [line.split() for line in proc.stdout.splitlines() if not line.startswith("#")]
    n = len(x0)
    X = np.array([[float(v) for v in r[1:1 + n]] for r in rows])
    U = np.array([[float(v) for v in r[1 + n:-1]] for r in rows[:-1]])
    return X, U, np.array([int(r[-1]) for r in rows[:-1]])


def dot_bound(G: np.ndarray, X: np.ndarray, unit: float) -> np.ndarray:
    """Rounding bound of ``G x`` summed in order: ``(n + 1) unit |G| |x|`` (x rounded too)."""
    n = G.shape[1]
    return (n + 1) * unit * (np.abs(X) @ np.abs(G).T)


@pytest.fixture(scope="module")
def experiment() -> DiscreteModel:
    return load_model("experiment")


def _states(model, rng, count=300) -> np.ndarray:
    """Errors from 1e-3 to 1e4 counts in each state, and the deadbeat trajectories of the moves."""
    X = rng.normal(size=(count, model.n)) * 10.0 ** rng.uniform(-3, 4, size=(count, model.n))
    G = deadbeat_gain(model.A, model.B).G
    traj = []
    for x0 in MOVES:
        x = np.array(x0)
        for _ in range(6):
            traj.append(x[None])
            x = model.A @ x + model.B @ (G @ x)
    return np.vstack([X, *traj])


# ----------------------------------------------------------------------------- deadbeat
@pytest.mark.parametrize("limited", [True, False], ids=["umax1300", "unlimited"])
def test_deadbeat_step_matches_python_law_to_1e12(experiment, tmp_path, cc, limited):
    model = experiment if limited else experiment.replace(meta={"name": "experiment"})
    r = export_c(model, out_dir=tmp_path / "out")
    assert (r.umax is not None) == limited
    exe = build_harness(r, cc, tmp_path)
    X = _states(model, np.random.default_rng(7))
    rc, U = c_steps(exe, X)
    law = LinearFeedback(deadbeat_gain(model.A, model.B).G, umax=r.umax)
    want = np.array([law.make_step(x) for x in X])
    assert np.all(rc == 0)
    np.testing.assert_array_equal(r.gain, law.G)
    np.testing.assert_allclose(U, want, rtol=1e-12, atol=0)
    # casadi's straight-line code sums G_ij x_j in state order: exactly that, bit for bit
    in_order = np.array([[sum((g * v for g, v in zip(row, x, strict=True)), 0.0)
                          for row in law.G] for x in X])
    if law.umax is not None:
        in_order = np.clip(in_order, -law.umax, law.umax)
    np.testing.assert_array_equal(U, in_order)
    if limited:
        assert np.max(np.abs(U)) == 1300.0 and np.any(np.abs(want) < 1300)


def test_deadbeat_float_variant_to_float_precision(experiment, tmp_path, cc):
    r = export_c(experiment, out_dir=tmp_path / "out", use_float=True, prefix="db32")
    text = r.header.read_text()
    assert "double" not in text
    assert "int db32_step(const float x[db32_NX], float u[db32_NU]);" in text
    assert "double" not in r.source.read_text().split("end of casadi code")[1].replace(
        "(double)", "")
    exe = build_harness(r, cc, tmp_path)
    X = _states(experiment, np.random.default_rng(8))
    rc, U = c_steps(exe, X)
    G = r.gain
    exact = np.clip(X @ G.T, -1300, 1300)
    assert np.all(rc == 0)
    assert np.all(np.abs(U - exact) <= dot_bound(G, X, F32) + F32 * np.abs(exact))
    # and it really is single precision: some commands differ from the double law
    assert np.any(U != exact)


def test_deadbeat_example_settles_in_index_steps_unsaturated(experiment, tmp_path, cc):
    # the paper's 0.3/0.1-count request, with a limit it never reaches: 4 steps to zero
    x0 = [-0.3, -0.1, 0.0, 0.0]
    r = export_c(experiment, out_dir=tmp_path / "out", x0=x0, umax=1e9)
    X, U, rc = run_example(build_example(r, cc, tmp_path), 6, x0)
    model_X = experiment.simulate(x0, U)
    assert np.all(rc == 0)
    np.testing.assert_allclose(X, model_X, rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(U)) < 1e4
    assert np.all(np.abs(X[4:]) < 1e-9) and np.max(np.abs(X[3])) > 1e-3


def test_nonfinite_error_gives_zero_command_and_code(experiment, tmp_path, cc):
    r = export_c(experiment, out_dir=tmp_path / "out")
    exe = build_harness(r, cc, tmp_path)
    rc, U = c_steps(exe, [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [1, 0, 0, 0]])
    assert rc.tolist() == [1, 1, 0]
    assert U[:2].tolist() == [[0.0], [0.0]] and U[2, 0] == pytest.approx(r.gain[0, 0])


def test_makefile_builds_and_runs_the_example(experiment, tmp_path, cc):
    if shutil.which("make") is None:
        pytest.skip("no make on this machine")
    r = export_c(experiment, out_dir=tmp_path / "out", x0=[-30, -10, 0, 0])
    proc = subprocess.run(["make", "-s", f"CC={cc}", "run"], cwd=r.out_dir, capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln and not ln.startswith("#")]
    assert len(lines) == 61 and lines[0].split()[1:5] == ["-30", "-10", "0", "0"]
    assert (r.out_dir / f"lib{r.prefix}.a").exists()


# ----------------------------------------------------------------------------- sequence
@pytest.mark.parametrize("x0", MOVES, ids=["30-10", "3000-1000"])
def test_min_time_sequence_tables_reach_the_target(experiment, tmp_path, cc, x0):
    seq = min_time_sequence(experiment, x0, umax=1300)
    r = export_c(experiment, controller="sequence", x0=x0, out_dir=tmp_path / "out")
    assert r.table.shape == (seq.steps, 1) and seq.steps == {-30.0: 13, -3000.0: 55}[x0[0]]
    np.testing.assert_array_equal(r.table, np.clip(seq.U, -1300, 1300))
    exe = build_harness(r, cc, tmp_path)
    rc, U = c_steps(exe, np.zeros((seq.steps + 3, 4)))
    assert np.all(rc == 0)
    np.testing.assert_array_equal(U[: seq.steps], r.table)  # const tables round-trip exactly
    assert np.all(U[seq.steps:] == 0)
    X, Ue, _ = run_example(build_example(r, cc, tmp_path), seq.steps + 2, x0)
    np.testing.assert_array_equal(Ue[: seq.steps], r.table)
    assert np.max(np.abs(X[seq.steps])) < 1e-8 * np.max(np.abs(x0))
    assert np.max(np.abs(X[seq.steps - 1])) > 0.1


def test_sequence_reset_index_and_float(experiment, tmp_path, cc):
    seq = deadbeat_sequence(experiment, [-0.3, -0.1, 0, 0])
    r = export_c(experiment, controller="sequence", x0=[-0.3, -0.1, 0, 0], umax=1e6,
                 method="deadbeat", out_dir=tmp_path / "out", use_float=True, prefix="seq")
    exe = build_harness(r, cc, tmp_path)
    out = drive(exe, ["S 0 0 0 0", "S 0 0 0 0", "Z", "S 0 0 0 0"])
    first = np.array([float(out[0][1]), float(out[1][1]), float(out[3][1])])
    np.testing.assert_allclose(first, [seq.U[0, 0], seq.U[1, 0], seq.U[0, 0]], rtol=F32)
    assert "#define seq_STEPS 4" in r.header.read_text()


def test_sequence_exceeding_umax_is_refused(experiment, tmp_path):
    with pytest.raises(ExportError, match="peaks at .* umax.*min-time"):
        export_c(experiment, controller="sequence", x0=[-30, -10, 0, 0], method="deadbeat",
                 out_dir=tmp_path / "out")
    with pytest.raises(ExportError, match="needs x0"):
        export_c(experiment, controller="sequence", out_dir=tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- rig step
def _logged_move(tmp_path, model, controller, duration=1.0):
    """A verification move on the simulated rig (backlash, stiction, saturation) by the
    hardware layer's procedure, logged as it runs: its DAC column is the Python rig
    controller's output, sample by sample."""
    from deadbeat.hardware import SimRig, move
    from deadbeat.models import read_log

    path = tmp_path / f"{controller}.csv"
    with SimRig(seed=3) as rig:
        res = move(rig, model, target=[3000, 1000], controller=controller, duration=duration,
                   log=path, stop_when_settled=False)
    log = read_log(path)
    samples = round(duration / model.dt)
    assert res.reason == "done" and log.rows == samples + 1  # the samples, then the stop row
    return log, res


@pytest.mark.parametrize("use_float", [False, True], ids=["double", "float"])
@pytest.mark.parametrize("law", ["deadbeat", "pd"])
def test_rig_step_reproduces_python_rig_controller_on_a_logged_run(experiment, tmp_path, cc,
                                                                  use_float, law):
    # the hardware layer's deadbeat move is u = G e limited only by the DAC (-2048..2047),
    # the paper's Fig. 9, so the clamp is exercised at both ends; its PD move (0.5 on the
    # motor error, 3 on its difference) stays inside, so rounding is exercised every sample
    log, res = _logged_move(tmp_path, experiment, law)
    G = np.array(res.meta["gains"])
    counts = log.select(["motor", "load"]).astype(np.int64)
    logged = log.column("dac").astype(np.int64)[:-1]
    assert np.ptp(counts[:, 0]) > 1000  # a real move
    if law == "pd":
        assert np.all(np.abs(logged) < 2047) and len(np.unique(logged)) > 50
    else:  # bang-bang on the asymmetric DAC range
        assert {-2048, 2047} <= set(logged.tolist())
    r = export_c(experiment, gain=G, umax=np.inf, out_dir=tmp_path / "out", use_float=use_float)
    assert r.rig and r.umax is None and r.target.tolist() == [0.0, 0.0]
    assert np.array_equal(r.gain, G)
    if law == "deadbeat":
        np.testing.assert_array_equal(G, deadbeat_gain(experiment.A, experiment.B).G)
    exe = build_harness(r, cc, tmp_path)
    lines = ["A 3000 1000", "Q"] + [f"R {c[0]} {c[1]}" for c in counts[:-1]]
    out = drive(exe, lines)[2:]
    rc = np.array([int(o[0]) for o in out])
    dac = np.array([int(o[1]) for o in out])
    assert np.all(rc == 0)
    if not use_float:
        np.testing.assert_array_equal(dac, logged)  # sample by sample, exactly
    else:
        # single precision moves G x by at most its rounding bound: a DAC count or two
        ref = CountsController(LinearFeedback(G), target=[3000, 1000])
        states = np.array([(ref.step(c), ref.state)[1] for c in counts[:-1]])
        slack = dot_bound(G, states, F32)[:, 0]
        assert np.all(np.abs(dac - logged) <= np.ceil(slack))


def test_rig_step_of_the_saturating_controller_on_a_logged_run(experiment, tmp_path, cc):
    # the hardware layer's saturating move (its own terminal horizon, plain minimum-norm
    # terminal law, umax 1300) on SimRig: backlash and stiction make the model wrong, so the
    # controller gallops and bisects its horizon and takes its fallbacks; the C must follow
    from deadbeat.synthesis import SaturatingController

    log, res = _logged_move(tmp_path, experiment, "saturating", duration=1.0)
    meta = res.meta
    ctrl = SaturatingController(experiment, umax=meta["umax"], mode=meta["mode"],
                                terminal_horizon=meta["terminal_horizon"], uncertainty=None)
    np.testing.assert_array_equal(ctrl.terminal_gain, meta["terminal_gain"])
    counts = log.select(["motor", "load"]).astype(np.int64)
    logged = log.column("dac").astype(np.int64)[:-1]
    assert np.sum(np.abs(logged) < 1300) > 20 and np.max(np.abs(logged)) == 1300
    assert len(logged) == 200
    r = export_c(experiment, controller="saturating", umax=1300, saturating=ctrl,
                 out_dir=tmp_path / "out")
    exe = build_harness(r, cc, tmp_path)
    out = drive(exe, ["A 3000 1000", "Q"] + [f"R {c[0]} {c[1]}" for c in counts[:-1]])[2:]
    assert all(o[0] == "0" for o in out)
    np.testing.assert_array_equal([int(o[1]) for o in out], logged)


def test_rig_step_rounds_half_away_and_clamps(experiment, tmp_path, cc):
    # a gain that makes exact ties: u = 0.5 * (p1 - aim1)
    G = np.array([[0.5, 0.0, 0.0, 0.0]])
    model = experiment
    r = export_c(model, gain=G, out_dir=tmp_path / "out", umax=2000.7)
    exe = build_harness(r, cc, tmp_path)
    counts = [[5, 0], [-5, 0], [1, 0], [-1, 0], [7000, 0], [-7000, 0], [3999, 0], [4003, 0]]
    ref = CountsController(LinearFeedback(G, umax=2000.7), target=[0, 0])
    want = [int(ref.step(c)[0]) for c in counts]
    out = drive(exe, ["Q"] + [f"R {a} {b}" for a, b in counts])[1:]
    got = [int(o[1]) for o in out]
    assert got == want == [3, -3, 1, -1, 2000, -2000, 2000, 2000]
    assert [round_half_away(v) for v in (0.5, -0.5, 1.5, 2.5)] == [1.0, -1.0, 2.0, 3.0]


def test_rig_step_first_sample_is_at_rest_and_differences_after(experiment, tmp_path, cc):
    G = np.array([[0.0, 0.0, 1.0, 10.0]])  # only the differences
    r = export_c(experiment, gain=G, out_dir=tmp_path / "out")
    exe = build_harness(r, cc, tmp_path)
    out = drive(exe, ["Q", "R 100 50", "R 103 49", "R 103 49", "Q", "R 7 7"])
    assert [int(o[1]) for o in out[1:4]] == [0, 3 - 10, 0] and int(out[5][1]) == 0


def test_rig_step_needs_positions_and_differences(tmp_path):
    odd = DiscreteModel(np.diag([0.5, 0.6, 0.7]), np.ones((3, 1)), 0.01, meta={"name": "odd"})
    with pytest.raises(ExportError, match="positions then their one-sample differences"):
        export_c(odd, out_dir=tmp_path / "o", rig=True)
    assert not export_c(odd, out_dir=tmp_path / "o").rig  # not a counts model: no rig step


# ----------------------------------------------------------------------------- names, limits
def test_hostile_model_and_state_names_give_valid_harmless_c(experiment, tmp_path, cc):
    evil = 'x; system("rm -rf /")'
    model = experiment.replace(
        states=("*/ #include <stdio.h> /*", "a\\\nb", "??/", "load`"),
        inputs=('"); abort(); ("',),
        meta={**experiment.meta, "name": evil, "state_definition": "*/ int evil; /*"},
    )
    r = export_c(model, out_dir=tmp_path / "out", prefix=evil)
    assert r.prefix == "x_system_rm_rf"
    assert {p.parent for p in r.files} == {tmp_path / "out"}
    for path in r.files:
        text = path.read_text()
        for bad in ('system("', "*/ #include", "*/ int evil", "??/", '"); abort', "\\\n"):
            assert bad not in text, (path.name, bad)
        if path.suffix in (".c", ".h"):
            # outside comments, none of the names' text is left (comments cannot be closed
            # early: the strict build below would flag a nested /*)
            code = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
            for word in ("system", "rm -rf", "abort", "evil"):
                assert word not in code.replace("x_system_rm_rf", ""), (path.name, word)
    exe = build_harness(r, cc, tmp_path)
    build_example(r, cc, tmp_path)
    rc, U = c_steps(exe, [[-30, -10, 0, 0]])
    assert rc[0] == 0 and U[0, 0] == -1300.0


@pytest.mark.parametrize(
    ("prefix", "match"),
    [("!!!", "no ASCII letter or digit"), ("", "no ASCII letter or digit"),
     ("θ", "no ASCII letter or digit"), ("math", "clashes with the C standard header"),
     ("example_main", "clashes with a generated file"), ("a" * 49, "at most 48"),
     (3, "must be a string")],
)
def test_prefixes_that_cannot_be_sanitized_are_refused(experiment, tmp_path, prefix, match):
    with pytest.raises(ExportError, match=match):
        export_c(experiment, out_dir=tmp_path / "out", prefix=prefix)
    assert not (tmp_path / "out").exists()


def test_prefix_is_sanitized_into_an_identifier(experiment, tmp_path):
    for given, want in [("../../etc/passwd", "etc_passwd"), ("9lives", "m_9lives"),
                        ("int", "m_int"), ("my ctl", "my_ctl")]:
        r = export_c(experiment, out_dir=tmp_path / want, prefix=given)
        assert r.prefix == want and r.header.exists() and r.header.parent == tmp_path / want


def test_huge_dimensions_nonfinite_and_bad_limits_are_refused(experiment, tmp_path):
    big = DiscreteModel(np.eye(65) * 0.5, np.ones((65, 1)), 0.01)
    with pytest.raises(ExportError, match="65 states; export_c writes at most 64"):
        export_c(big, out_dir=tmp_path / "o")
    wide = DiscreteModel(np.eye(2) * 0.5, np.ones((2, 17)), 0.01)
    with pytest.raises(ExportError, match="17 inputs; export_c writes at most 16"):
        export_c(wide, out_dir=tmp_path / "o")
    G = np.array([[1.0, np.nan, 0.0, 0.0]])
    with pytest.raises(ExportError, match=r"gain must be finite, got nan at \[0, 1\]"):
        export_c(experiment, gain=G, out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="gain must be 1x4"):
        export_c(experiment, gain=[[1.0, 2.0]], out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="umax must be positive and finite"):
        export_c(experiment, umax=[np.nan], out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match=r"meta\['dac_limit'\] must be positive and finite"):
        export_c(experiment.replace(meta={"dac_limit": np.inf}), out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="umax must be positive and finite"):
        export_c(experiment, umax=-1, out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="x0 must be finite"):
        export_c(experiment, x0=[np.nan, 0, 0, 0], out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="x0 must have 4 numbers"):
        export_c(experiment, x0=[1, 2], out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="controller must be one of deadbeat, saturating"):
        export_c(experiment, controller="pid", out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="mode must be one of"):
        export_c(experiment, controller="saturating", mode="fast", out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="saturating controller needs umax"):
        export_c(experiment, controller="saturating", umax=np.inf, out_dir=tmp_path / "o")
    with pytest.raises(ExportError, match="model must be a DiscreteModel"):
        export_c("experiment", out_dir=tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_existing_files_need_force_and_nothing_is_half_written(experiment, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    mine = out / "README.md"
    mine.write_text("my notes\n")
    with pytest.raises(FileExistsError, match="README.md; pass --force"):
        export_c(experiment, out_dir=out)
    assert mine.read_text() == "my notes\n" and sorted(p.name for p in out.iterdir()) == [
        "README.md"]
    r = export_c(experiment, out_dir=out, force=True)
    assert "deadbeat state feedback" in mine.read_text() and len(r.files) == 7


def test_result_and_header_state_the_fixed_api(experiment, tmp_path):
    r = export_c(experiment, out_dir=tmp_path / "out")
    h = r.header.read_text()
    for line in ("#define deadbeat_controller_NX 4", "#define deadbeat_controller_NU 1",
                 "#define deadbeat_controller_DT 0.005",
                 "int deadbeat_controller_step(const double x[deadbeat_controller_NX], "
                 "double u[deadbeat_controller_NU]);"):
        assert line in h
    readme = (r.out_dir / "README.md").read_text()
    for fact in ("0.005 s", "`motor`", "motor_diff", "encoder counts", "u = G x", "K = -G",
                 "1300"):
        assert fact in readme
    assert r.functions[:2] == ("deadbeat_controller_step", "deadbeat_controller_reset")
    assert "malloc" not in r.source.read_text() and "calloc" not in r.source.read_text()


# ----------------------------------------------------------------------------- plant step
_PLANT_HARNESS = Template(r"""
#include <stdio.h>
#include <stdlib.h>
#include "${P}_plant.h"

int main(void) {
    $REAL x[${P}_NX], u[${P}_NU], xn[${P}_NX];
    double v;
    int i, rc;
    for (;;) {
        for (i = 0; i < ${P}_NX; ++i) { if (scanf("%lf", &v) != 1) return 0; x[i] = ($REAL)v; }
        for (i = 0; i < ${P}_NU; ++i) { if (scanf("%lf", &v) != 1) return 1; u[i] = ($REAL)v; }
        rc = ${P}_plant_step(x, u, xn);
        printf("%d", rc);
        for (i = 0; i < ${P}_NX; ++i) printf(" %.17g", (double)xn[i]);
        printf("\n");
    }
}
""")


def plant_steps(result, cc, workdir, X, U) -> np.ndarray:
    P, d = result.prefix, result.out_dir
    src = workdir / "plant_harness.c"
    src.write_text(_PLANT_HARNESS.substitute(P=P, REAL="float" if result.use_float else "double"))
    exe = workdir / "plant_harness"
    _run([cc, *STRICT, "-I", str(d), str(d / f"{P}_plant.c"), str(src), "-o", str(exe), "-lm"])
    text = "\n".join(" ".join(repr(float(v)) for v in [*x, *u]) for x, u in zip(X, U, strict=True))
    proc = subprocess.run([str(exe)], input=text + "\n", capture_output=True, text=True,
                          check=True, timeout=120)
    rows = [line.split() for line in proc.stdout.splitlines()]
    assert all(r[0] == "0" for r in rows) and len(rows) == len(X)
    return np.array([[float(v) for v in r[1:]] for r in rows])


def test_linear_plant_step_is_the_model(experiment, tmp_path, cc):
    r = export_c(experiment, out_dir=tmp_path / "out")
    rng = np.random.default_rng(2)
    X, U = rng.normal(size=(50, 4)) * 1e3, rng.normal(size=(50, 1)) * 1e3
    got = plant_steps(r, cc, tmp_path, X, U)
    want = X @ experiment.A.T + U @ experiment.B.T
    scale = np.abs(X) @ np.abs(experiment.A).T + np.abs(U) @ np.abs(experiment.B).T
    assert np.all(np.abs(got - want) <= 1e-15 * 8 * scale)


def test_nonlinear_plant_step_matches_the_mechanical_model(tmp_path, cc):
    from deadbeat.models import library_path, load_energy_model

    mech = load_energy_model(library_path("belt-drive"))
    model = mech.to_discrete()
    r = export_c(model, out_dir=tmp_path / "out", mechanical=mech, x0=[0.01, 0, 0, 0])
    assert r.plant == "nonlinear" and not r.rig and r.umax.tolist() == [20.0]
    assert "_X_STAR" in (r.out_dir / f"{r.prefix}_plant.h").read_text()
    rng = np.random.default_rng(4)
    X = mech.equilibrium_state + rng.normal(size=(12, 4)) * [0.05, 0.5, 0.01, 0.5]
    U = mech.holding_input + rng.uniform(-20, 20, size=(12, 1))
    got = plant_steps(r, cc, tmp_path, X, U)
    F = mech.step_function(model.dt)  # CVODES at rtol = atol = 1e-12
    want = np.array([F(x, u).full().ravel() for x, u in zip(X, U, strict=True)])
    # RK4 substeps at h |lambda_max| <= 0.02: ~1e-9 of the state's excursion per sample
    err = np.abs(got - want) / np.max(np.abs(want), axis=0)
    assert np.max(err) < 1e-8, np.max(err)
    # near the endpoint it is the linear model to first order
    dx = np.array([1e-6, 0, 0, 0])
    lin = plant_steps(r, cc, tmp_path, [mech.equilibrium_state + dx], [mech.holding_input])[0]
    np.testing.assert_allclose(lin - mech.equilibrium_state, model.A @ dx, rtol=1e-5, atol=1e-13)
    build_example(r, cc, tmp_path)


def test_identified_models_get_the_rig_step_from_their_differences(experiment, tmp_path):
    ident = experiment.replace(meta={"name": "identified",
                                     "differences": {"motor_diff": "motor", "load_diff": "load"}})
    assert export_c(ident, out_dir=tmp_path / "a").rig
    shuffled = ident.replace(states=("motor", "motor_diff", "load", "load_diff"))
    assert not export_c(shuffled, out_dir=tmp_path / "b").rig
    with pytest.raises(ExportError, match="positions then their one-sample differences in"):
        export_c(shuffled, out_dir=tmp_path / "c", rig=True)


# ----------------------------------------------------------------------------- saturating
STATUS_NAMES = {0: "ok", 1: "min-time", 2: "terminal", 3: "infeasible", 4: "solver-failed"}


class CController:
    """The compiled ``NAME_step`` as a :class:`deadbeat.synthesis.Controller` (through a pipe)."""

    def __init__(self, exe: Path, umax):
        self.proc = subprocess.Popen([str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True)
        self.umax = np.atleast_1d(np.asarray(umax, dtype=float))
        self.status = "ok"
        self.horizon = None
        self.solves = self.iterations = 0

    def _ask(self, line: str) -> list[str]:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return self.proc.stdout.readline().split()

    def reset(self) -> None:
        self._ask("Z")
        self.status = "ok"

    def make_step(self, e) -> np.ndarray:
        out = self._ask("S " + " ".join(repr(float(v)) for v in e))
        assert out[0] == "0"
        status, horizon, self.solves, self.iterations = (int(v) for v in self._ask("T"))
        self.status, self.horizon = STATUS_NAMES[status], horizon or None
        return np.array([float(v) for v in out[1:]])

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


#: The saturating moves compared: the experiment's two, the belt drive's 1 rad, and a
#: two-link-belt error (two inputs with separate limits, 20 and 16 N m).
SATURATING_MOVES = {
    "experiment-30-10": ("experiment", MOVES[0]),
    "experiment-3000-1000": ("experiment", MOVES[1]),
    "belt-drive": ("belt-drive", [-1.0, 0.0, -0.5, 0.0]),
    "two-link-belt": ("two-link-belt", [0.6, -0.9, 0.05, 0.3, -0.4, 1.2, -0.02, 0.5]),
}


@pytest.fixture(scope="module")
def saturating_builds(tmp_path_factory, cc):
    """One export and harness per (model, mode, precision), shared by the saturating tests."""
    from deadbeat.synthesis import SaturatingController

    cache = {}
    controllers = {}

    def python(name: str, mode: str):
        if (name, mode) not in controllers:
            controllers[name, mode] = SaturatingController(load_model(name), mode=mode)
        return controllers[name, mode]

    def get(mode: str, use_float: bool = False, name: str = "experiment"):
        if (name, mode, use_float) not in cache:
            work = tmp_path_factory.mktemp(f"sat-{name}-{mode}-{'f' if use_float else 'd'}")
            ctrl = python(name, mode)
            r = export_c(ctrl.model, controller="saturating", mode=mode, use_float=use_float,
                         out_dir=work / "out", x0=MOVES[1] if name == "experiment" else None,
                         saturating=ctrl)
            cache[name, mode, use_float] = (r, build_harness(r, cc, work), work)
        return cache[name, mode, use_float]

    get.python = python
    return get


def _plants(model):
    """The design model and two plants whose belt mode is 10 % off in frequency."""
    from deadbeat.synthesis._saturating import _mode_family

    family = _mode_family(model, 0.10, 0.0)
    return {"model": model, "belt-10%": model.replace(A=family[0]),
            "belt+10%": model.replace(A=family[-1])}


@pytest.mark.parametrize("mode", ["time-optimal", "robust"])
@pytest.mark.parametrize("move", SATURATING_MOVES)
def test_saturating_step_matches_python_controller(saturating_builds, mode, move):
    # the C is a transcription: fed the Python closed loop's states one after the other
    # (on the model and on plants it does not know), it returns the same commands to 1e-9
    # of umax, and takes the same decisions: status, horizon, horizons tried, iterations
    from deadbeat.analysis import simulate_closed_loop
    from deadbeat.synthesis._dual import NEWTON_ITERATIONS, STEP_ITERATIONS

    name, x0 = SATURATING_MOVES[move]
    r, exe, _ = saturating_builds(mode, name=name)
    py = saturating_builds.python(name, mode)
    model = py.model
    assert r.details["mode"] == mode and np.array_equal(r.umax, py.umax)
    c = CController(exe, py.umax)
    try:
        for plant in _plants(model).values():
            run = simulate_closed_loop(model, py, x0, steps=120, tol=0.5, plant=plant)
            c.reset()
            py.reset()
            for k in range(run.states.shape[0] - 1):
                u = c.make_step(run.states[k])
                want = py.make_step(run.states[k])
                np.testing.assert_allclose(u / py.umax, want / py.umax, rtol=0, atol=1e-9,
                                           err_msg=f"step {k}")
                assert (c.status, c.horizon, c.solves, c.iterations) == (
                    py.status, py.horizon, py.solves, py.iterations), k
                assert c.iterations <= STEP_ITERATIONS + NEWTON_ITERATIONS
    finally:
        c.close()


@pytest.mark.parametrize("mode", ["time-optimal", "robust"])
@pytest.mark.parametrize("x0", MOVES, ids=["30-10", "3000-1000"])
def test_saturating_closed_loop_in_c_keeps_the_presets_settle_times(saturating_builds, mode,
                                                                    x0):
    from deadbeat.analysis import simulate_closed_loop

    model = load_model("experiment")
    _, exe, _ = saturating_builds(mode)
    c = CController(exe, 1300)
    try:
        run = simulate_closed_loop(model, c, x0, steps=150, tol=0.5)
    finally:
        c.close()
    py = simulate_closed_loop(model, saturating_builds.python("experiment", mode), x0,
                              steps=150, tol=0.5)
    assert run.settled_step == py.settled_step and not run.limit_cycle
    assert np.max(np.abs(run.commands)) <= 1300
    if mode == "time-optimal":  # the minimum time (13 and 55 steps) exactly
        assert run.settled_step == {-30.0: 13, -3000.0: 55}[x0[0]]


@pytest.mark.parametrize("mode", ["time-optimal", "robust"])
@pytest.mark.parametrize("x0", MOVES, ids=["30-10", "3000-1000"])
def test_saturating_float_variant_settles_within_a_tenth_of_the_double(saturating_builds,
                                                                       mode, x0):
    # single precision resolves the terminal condition to 1e-5 of the target, not 1e-9, so
    # its horizons may differ at the very edge of reachability; it settles within 1.1 times
    # the double version's steps, on the model and on plants whose belt mode is 10 % off
    from deadbeat.analysis import simulate_closed_loop

    model = load_model("experiment")
    r, exe32, _ = saturating_builds(mode, True)
    _, exe64, _ = saturating_builds(mode, False)
    assert "double" not in r.header.read_text()
    for label, plant in _plants(model).items():
        runs = {}
        for precision, exe in (("double", exe64), ("float", exe32)):
            c = CController(exe, 1300)
            try:
                runs[precision] = simulate_closed_loop(model, c, x0, steps=200, tol=0.5,
                                                       plant=plant)
            finally:
                c.close()
        double, single = runs["double"], runs["float"]
        assert np.max(np.abs(single.commands)) <= 1300
        if double.settled_step is None:  # the deadbeat law under model error: both cycle
            assert mode == "time-optimal" and label != "model"
            continue
        assert single.settled_step is not None and not single.limit_cycle, label
        assert single.settled_step <= 1.1 * double.settled_step, label


@pytest.mark.parametrize("mode", ["time-optimal", "robust"])
def test_saturating_float_variant_on_the_belt_drive(saturating_builds, mode):
    from deadbeat.analysis import simulate_closed_loop

    model = load_model("belt-drive")
    x0 = SATURATING_MOVES["belt-drive"][1]
    settled = {}
    for use_float in (False, True):
        r, exe, _ = saturating_builds(mode, use_float, name="belt-drive")
        assert r.details["gram_condition"] < 1e6
        c = CController(exe, 20.0)
        try:
            run = simulate_closed_loop(model, c, x0, steps=200, tol=1e-3)
        finally:
            c.close()
        settled[use_float] = run.settled_step
    assert settled[True] is not None and settled[True] <= 1.1 * settled[False]


def test_float_export_of_a_model_too_flat_for_single_precision_warns(tmp_path):
    # two-link-belt's reachable sets: Gram condition ~1e9, beyond single precision's reach
    model = load_model("two-link-belt")
    with pytest.warns(UserWarning, match=r"condition number .*e\+0[89].*export in double"):
        r = export_c(model, controller="saturating", use_float=True, out_dir=tmp_path / "f")
    assert r.details["gram_condition"] > 1e8
    assert "too large for single precision" in (r.out_dir / "README.md").read_text()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # double precision: no warning
        export_c(model, controller="saturating", out_dir=tmp_path / "d")


def test_saturating_status_api_and_nonfinite(saturating_builds):
    r, exe, _ = saturating_builds("time-optimal")
    P = r.prefix
    header = r.header.read_text()
    for name in (f"int {P}_status(void);", f"int {P}_horizon(void);",
                 f"int {P}_iterations(void);", f"#define {P}_STATUS_MIN_TIME 1",
                 f"#define {P}_MAX_HORIZON 64"):
        assert name in header
    assert {f"{P}_status", f"{P}_horizon", f"{P}_solves", f"{P}_iterations"} <= set(
        r.functions)
    out = drive(exe, ["Z", "T", "S -30 -10 0 0", "T", "S nan 0 0 0", "T", "Z", "T"])
    assert out[1] == ["0", "0", "0", "0"]                    # after reset: ok, no horizon
    assert out[3][:2] == ["1", "13"] and int(out[3][2]) >= 1  # min-time, 13 steps
    assert out[4] == ["1", "0"] and out[5][0] == "4"         # non-finite: u = 0, solver-failed
    assert out[7] == ["0", "0", "0", "0"]
    # no solver sources: the seven files of every export, nothing else
    assert sorted(p.name for p in r.out_dir.iterdir()) == sorted(
        [f"{P}.c", f"{P}.h", f"{P}_plant.c", f"{P}_plant.h", "example_main.c", "Makefile",
         "README.md"])
    source = r.source.read_text()
    assert "#include" in source and "osqp" not in source.lower()
    for word in ("malloc", "calloc", "realloc", "free("):
        assert word not in source
    assert r.details["step_iterations"] == 60 and r.details["newton_iterations"] == 40
    assert f"#define {P}_STEP_ITERATIONS 60" in source


# ----------------------------------------------------------------------------- documented builds
def _documented_commands(result) -> list[str]:
    """Every build command the folder documents: the README's Build block and the result's."""
    readme = (result.out_dir / "README.md").read_text()
    block = readme.split("## Build", 1)[1].split("```")[1]
    commands = [line.split("#", 1)[0].strip() for line in block.strip().splitlines()]
    return [c for c in commands if c] + [result.build_command]


@pytest.mark.parametrize("use_float", [False, True], ids=["double", "float"])
@pytest.mark.parametrize("controller", ["deadbeat", "saturating", "sequence"])
def test_every_documented_build_command_works_as_printed(experiment, tmp_path, cc, controller,
                                                         use_float):
    # each command of the README's Build block and ExportResult.build_command, run as printed
    # by a shell in a fresh copy of the folder: it succeeds, prints no diagnostic, and leaves
    # a working example_main (make clean: removes what make built)
    if shutil.which("make") is None:
        pytest.skip("no make on this machine")
    r = export_c(experiment, controller=controller, out_dir=tmp_path / "out", x0=MOVES[0],
                 use_float=use_float)
    commands = _documented_commands(r)
    assert commands[:3] == ["make", "make run", "make clean"] and commands[3].startswith("cc ")
    assert r.build_command in commands[3] and "-pedantic" in r.build_command
    env = {**os.environ, "CC": cc}
    for command in commands:
        work = tmp_path / f"copy-{len(list(tmp_path.iterdir()))}"
        shutil.copytree(r.out_dir, work)
        proc = subprocess.run(command, shell=True, cwd=work, capture_output=True, text=True,
                              env=env, timeout=300)
        assert proc.returncode == 0, (command, proc.stderr)
        assert "warning" not in proc.stderr.lower() and "error" not in proc.stderr.lower(), (
            command, proc.stderr)
        if command == "make clean":
            assert sorted(p.name for p in work.iterdir()) == sorted(p.name for p in r.files)
            continue
        if command != "make run":
            rows = subprocess.run(["./example_main", "3"], cwd=work, capture_output=True,
                                  text=True, check=True).stdout.splitlines()
            assert rows[1].split()[1:5] == ["-30", "-10", "0", "0"]
    # and every generated file on its own under the strict flags, with no other option
    for path in r.files:
        if path.suffix == ".c":
            _run([cc, *STRICT, "-c", str(path), "-o", str(tmp_path / (path.stem + ".o"))])


@pytest.mark.parametrize(
    ("prefix", "match"),
    [("casadi", "casadi"), ("casadi_real", "casadi"), ("CASADI_PREFIX", "casadi"),
     ("osqp", None), ("osqp_api_types", None), ("gnumakefile", "a generated file"),
     ("check_harness", None), ("stdint", "C standard header"), ("CON", "device name")],
)
def test_prefixes_that_collide_are_refused_and_others_build(experiment, tmp_path, cc, prefix,
                                                            match):
    # a prefix entering casadi's namespace (its macros casadi_real, casadi_f0, ... and
    # CASADI_*), naming a generated file, a standard header or a device is refused; the names
    # of the solver once bundled (osqp, osqp_api_types) are ordinary prefixes now
    if match is not None:
        with pytest.raises(ExportError, match=match):
            export_c(experiment, controller="saturating", out_dir=tmp_path / "o", prefix=prefix)
        assert not (tmp_path / "o").exists()
        return
    for controller in ("deadbeat", "saturating"):
        r = export_c(experiment, controller=controller, out_dir=tmp_path / controller,
                     prefix=prefix)
        assert r.prefix == prefix
        proc = subprocess.run(r.build_command, shell=True, cwd=r.out_dir, capture_output=True,
                              text=True)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr
