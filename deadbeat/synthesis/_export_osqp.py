"""The saturating controller as C: its fixed-structure QP by OSQP code generation.

:class:`SaturatingController` (``_saturating``) solves one QP of fixed structure
per solve (:class:`SaturatingQP`): the horizon and the error enter only through
the bound vectors ``l, u``. The export generates that QP with OSQP's code
generator (embedded mode 2, so that the iteration-based rho adaptation of the
Python solver runs on the board too; the data are OSQP's own scaled and factored
workspace, from the same setup as the Python controller's) and writes, around
it, the controller's logic in C: the terminal-law admission test, the horizon
search (previous horizon minus one, gallop, bisection), the receding warm start
(previous plan shifted by one sample), and the fallbacks. The small linear maps
(terminal law, its predicted path, the first dynamics block) are casadi-generated.

This is a transcription of ``SaturatingController.make_step``, not a second
design: every number comes from the Python controller object, and the tests
compare the two step by step.

OSQP's embedded code has no solution polishing (a reduced KKT solve after ADMM).
In its place the C polishes exactly for this QP's structure: for a horizon ``N``
whose ADMM solve converged, the minimum-norm bounded sequence reaching the target
is ``v = clip(M' mu)`` with ``n`` terminal multipliers ``mu``; Newton steps on
``mu`` from the ADMM active set give it to rounding (each an ``n x n`` Cholesky
solve). Both the command and the feasibility test read the polished sequence, as
the Python controller reads OSQP's polished one, so the C agrees with the exact QP
solution to rounding and with the Python controller to the Python solver's accuracy.
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from string import Template

import numpy as np

from ..errors import ExportError
from ._export_names import c_array, c_number

__all__ = ["SaturatingParts", "saturating_parts", "OSQP_WARNING_FLAGS"]

#: Flags for OSQP's generated sources (third-party code): the same strict set as the
#: controller's own files, minus the five warnings OSQP 1.x's embedded sources trigger
#: (unused static helpers and debug parameters, a missing ``owned`` field initializer in
#: the workspace, two style warnings). Not ``-Werror``: a future OSQP may add others.
OSQP_WARNING_FLAGS = (
    "-std=c99", "-O2", "-Wall", "-Wextra", "-Wno-unused-function", "-Wno-unused-parameter",
    "-Wno-missing-field-initializers", "-Wno-parentheses", "-Wno-empty-body",
)

#: ADMM tolerances of the generated solver: the Python controller's (``OSQP_SETTINGS``) in
#: double precision, so that both run the same iterations to the same feasibility decisions;
#: in single precision ADMM cannot resolve residuals much below a few float epsilons.
C_EPS_FLOAT = 3e-2
#: Settings of the generated solver that differ from the Python controller's (none: the C
#: changes only when termination is checked, see :data:`WARM_CHECKED_ITERATIONS`).
C_OSQP_OVERRIDES: dict = {}
#: A warm-started solve checks termination at each of its first this many iterations (a
#: warm step converges in a few), then at the Python solver's interval: about 4x faster
#: steps on the board, while a long solve does not pay a check per iteration.
WARM_CHECKED_ITERATIONS = 25
#: Newton iterations of the exact polish at most (each fixes the active set further; the
#: ADMM solution's active set is usually right, so one or two are the rule).
POLISH_ITERS = 20
#: An entry of the ADMM solution within this of a bound starts the polish bounded.
POLISH_BOUND_TOL = 1e-6
#: The polished sequence is kept when it meets the terminal condition to this, relative to
#: ``max(1, |r|)`` (scaled units; the QP's feasibility tolerance is 1e-4), and every bound;
#: otherwise the ADMM solution is. In single precision: a few hundred float epsilons.
POLISH_RESIDUAL_TOL = 1e-9
POLISH_RESIDUAL_TOL_FLOAT = 1e-4

_STATUS_CODES = {
    "ok": 0,
    "min-time": 1,
    "terminal": 2,
    "infeasible": 3,
    "solver-failed": 4,
}


@dataclass(frozen=True)
class SaturatingParts:
    """What ``export_c`` splices into the folder for the saturating controller."""

    body: str
    header: str
    readme: str
    files: Mapping[str, bytes]
    make: Mapping[str, str]
    details: Mapping[str, object]
    casadi_functions: tuple = field(default_factory=tuple)


def _controller(model, umax, mode, controller):
    from ._saturating import SaturatingController

    if controller is None:
        try:
            return SaturatingController(model, umax=umax, mode=mode)
        except ValueError as exc:  # a bad mode, a model that is not controllable
            raise ExportError(f"no saturating controller for this model: {exc}") from exc
    if not isinstance(controller, SaturatingController):
        raise ExportError(
            f"saturating must be a SaturatingController, got {type(controller).__name__}"
        )
    if controller.model.n != model.n or controller.model.m != model.m or not (
        np.array_equal(controller.model.A, model.A) and np.array_equal(controller.model.B, model.B)
    ):
        raise ExportError("the SaturatingController was designed on another model")
    if not np.array_equal(controller.umax, umax):
        raise ExportError(
            f"the SaturatingController has umax {controller.umax.tolist()}, not {umax.tolist()}"
        )
    return controller


def _osqp_code(qp, prefix: str, use_float: bool) -> dict[str, bytes]:
    """OSQP's generated folder for ``qp`` (embedded mode 2), as relative path -> bytes."""
    import osqp

    from . import _saturating as sat

    settings = dict(qp.settings)
    settings.update(
        polishing=False,  # not in OSQP's embedded code: the exact polish below instead
        max_iter=int(sat.PROBE_ITERATIONS),  # a chunk; the C loops up to the budget
        verbose=False,
    )
    settings.update(C_OSQP_OVERRIDES)
    if use_float:
        settings.update(eps_abs=max(settings.get("eps_abs", C_EPS_FLOAT), C_EPS_FLOAT),
                        eps_rel=max(settings.get("eps_rel", C_EPS_FLOAT), C_EPS_FLOAT))
    solver = osqp.OSQP()
    lo, hi = qp.bounds(np.zeros(qp.n), qp.horizon)
    solver.setup(qp.P, qp.q, qp.Acon, lo, hi, **settings)
    files: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "osqp"
        solver.codegen(str(folder), parameters="matrices", extension_name=None,
                       prefix=f"{prefix}_qp_", use_float=use_float, force_rewrite=True)
        for path in sorted(folder.rglob("*")):
            if not path.is_file():
                continue
            rel = path.relative_to(folder).as_posix()
            if rel in ("Makefile", "emosqp.c") or not rel.endswith((".c", ".h")):
                continue
            files[f"osqp/{rel}"] = path.read_bytes()
    if f"osqp/{prefix}_qp_workspace.c" not in files:
        raise ExportError("OSQP code generation did not write the workspace")
    return files


_HEADER = """
/* The saturating controller's status after each ${P}_step (${P}_status). */
#define ${P}_HAS_STATUS 1
#define ${P}_STATUS_OK 0            /* reset, no step yet */
#define ${P}_STATUS_MIN_TIME 1      /* receding-horizon minimum-time step (QP) */
#define ${P}_STATUS_TERMINAL 2      /* the linear terminal law, unsaturated on its path */
#define ${P}_STATUS_INFEASIBLE 3    /* fallback: target beyond ${P}_MAX_HORIZON, best reduction */
#define ${P}_STATUS_SOLVER_FAILED 4 /* fallback: QP failed; shifted plan or saturated law */
#define ${P}_MAX_HORIZON $H
int ${P}_status(void);
int ${P}_horizon(void); /* the last minimum-time horizon N (0 in the terminal phase) */
int ${P}_solves(void);  /* QP solves in the last step */
"""

_BODY = """
/* ---- the saturating controller (deadbeat.synthesis.SaturatingController, $MODE) ---- */
#include "osqp.h"
#include "${P}_qp_workspace.h"

#define ${P}_NZ $NZ              /* QP variables  [v(0..H-1), w(1..H), s] */
#define ${P}_NC $NC              /* QP constraints */
#define ${P}_FEAS_TOL $FEAS      /* terminal slack that certifies reachability */
#define ${P}_PATH_DECAY $DECAY    /* terminal path followed until it decays by this */
#define ${P}_BOUND_RTOL $RTOL    /* slack on |K x| <= umax (rounding) */
#define ${P}_CERT_RTOL $CERT     /* margin of an infeasibility certificate */
#define ${P}_PROBE $PROBE         /* OSQP iterations between two certificate tries */
#define ${P}_BUDGET $BUDGET      /* OSQP iterations per horizon at most */
#define ${P}_CHECK $CHECK_COLD          /* OSQP termination check interval (the Python solver's) */
#define ${P}_WARM_ITERS $WARM     /* first iterations of a warm solve, checked every iteration */
#define ${P}_PATH_LIMIT $LIMIT   /* samples of the terminal path checked at most */
#define ${P}_NILPOTENT $NIL      /* the terminal law reaches zero in NX samples */
#define ${P}_SOLVER (&${P}_qp_solver)

static const $REAL ${P}_umax[${P}_NU] = {
$UMAX
};
static const $REAL ${P}_xscale[${P}_NX] = {
$XSCALE
};

static int ${P}_status_v = ${P}_STATUS_OK;
static int ${P}_horizon_v = 0;     /* 0: none */
static int ${P}_solves_v = 0;
static int ${P}_in_terminal = 0;
static int ${P}_have_plan = 0;
static int ${P}_have_warm = 0;
static int ${P}_have_best = 0;
static int ${P}_best_steps = 0;
static int ${P}_failed = 0;
static OSQPFloat ${P}_plan[${P}_MAX_HORIZON * ${P}_NU];
static OSQPFloat ${P}_warm_x[${P}_NZ];
static OSQPFloat ${P}_warm_y[${P}_NC];
static OSQPFloat ${P}_best_x[${P}_NZ];
static OSQPFloat ${P}_best_y[${P}_NC];
static OSQPFloat ${P}_lo[${P}_NC];
static OSQPFloat ${P}_hi[${P}_NC];
static OSQPFloat ${P}_rhs[${P}_NX]; /* the first dynamics block: As e / x_scale */
static OSQPFloat ${P}_v_new[${P}_MAX_HORIZON * ${P}_NU];
static OSQPFloat ${P}_cand[${P}_NZ]; /* the current solve's (polished) solution */
static OSQPFloat ${P}_w0[${P}_NX];   /* e / x_scale of the current step */

int ${P}_status(void) {
    return ${P}_status_v;
}

int ${P}_horizon(void) {
    return ${P}_horizon_v;
}

int ${P}_solves(void) {
    return ${P}_solves_v;
}

void ${P}_reset(void) {
    ${P}_status_v = ${P}_STATUS_OK;
    ${P}_horizon_v = 0;
    ${P}_solves_v = 0;
    ${P}_in_terminal = 0;
    ${P}_have_plan = 0;
    ${P}_have_warm = 0;
}

/* casadi-generated linear maps, called with stack work arrays */
typedef int (*${P}_cg_fn)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *,
                          int);

static void ${P}_call1(${P}_cg_fn f, const casadi_real *in, casadi_real *out1,
                       casadi_real *out2) {
    const casadi_real *arg[$SZARG];
    casadi_real *res[$SZRES];
    casadi_int iw[$SZIW];
    casadi_real w[$SZW];
    arg[0] = in;
    res[0] = out1;
    res[1] = out2;
    (void)f(arg, res, iw, w, 0);
}

static $REAL ${P}_maxabs(const $REAL *v, int n) {
    $REAL a = 0;
    int i;
    for (i = 0; i < n; ++i) {
        if (fabs(v[i]) > a) {
            a = ($REAL)fabs(v[i]);
        }
    }
    return a;
}

static void ${P}_saturate($REAL u[${P}_NU]) {
    int j;
    for (j = 0; j < ${P}_NU; ++j) {
        if (u[j] > ${P}_umax[j]) {
            u[j] = ${P}_umax[j];
        } else if (u[j] < -${P}_umax[j]) {
            u[j] = -${P}_umax[j];
        }
    }
}

/* Whether the terminal law stays within umax along its predicted path from e. */
static int ${P}_admissible(const $REAL e[${P}_NX]) {
    $REAL x[${P}_NX], kx[${P}_NU], xn[${P}_NX], start;
    int i, k;
    for (i = 0; i < ${P}_NX; ++i) {
        x[i] = e[i] / ${P}_xscale[i];
    }
    start = ${P}_maxabs(x, ${P}_NX);
    if (start == 0) {
        return 1;
    }
    for (k = 0; k < ${P}_PATH_LIMIT; ++k) {
        ${P}_call1(${P}_cg_path, x, kx, xn);
        if (${P}_maxabs(kx, ${P}_NU) > 1 + ${P}_BOUND_RTOL) {
            return 0;
        }
        for (i = 0; i < ${P}_NX; ++i) {
            x[i] = xn[i];
        }
        if (${P}_maxabs(x, ${P}_NX) <= ${P}_PATH_DECAY * start) {
            return 1;
        }
    }
    return ${P}_NILPOTENT;
}

/* The bound vectors for horizon steps (SaturatingQP.bounds). */
static void ${P}_bounds(int steps) {
    const int H = ${P}_MAX_HORIZON, n = ${P}_NX, m = ${P}_NU;
    int i, o;
    for (i = 0; i < H * n; ++i) {
        ${P}_lo[i] = 0;
        ${P}_hi[i] = 0;
    }
    for (i = 0; i < n; ++i) {
        ${P}_lo[i] = ${P}_rhs[i];
        ${P}_hi[i] = ${P}_rhs[i];
    }
    o = H * n;
    for (i = 0; i < H * m; ++i) {
        ${P}_lo[o + i] = i < steps * m ? -1 : 0;
        ${P}_hi[o + i] = i < steps * m ? 1 : 0;
    }
    o += H * m;
    for (i = 0; i < 2 * H * n; ++i) {
        ${P}_lo[o + i] = -OSQP_INFTY;
        ${P}_hi[o + i] = OSQP_INFTY;
    }
    for (i = 0; i < n; ++i) {
        ${P}_hi[o + (steps - 1) * n + i] = 0;          /* w(N) - s <= 0 */
        ${P}_lo[o + H * n + (steps - 1) * n + i] = 0;  /* w(N) + s >= 0 */
    }
    o += 2 * H * n;
    ${P}_lo[o] = 0;
    ${P}_hi[o] = OSQP_INFTY;
}

/* ---- exact polish ----------------------------------------------------------------
 * OSQP's embedded code stops at the ADMM solution. For a feasible horizon N the QP is
 * min 1/2 |v|^2 subject to M v = r, |v| <= 1, with M = [As^(N-1) Bs, ..., Bs] and
 * r = -As^N w(0): its solution is v = clip(M' mu) with n multipliers mu solving
 * M clip(M' mu) = r. Starting from the ADMM solution's active set, Newton steps on mu
 * (each one n x n Cholesky solve) find it exactly; the result replaces the ADMM sequence
 * only when it meets M v = r and the bounds. */
static const OSQPFloat ${P}_As[${P}_NX * ${P}_NX] = {
$AS
};
static const OSQPFloat ${P}_Bs[${P}_NX * ${P}_NU] = {
$BS
};
static OSQPFloat ${P}_M[${P}_NX * ${P}_MAX_HORIZON * ${P}_NU]; /* column c at c * NX */
static signed char ${P}_act[${P}_MAX_HORIZON * ${P}_NU];      /* -1, 0 (free), +1 */
static OSQPFloat ${P}_J[${P}_NX * ${P}_NX];

static int ${P}_cholesky_solve(OSQPFloat *J, OSQPFloat *b) {
    const int n = ${P}_NX;
    int i, j, k;
    OSQPFloat big = 0, d;
    for (i = 0; i < n; ++i) {
        if (J[i * n + i] > big) {
            big = J[i * n + i];
        }
    }
    for (j = 0; j < n; ++j) {
        d = J[j * n + j];
        for (k = 0; k < j; ++k) {
            d -= J[j * n + k] * J[j * n + k];
        }
        if (!(d > $PIVOT * big)) {
            return 0; /* the free columns do not span: keep the ADMM solution */
        }
        d = sqrt(d);
        J[j * n + j] = d;
        for (i = j + 1; i < n; ++i) {
            OSQPFloat t = J[i * n + j];
            for (k = 0; k < j; ++k) {
                t -= J[i * n + k] * J[j * n + k];
            }
            J[i * n + j] = t / d;
        }
    }
    for (i = 0; i < n; ++i) { /* L y = b */
        for (k = 0; k < i; ++k) {
            b[i] -= J[i * n + k] * b[k];
        }
        b[i] /= J[i * n + i];
    }
    for (i = n - 1; i >= 0; --i) { /* L' x = y */
        for (k = i + 1; k < n; ++k) {
            b[i] -= J[k * n + i] * b[k];
        }
        b[i] /= J[i * n + i];
    }
    return 1;
}

static void ${P}_polish(int N, OSQPFloat *x) {
    const int n = ${P}_NX, m = ${P}_NU, H = ${P}_MAX_HORIZON, nv = N * ${P}_NU;
    OSQPFloat T[${P}_NX * ${P}_NU], T2[${P}_NX * ${P}_NU], t[${P}_NX], t2[${P}_NX];
    OSQPFloat r[${P}_NX], b[${P}_NX], w[${P}_NX], wn[${P}_NX], g, res, s, worst;
    int i, j, k, c, it, changed;
    for (i = 0; i < n * m; ++i) {
        T[i] = ${P}_Bs[i];
    }
    for (k = N - 1; k >= 0; --k) { /* column k m + j is As^(N-1-k) Bs e_j */
        for (j = 0; j < m; ++j) {
            for (i = 0; i < n; ++i) {
                ${P}_M[(k * m + j) * n + i] = T[i * m + j];
            }
        }
        for (i = 0; i < n; ++i) {
            for (j = 0; j < m; ++j) {
                OSQPFloat a = 0;
                for (c = 0; c < n; ++c) {
                    a += ${P}_As[i * n + c] * T[c * m + j];
                }
                T2[i * m + j] = a;
            }
        }
        for (i = 0; i < n * m; ++i) {
            T[i] = T2[i];
        }
    }
    for (i = 0; i < n; ++i) {
        t[i] = ${P}_rhs[i]; /* As w(0) */
    }
    for (k = 1; k < N; ++k) {
        for (i = 0; i < n; ++i) {
            OSQPFloat a = 0;
            for (c = 0; c < n; ++c) {
                a += ${P}_As[i * n + c] * t[c];
            }
            t2[i] = a;
        }
        for (i = 0; i < n; ++i) {
            t[i] = t2[i];
        }
    }
    for (i = 0; i < n; ++i) {
        r[i] = -t[i];
    }
    for (c = 0; c < nv; ++c) {
        ${P}_act[c] = x[c] >= 1 - $BTOL ? 1 : (x[c] <= -1 + $BTOL ? -1 : 0);
    }
    for (it = 0; it < $ITERS; ++it) {
        for (i = 0; i < n; ++i) {
            b[i] = r[i];
            for (j = 0; j < n; ++j) {
                ${P}_J[i * n + j] = 0;
            }
        }
        for (c = 0; c < nv; ++c) {
            const OSQPFloat *col = ${P}_M + c * n;
            if (${P}_act[c] != 0) {
                for (i = 0; i < n; ++i) {
                    b[i] -= col[i] * ${P}_act[c];
                }
            } else {
                for (i = 0; i < n; ++i) {
                    for (j = 0; j <= i; ++j) {
                        ${P}_J[i * n + j] += col[i] * col[j];
                    }
                }
            }
        }
        for (i = 0; i < n; ++i) {
            for (j = i + 1; j < n; ++j) {
                ${P}_J[i * n + j] = ${P}_J[j * n + i];
            }
        }
        if (!${P}_cholesky_solve(${P}_J, b)) {
            return;
        }
        changed = 0;
        for (c = 0; c < nv; ++c) {
            const OSQPFloat *col = ${P}_M + c * n;
            signed char a;
            g = 0;
            for (i = 0; i < n; ++i) {
                g += col[i] * b[i];
            }
            a = g > 1 ? 1 : (g < -1 ? -1 : 0);
            if (a != ${P}_act[c]) {
                changed = 1;
                ${P}_act[c] = a;
            }
            ${P}_v_new[c] = a != 0 ? (OSQPFloat)a : g;
        }
        if (!changed) {
            break;
        }
    }
    if (it == $ITERS) {
        return;
    }
    s = 1;
    for (i = 0; i < n; ++i) {
        if (fabs(r[i]) > s) {
            s = (OSQPFloat)fabs(r[i]);
        }
    }
    worst = 0;
    for (i = 0; i < n; ++i) { /* M v = r, checked relative to max(1, |r|) */
        res = -r[i];
        for (c = 0; c < nv; ++c) {
            res += ${P}_M[c * n + i] * ${P}_v_new[c];
        }
        if (!(fabs(res) <= $RESTOL * s)) {
            return;
        }
        if (fabs(res) / s > worst) {
            worst = (OSQPFloat)(fabs(res) / s);
        }
    }
    /* accept: v, then the states it produces and the slack */
    for (c = 0; c < H * m; ++c) {
        x[c] = c < nv ? ${P}_v_new[c] : 0;
    }
    for (i = 0; i < n; ++i) {
        w[i] = ${P}_rhs[i];
        for (j = 0; j < m; ++j) {
            w[i] += ${P}_Bs[i * m + j] * x[j];
        }
        x[H * m + i] = w[i];
    }
    for (k = 1; k < H; ++k) {
        for (i = 0; i < n; ++i) {
            OSQPFloat a = 0;
            for (c = 0; c < n; ++c) {
                a += ${P}_As[i * n + c] * w[c];
            }
            for (j = 0; j < m; ++j) {
                a += ${P}_Bs[i * m + j] * x[k * m + j];
            }
            wn[i] = a;
        }
        for (i = 0; i < n; ++i) {
            w[i] = wn[i];
            x[H * m + k * n + i] = w[i];
        }
    }
    /* the slack: the terminal condition's relative residual (the states above, simulated
     * forward over N samples, carry the rounding of N steps; the residual does not) */
    x[${P}_NZ - 1] = worst;
}

/* The infeasibility certificate (SaturatingQP.infeasibility_certificate): the terminal
 * rows' multipliers c separate the target from the N-step reachable set when
 * |c' As^N w0| > sum_k |c' As^k Bs|_1. */
static int ${P}_certificate(int steps) {
    const int H = ${P}_MAX_HORIZON, n = ${P}_NX, m = ${P}_NU;
    const OSQPFloat *y = ${P}_SOLVER->solution->y;
    const int o = H * n + H * m + (steps - 1) * n;
    OSQPFloat g[${P}_NX], g2[${P}_NX], reach = 0, freeval = 0, a;
    int i, j, k, any = 0;
    for (i = 0; i < n; ++i) {
        g[i] = y[o + i] + y[o + H * n + i];
        if (g[i] != 0) {
            any = 1;
        }
    }
    if (!any) {
        return 0;
    }
    for (k = 0; k < steps; ++k) {
        for (j = 0; j < m; ++j) {
            a = 0;
            for (i = 0; i < n; ++i) {
                a += g[i] * ${P}_Bs[i * m + j];
            }
            reach += (OSQPFloat)fabs(a);
        }
        for (j = 0; j < n; ++j) {
            a = 0;
            for (i = 0; i < n; ++i) {
                a += g[i] * ${P}_As[i * n + j];
            }
            g2[j] = a;
        }
        for (j = 0; j < n; ++j) {
            g[j] = g2[j];
        }
    }
    for (i = 0; i < n; ++i) {
        freeval += g[i] * ${P}_w0[i];
    }
    freeval = (OSQPFloat)fabs(freeval);
    return freeval > reach * (1 + ${P}_CERT_RTOL) + ${P}_CERT_RTOL * freeval;
}

/* One horizon (SaturatingController._solve): OSQP in chunks of ${P}_PROBE iterations, stopped
 * by convergence (then the exact polish), by an infeasibility certificate, or by the budget.
 * Returns 1 when the answer is usable; *feasible says whether N steps reach the target.
 * The solution is left in ${P}_cand. */
static int ${P}_solve(int steps, int *feasible) {
    OSQPInt st;
    long total = 0;
    int i;
    *feasible = 0;
    ${P}_bounds(steps);
    ++${P}_solves_v;
    if (osqp_update_data_vec(${P}_SOLVER, OSQP_NULL, ${P}_lo, ${P}_hi) != 0) {
        return 0;
    }
    for (;;) {
        /* A warm-started solve usually converges within a few iterations: its first
         * ${P}_WARM_ITERS iterations check termination every iteration; after that (and for a
         * cold search) the Python solver's interval, since a check costs about an iteration.
         * Where ADMM stops does not change the polished answer. */
        if (${P}_have_warm && total == 0) {
            ${P}_SOLVER->settings->check_termination = 1;
            ${P}_SOLVER->settings->max_iter = ${P}_WARM_ITERS;
        } else {
            ${P}_SOLVER->settings->check_termination = ${P}_CHECK;
            ${P}_SOLVER->settings->max_iter = ${P}_PROBE;
        }
        osqp_solve(${P}_SOLVER);
        total += (long)${P}_SOLVER->info->iter;
        st = ${P}_SOLVER->info->status_val;
        for (i = 0; i < ${P}_NZ; ++i) {
            if (!isfinite(${P}_SOLVER->solution->x[i])) {
                return 0;
            }
            ${P}_cand[i] = ${P}_SOLVER->solution->x[i];
        }
        for (i = 0; i < ${P}_NC; ++i) {
            if (!isfinite(${P}_SOLVER->solution->y[i])) {
                return 0;
            }
        }
        if (st == OSQP_SOLVED || st == OSQP_SOLVED_INACCURATE) {
            ${P}_polish(steps, ${P}_cand);
            *feasible = ${P}_cand[${P}_NZ - 1] <= ${P}_FEAS_TOL;
            return 1;
        }
        if (${P}_certificate(steps)) {
            return 1;
        }
        if (st != OSQP_MAX_ITER_REACHED || total >= ${P}_BUDGET) {
            break;
        }
    }
    /* an unconverged iterate still far from zero slack reads as "no" */
    return st == OSQP_MAX_ITER_REACHED && ${P}_cand[${P}_NZ - 1] > ${P}_FEAS_TOL;
}

/* attempt(steps) of SaturatingController._min_time_step: keeps the shortest feasible one. */
static int ${P}_attempt(int steps) {
    const OSQPFloat *y = ${P}_SOLVER->solution->y;
    int i, feasible;
    if (!${P}_solve(steps, &feasible)) {
        ${P}_failed = 1;
        return 0;
    }
    if (feasible) {
        if (!${P}_have_best || steps < ${P}_best_steps) {
            ${P}_have_best = 1;
            ${P}_best_steps = steps;
            for (i = 0; i < ${P}_NZ; ++i) {
                ${P}_best_x[i] = ${P}_cand[i];
            }
            for (i = 0; i < ${P}_NC; ++i) {
                ${P}_best_y[i] = y[i];
            }
        }
        return 1;
    }
    return 0;
}

/* Keep the plan and the warm start: the solution shifted one sample (SaturatingQP.shift). */
static void ${P}_store(const OSQPFloat *x, const OSQPFloat *y) {
    const int H = ${P}_MAX_HORIZON, n = ${P}_NX, m = ${P}_NU;
    const int nu = H * m;
    const int widths[4] = {${P}_NX, ${P}_NU, ${P}_NX, ${P}_NX};
    int i, b, o, wd;
    for (i = 0; i < nu; ++i) {
        ${P}_plan[i] = x[i];
    }
    ${P}_have_plan = 1;
    for (i = 0; i < ${P}_NZ; ++i) {
        ${P}_warm_x[i] = x[i];
    }
    for (i = 0; i < ${P}_NC; ++i) {
        ${P}_warm_y[i] = y[i];
    }
    for (i = 0; i < nu - m; ++i) {
        ${P}_warm_x[i] = x[i + m];
    }
    for (i = nu - m; i < nu; ++i) {
        ${P}_warm_x[i] = 0;
    }
    for (i = 0; i < (H - 1) * n; ++i) {
        ${P}_warm_x[nu + i] = x[nu + n + i];
    }
    for (i = nu + (H - 1) * n; i < nu + H * n; ++i) {
        ${P}_warm_x[i] = 0;
    }
    o = 0;
    for (b = 0; b < 4; ++b) {
        wd = widths[b];
        for (i = 0; i < (H - 1) * wd; ++i) {
            ${P}_warm_y[o + i] = y[o + wd + i];
        }
        for (i = (H - 1) * wd; i < H * wd; ++i) {
            ${P}_warm_y[o + i] = 0;
        }
        o += H * wd;
    }
    ${P}_have_warm = 1;
}

static void ${P}_first(const OSQPFloat *x, $REAL u[${P}_NU]) {
    int j;
    for (j = 0; j < ${P}_NU; ++j) {
        u[j] = ($REAL)(x[j] * ${P}_umax[j]);
    }
    ${P}_saturate(u);
}

/* The stated fallbacks: best reduction at the largest horizon, else the shifted plan,
 * else the saturated terminal law. */
static void ${P}_fallback(const $REAL u_lin[${P}_NU], $REAL u[${P}_NU]) {
    const int H = ${P}_MAX_HORIZON, m = ${P}_NU;
    int i, any = 0, feasible;
    if (!${P}_failed && ${P}_solve(H, &feasible)) {
        ${P}_horizon_v = H;
        ${P}_store(${P}_cand, ${P}_SOLVER->solution->y);
        ${P}_status_v = ${P}_STATUS_INFEASIBLE;
        ${P}_first(${P}_cand, u);
        return;
    }
    ${P}_status_v = ${P}_STATUS_SOLVER_FAILED;
    ${P}_horizon_v = 0;
    ${P}_have_warm = 0;
    if (${P}_have_plan) {
        for (i = m; i < H * m; ++i) {
            if (${P}_plan[i] != 0) {
                any = 1;
            }
        }
    }
    if (any) {
        ${P}_first(${P}_plan + m, u);
        for (i = 0; i < (H - 1) * m; ++i) {
            ${P}_plan[i] = ${P}_plan[i + m];
        }
        for (i = (H - 1) * m; i < H * m; ++i) {
            ${P}_plan[i] = 0;
        }
        return;
    }
    ${P}_have_plan = 0;
    for (i = 0; i < m; ++i) {
        u[i] = u_lin[i];
    }
    ${P}_saturate(u);
}

static void ${P}_min_time(const $REAL e[${P}_NX], const $REAL u_lin[${P}_NU], $REAL u[${P}_NU]) {
    const int H = ${P}_MAX_HORIZON;
    int lo = 1, hi = H, probe, stride, mid, i;
    $REAL xs[${P}_NX];
    for (i = 0; i < ${P}_NX; ++i) {
        xs[i] = e[i] / ${P}_xscale[i];
        ${P}_w0[i] = xs[i];
    }
    {
        $REAL r[${P}_NX];
        ${P}_call1(${P}_cg_rhs, xs, r, 0);
        for (i = 0; i < ${P}_NX; ++i) {
            ${P}_rhs[i] = r[i];
        }
    }
    if (${P}_have_warm) {
        osqp_warm_start(${P}_SOLVER, ${P}_warm_x, ${P}_warm_y);
    }

    ${P}_have_best = 0;
    ${P}_failed = 0;
    if (${P}_horizon_v != 0) {
        probe = ${P}_horizon_v - 1 > 1 ? ${P}_horizon_v - 1 : 1;
        stride = 1;
        lo = probe;
        while (probe < H) {
            if (${P}_attempt(probe)) {
                hi = probe;
                break;
            }
            lo = probe + 1;
            probe = lo + stride < H ? lo + stride : H;
            stride *= 2;
        }
    }
    if (!${P}_have_best) {
        if (!${P}_attempt(H)) {
            ${P}_fallback(u_lin, u);
            return;
        }
        hi = H;
    }
    while (lo < hi) {
        mid = (lo + hi) / 2;
        if (${P}_attempt(mid)) {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    ${P}_horizon_v = ${P}_best_steps;
    ${P}_store(${P}_best_x, ${P}_best_y);
    ${P}_status_v = ${P}_STATUS_MIN_TIME;
    ${P}_first(${P}_best_x, u);
}

int ${P}_step(const $REAL x[${P}_NX], $REAL u[${P}_NU]) {
    $REAL u_lin[${P}_NU];
    int j, inside = 1;
    ${P}_solves_v = 0;
    if (!${P}_finite(x)) {
        ${P}_status_v = ${P}_STATUS_SOLVER_FAILED;
        ${P}_zero(u);
        return ${P}_ERR_NONFINITE;
    }
    ${P}_call1(${P}_cg_terminal, x, u_lin, 0);
    for (j = 0; j < ${P}_NU; ++j) {
        if (fabs(u_lin[j]) > ${P}_umax[j] * (1 + ${P}_BOUND_RTOL)) {
            inside = 0;
        }
    }
    if (${P}_in_terminal && inside) {
        ${P}_status_v = ${P}_STATUS_TERMINAL;
        for (j = 0; j < ${P}_NU; ++j) {
            u[j] = u_lin[j];
        }
        ${P}_saturate(u);
        return ${P}_OK;
    }
    if (${P}_admissible(x)) {
        ${P}_in_terminal = 1;
        ${P}_horizon_v = 0;
        ${P}_have_plan = 0;
        ${P}_status_v = ${P}_STATUS_TERMINAL;
        for (j = 0; j < ${P}_NU; ++j) {
            u[j] = u_lin[j];
        }
        ${P}_saturate(u);
        return ${P}_OK;
    }
    ${P}_in_terminal = 0;
    ${P}_min_time(x, u_lin, u);
    return ${P}_OK;
}
"""


def _casadi_functions(P: str, ctrl, qp):
    import casadi as ca

    n = qp.n
    K = np.asarray(ctrl.terminal_gain, dtype=float)
    closed = ctrl.model.A + ctrl.model.B @ K
    Ks = K * qp.x_scale[None, :] / qp.umax[:, None]
    Acl = closed * qp.x_scale[None, :] / qp.x_scale[:, None]
    e = ca.SX.sym("e", n)
    terminal = ca.Function(f"{P}_cg_terminal", [e], [ca.mtimes(ca.DM(K), e)], ["e"], ["u"])
    x = ca.SX.sym("x", n)
    path = ca.Function(f"{P}_cg_path", [x], [ca.mtimes(ca.DM(Ks), x), ca.mtimes(ca.DM(Acl), x)],
                       ["x"], ["kx", "xnext"])
    rhs = ca.Function(f"{P}_cg_rhs", [x], [ca.mtimes(ca.DM(qp.As), x)], ["x"], ["r"])
    return (terminal, path, rhs)


def saturating_parts(model, umax: np.ndarray, *, prefix: str, use_float: bool, mode: str,
                     controller=None) -> SaturatingParts:
    """Generate the saturating controller's C for :func:`export_c`."""
    from . import _saturating as sat

    ctrl = _controller(model, umax, mode, controller)
    qp = ctrl.qp
    P = prefix
    real = "float" if use_float else "double"
    funcs = _casadi_functions(P, ctrl, qp)
    sizes = [f.sz_arg() for f in funcs], [f.sz_res() for f in funcs], \
        [f.sz_iw() for f in funcs], [f.sz_w() for f in funcs]
    nil = bool(getattr(ctrl, "_nilpotent", False))
    limit = ctrl.n if nil else 100 * ctrl.terminal_horizon * ctrl.n
    body = Template(_BODY).substitute(
        P=P,
        REAL=real,
        MODE=ctrl.mode,
        NZ=qp.n_variables,
        NC=qp.n_constraints,
        H=qp.horizon,
        FEAS=c_number(sat.FEASIBILITY_TOL),
        DECAY=c_number(sat.PATH_DECAY),
        RTOL=c_number(sat.BOUND_RTOL),
        CERT=c_number(sat.CERTIFICATE_RTOL),
        PROBE=int(sat.PROBE_ITERATIONS),
        BUDGET=int(qp.settings["max_iter"]),
        CHECK_COLD=int(qp.settings.get("check_termination", 25)),
        WARM=WARM_CHECKED_ITERATIONS,
        LIMIT=limit,
        NIL=int(nil),
        UMAX=c_array(qp.umax, use_float=use_float),
        XSCALE=c_array(qp.x_scale, use_float=use_float),
        AS=c_array(np.asarray(qp.As).ravel(), use_float=use_float),
        BS=c_array(np.asarray(qp.Bs).ravel(), use_float=use_float),
        PIVOT=c_number(1e-12 if not use_float else 1e-7, use_float=use_float),
        BTOL=c_number(POLISH_BOUND_TOL, use_float=use_float),
        ITERS=POLISH_ITERS,
        RESTOL=c_number(POLISH_RESIDUAL_TOL_FLOAT if use_float else POLISH_RESIDUAL_TOL,
                        use_float=use_float),
        SZARG=max(1, *sizes[0]),
        SZRES=max(2, *sizes[1]),
        SZIW=max(1, *sizes[2]),
        SZW=max(1, *sizes[3]),
    )
    header = Template(_HEADER).substitute(P=P, H=qp.horizon)
    files = _osqp_code(qp, P, use_float)
    eps = C_EPS_FLOAT if use_float else qp.settings.get("eps_abs")
    make = {
        "note": (
            "\n# OSQP's generated solver in osqp/ (third-party code) compiles with OSQP_CFLAGS:"
            "\n# the same warnings minus five that OSQP's own sources trigger, no -Werror."
        ),
        "vars": (
            "OSQP_CFLAGS = " + " ".join(OSQP_WARNING_FLAGS) + "\n"
            "OSQP_INC = -Iosqp/inc/public -Iosqp/inc/private -Iosqp\n"
            f"OSQP_SRCS = $(wildcard osqp/src/*.c) osqp/{P}_qp_workspace.c\n"
            "OSQP_OBJS = $(OSQP_SRCS:.c=.o)\n"
        ),
        "objs": " $(OSQP_OBJS)",
        "deps": f" osqp/{P}_qp_workspace.h",
        "inc": " -Iosqp/inc/public -Iosqp",
        "rules": (
            "\nosqp/%.o: osqp/%.c\n\t$(CC) $(OSQP_CFLAGS) $(OSQP_INC) -c $< -o $@\n"
        ),
        "clean": " $(OSQP_OBJS)",
        "build": f" osqp/src/*.c osqp/{P}_qp_workspace.c -Iosqp/inc/public -Iosqp/inc/private "
                 "-Iosqp",
    }
    readme = "\n".join([
        "## The saturating controller",
        "",
        f"`{P}_step` is `deadbeat.synthesis.SaturatingController` (mode `{ctrl.mode}`, terminal "
        f"horizon {ctrl.terminal_horizon}, largest horizon {qp.horizon}) transcribed: far "
        "from the endpoint a receding-horizon minimum-time step (one QP per horizon tried, "
        "OSQP, warm-started from the previous plan shifted by one sample); near it the linear "
        "terminal law once it stays within umax along its predicted path. It keeps its "
        f"warm-start state inside the module (`{P}_reset()` before a move). After each step "
        f"`{P}_status()` says what it did: `{P}_STATUS_MIN_TIME`, `{P}_STATUS_TERMINAL`, "
        f"`{P}_STATUS_INFEASIBLE` (target beyond {qp.horizon} steps: the bounded command that "
        f"leaves the smallest error) or `{P}_STATUS_SOLVER_FAILED` (the previous plan shifted, "
        f"or the saturated terminal law); `{P}_horizon()` is the horizon N of the last QP step.",
        "",
        "Timing: every step after the first is warm-started from the previous plan and needs "
        "one QP solve (tens of ADMM iterations, well under a millisecond on a PC). The first "
        f"step after `{P}_reset()` searches the horizon cold (a bisection over up to "
        f"{qp.horizon} steps, several QP solves, tens of milliseconds on a PC): call "
        f"`{P}_step` once when the move is armed, outside the sample interrupt, with the "
        "error the move starts from, then reset nothing and run the loop.",
        "",
        f"The QP ({qp.n_variables} variables, {qp.n_constraints} constraints) is OSQP's "
        "generated embedded code (mode 2, in `osqp/`: OSQP's sources and the workspace "
        "with the problem data, scaled and factored at generation). It runs ADMM with the "
        f"Python controller's tolerances (eps_abs = eps_rel = {eps:g}) in chunks of "
        f"{sat.PROBE_ITERATIONS} iterations with the controller's infeasibility certificate "
        f"between chunks, at most {qp.settings['max_iter']} per horizon. OSQP's embedded code "
        "has no polish step, so an exact polish for this QP (Newton on the n terminal "
        "multipliers from the ADMM active set) replaces the ADMM sequence. No memory "
        "is allocated at run time. OSQP's sources compile with "
        "`OSQP_CFLAGS` in the Makefile: the strict flags minus `-Wno-unused-function "
        "-Wno-unused-parameter -Wno-missing-field-initializers -Wno-parentheses "
        "-Wno-empty-body`, which OSQP's own code needs; the controller's files compile with "
        "the strict flags.",
    ])
    details = {
        "solver": f"OSQP {_osqp_version()} code generation (embedded mode 2)",
        "mode": ctrl.mode,
        "terminal_horizon": ctrl.terminal_horizon,
        "max_horizon": qp.horizon,
        "n_variables": qp.n_variables,
        "n_constraints": qp.n_constraints,
        "eps": eps,
        "status_codes": dict(_STATUS_CODES),
        "third_party_cflags": list(OSQP_WARNING_FLAGS),
        "include_dirs": ["osqp/inc/public", "osqp/inc/private", "osqp"],
        "controller_kwargs": {"mode": ctrl.mode},
    }
    return SaturatingParts(body=body, header=header, readme=readme, files=files, make=make,
                           details=details, casadi_functions=funcs)


def _osqp_version() -> str:
    import osqp

    return getattr(osqp, "__version__", "")
