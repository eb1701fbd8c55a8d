"""Compile an exported controller folder and check its closed loop against Python.

``check_export`` copies the folder to a scratch directory, builds the example
with the folder's own ``Makefile`` and the system C compiler, runs
``example_main`` from an initial error, and compares every command with the
Python controller driving the same model. It answers with a verdict a report
can print, and says so plainly where no compiler (or ``make``) exists.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import _linear
from ..errors import ExportError
from ._controller import Controller, LinearFeedback

__all__ = ["ExportCheck", "check_export", "find_c_compiler"]

#: Commands must agree to this fraction of the command scale (the largest Python command,
#: or ``umax`` when that is smaller). Both laws agree to rounding: the deadbeat law to 1e-12
#: and better, the saturating controller (the same exact solver in C and Python) to ~1e-11
#: on the library models, so 1e-9 leaves two digits of margin.
COMMAND_RTOL = 1e-9
#: With ``--float`` the C computes in single precision: commands agree to float precision.
COMMAND_RTOL_FLOAT = 1e-4
#: The closed loops settle when every error stays within this fraction of the largest
#: initial error (the shared definition, :data:`deadbeat._linear.SETTLE_FRACTION`); C and
#: Python must settle on the same step.
SETTLE_TOL = _linear.SETTLE_FRACTION


@dataclass(frozen=True)
class ExportCheck:
    """What compiling and running an exported controller showed.

    Attributes
    ----------
    compiled : bool
        Whether the example was built (False: no compiler, see ``reason``).
    ok : bool
        Compiled, ran, every command within ``COMMAND_RTOL`` of Python's, and the C
        closed loop settled on Python's step.
    steps : int
        Samples compared.
    max_command_error : float or None
        Largest ``|u_C - u_Python|`` over the run, relative to the command scale.
    compiler : str or None
    reason : str
        Empty when ``ok``; otherwise what went wrong or why nothing was checked.
    settled_step : int or None
        The step both closed loops settled on (None: not settled within the run).
    max_abs_difference : float or None
        Largest ``|u_C - u_Python|`` in command units.
    """

    compiled: bool
    ok: bool
    steps: int
    max_command_error: float | None
    compiler: str | None
    reason: str = ""
    settled_step: int | None = None
    max_abs_difference: float | None = None

    @property
    def summary(self) -> str:
        """One line for a report."""
        if not self.compiled:
            return f"not compiled: {self.reason}"
        if self.ok:
            settled = ("" if self.settled_step is None
                       else f"; both closed loops settle at step {self.settled_step}")
            return (f"compiled with {Path(self.compiler).name}; {self.steps} steps match "
                    f"Python to {self.max_command_error:.1e} of the command scale{settled}")
        return f"outside tolerance: {self.reason}"


def find_c_compiler() -> str | None:
    """The system C compiler: ``$CC``, then ``cc``, ``gcc``, ``clang`` (None if none)."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _python_run(model, controller: Controller, x0: np.ndarray, steps: int):
    controller.reset()
    return _linear.run_feedback(model.A, model.B, controller.make_step, x0, steps)


_HARNESS = r"""
#include <stdio.h>
#include "@P@.h"
/* Reads one error vector per line, prints the step's return code and command. */
int main(void) {
    @REAL@ x[@P@_NX];
    @REAL@ u[@P@_NU];
    int i;
    for (;;) {
        for (i = 0; i < @P@_NX; ++i) {
            double v;
            if (scanf("%lf", &v) != 1) return 0;
            x[i] = (@REAL@)v;
        }
        printf("%d", @P@_step(x, u));
        for (i = 0; i < @P@_NU; ++i) printf(" %.17g", (double)u[i]);
        printf("\n");
        fflush(stdout);
    }
}
"""


def check_export(result, model, *, reference: Controller | None = None, steps: int = 80,
                 x0=None, cc: str | None = None, timeout: float = 120.0) -> ExportCheck:
    """Build ``result`` with its Makefile and check its step and its closed loop against Python.

    Two checks: the C step, fed the states of the Python closed-loop run one
    after the other (so that warm starts see the same history), returns the
    same commands to ``COMMAND_RTOL`` of the command scale; and the example's own
    closed loop in C settles on the same step as Python's.

    Parameters
    ----------
    result : ExportResult
        What :func:`export_c` wrote (its linear plant step, not a nonlinear one).
    model : DiscreteModel
        The model it was exported from.
    reference : Controller, optional
        The Python controller the C must match. Default: the exported deadbeat law
        ``LinearFeedback(result.gain, umax=result.umax)``; pass the
        :class:`SaturatingController` for a saturating export.
    steps : int
        Closed-loop samples to compare.
    x0 : array_like, optional
        Initial error (default: the export's example ``x0``).
    cc : str, optional
        C compiler (default :func:`find_c_compiler`).
    timeout : float
        Seconds allowed for the build and for each run.

    Returns
    -------
    ExportCheck

    Raises
    ------
    ExportError
        A sequence export (open loop: compare its table instead), a nonlinear
        plant step, or no reference for a saturating export.

    Examples
    --------
    >>> import tempfile
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import check_export, export_c
    >>> m = load_model("experiment")
    >>> r = export_c(m, controller="deadbeat", umax=1300, out_dir=tempfile.mkdtemp())
    >>> check = check_export(r, m, x0=[-30, -10, 0, 0])
    >>> check.ok or not check.compiled
    True
    """
    if result.controller == "sequence":
        raise ExportError("a sequence export is open loop: compare its table, not a feedback run")
    if result.plant != "linear":
        raise ExportError("check_export compares on the linear model; export with the linear "
                          "plant step")
    if reference is None:
        if result.controller != "deadbeat" or result.gain is None:
            raise ExportError(f"a {result.controller} export needs its Python controller as "
                              "reference")
        reference = LinearFeedback(result.gain, umax=result.umax)
    x0 = np.asarray(result.x0 if x0 is None else x0, dtype=float).reshape(-1)
    cc = cc or find_c_compiler()
    if cc is None:
        return ExportCheck(False, False, 0, None, None,
                           "no C compiler on this machine (looked for $CC, cc, gcc, clang)")
    make = shutil.which("make")
    if make is None:
        return ExportCheck(False, False, 0, None, cc, "no make on this machine")
    X_py, U_py = _python_run(model, reference, x0, steps)
    P = result.prefix
    with tempfile.TemporaryDirectory(prefix="deadbeat-check-") as tmp:
        work = Path(tmp) / "build"
        shutil.copytree(result.out_dir, work)
        proc = subprocess.run([make, "-s", f"CC={cc}", "example_main", f"lib{P}.a"], cwd=work,
                              capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0:
            return ExportCheck(False, False, 0, None, cc,
                               "the build failed: " + (proc.stderr or proc.stdout).strip()[-400:])
        real = "float" if result.use_float else "double"
        # a hyphen cannot appear in a prefix: the harness never overwrites an exported file
        (work / "check-harness.c").write_text(_HARNESS.replace("@P@", P).replace("@REAL@", real))
        proc = subprocess.run([cc, "-std=c99", "-O2", "-I.", "check-harness.c", f"lib{P}.a",
                               "-lm", "-o", "check-harness"], cwd=work, capture_output=True,
                              text=True, timeout=timeout)
        if proc.returncode != 0:
            return ExportCheck(False, False, 0, None, cc, "the check harness did not build: "
                               + proc.stderr.strip()[-400:])
        feed = "\n".join(" ".join(repr(float(v)) for v in x) for x in X_py[:-1]) + "\n"
        stepped = subprocess.run([str(work / "check-harness")], input=feed, capture_output=True,
                                 text=True, timeout=timeout)
        loop = subprocess.run([str(work / "example_main"), str(steps),
                               *[repr(float(v)) for v in x0]],
                              capture_output=True, text=True, timeout=timeout)
    for name, run in (("the step harness", stepped), ("example_main", loop)):
        if run.returncode != 0:
            return ExportCheck(True, False, 0, None, cc,
                               f"{name} exited {run.returncode}: {run.stderr.strip()[-200:]}")
    try:
        rows = [line.split() for line in stepped.stdout.splitlines() if line.strip()]
        codes = np.array([int(r[0]) for r in rows])
        U_c = np.array([[float(v) for v in r[1:]] for r in rows])
        n = x0.size
        X_c = np.array([[float(v) for v in line.split()[1:1 + n]]
                        for line in loop.stdout.splitlines()
                        if line.strip() and not line.startswith("#")])
    except (ValueError, IndexError):
        return ExportCheck(True, False, 0, None, cc, "the C printed rows it should not")
    if U_c.shape != U_py.shape:
        return ExportCheck(True, False, len(U_c), None, cc,
                           f"C gave {U_c.shape} commands, Python {U_py.shape}")
    umax = getattr(reference, "umax", None)
    peak = float(np.abs(U_py).max()) if U_py.size else 0.0
    scale = max(1e-300, peak if umax is None else min(float(np.max(umax)), peak))
    err = float(np.abs(U_c - U_py).max() / scale) if U_c.size else 0.0
    rtol = COMMAND_RTOL_FLOAT if result.use_float else COMMAND_RTOL
    if np.any(codes != 0):
        return ExportCheck(True, False, len(U_c), err, cc,
                           f"the step returned {sorted(set(codes.tolist()) - {0})}")
    diff = float(np.abs(U_c - U_py).max()) if U_c.size else 0.0
    if err > rtol:
        return ExportCheck(True, False, len(U_c), err, cc,
                           f"commands differ by {err:.2e} of the command scale ({diff:.3g} "
                           f"in command units; allowed {rtol:g})", max_abs_difference=diff)
    tol = SETTLE_TOL * float(np.max(np.abs(x0)))
    k_py = _linear.settled_step(X_py, tol)
    k_c = _linear.settled_step(X_c[:steps + 1], tol)
    if k_py != k_c:
        return ExportCheck(True, False, len(U_c), err, cc,
                           f"the C closed loop settles at step {k_c}, Python's at {k_py}",
                           max_abs_difference=diff)
    return ExportCheck(True, True, len(U_c), err, cc, settled_step=k_c, max_abs_difference=diff)
