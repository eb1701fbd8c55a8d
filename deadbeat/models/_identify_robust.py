"""Robust identification: spurious samples found by row, from a high-breakdown start.

A spurious sample (an encoder glitch, a DAC spike) is one wrong number in the log.
It does not spoil one equation but several, in a pattern ``[A B]`` fixes: with
positions and their differences as states, a wrong position ``p(r)`` is the target
of the transition into row ``r``, enters ``p(r)`` and ``p(r) - p(r-1)`` of the
transition from row ``r``, and ``p(r+1) - p(r)`` of the next one. So a fifth of
the samples wrong can spoil half the equations or more, beyond the breakdown
point of any estimator that judges equations. This module judges samples:

1. **Start** (high breakdown): least trimmed squares from random elemental
   subsets of the equations with concentration steps (FAST-LTS, Rousseeuw and
   Van Driessen 2006), at several trimming fractions down to a fifth of the
   equations, each start kept if distinct.
2. **Refine** (concentration steps on samples): the equations whose residual
   exceeds ``SPURIOUS_Z`` robust standard deviations are flagged; in each window
   of neighbouring flagged equations the fewest samples whose errors explain
   every residual of the window (backward elimination, greedy forward selection
   and, while the number of subsets is small, exhaustive search); those samples'
   errors and ``[A B]`` are then estimated jointly, the samples *repaired* rather
   than their equations dropped (a repaired sample costs one unknown, a dropped
   one three equations); the scale is re-estimated from the equations no repair
   touches; until the set of samples stops changing.
3. **Choose** among the refined starts (and the plain fit, refined the same way)
   the one with the smallest residual scale on the equations that none of them
   touches (so that calling one more sample spurious buys nothing); scales that
   agree within a MAD's own sampling error go to the fewer spurious samples. A
   start that needs more than ``MAX_SPURIOUS_FRACTION`` of the rows is not a
   solution.

Clean data flag nothing, and the caller then returns the plain fit unchanged. On a
long log the start runs on an evenly strided subsample of ``LTS_SAMPLE``
equations and only its best start is refined; every equation is still judged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import numpy as np
import scipy.linalg
from scipy.stats import norm

from ..errors import IdentificationError
from ._identify_data import _Data
from ._identify_lsq import _Regression

__all__: list[str] = []

#: A sample is reported spurious (and repaired) when the equations that use it leave a
#: residual beyond this many robust standard deviations. Gaussian noise never gets there
#: (P < 1e-50 per value, so a 10^6-sample log has no false alarm), while unmodelled
#: dynamics do reach ~10: on the paper's simulated run the experiment model's own rounding
#: (b3 != b1) leaves up to 10.4 at the switch from the override to the PD law (200 random
#: runs). The paper's spurious points were "clearly spurious": hundreds of counts against a
#: residual of ~0.7 count.
SPURIOUS_Z = 15.0

#: Residual scales below this fraction of the RMS of the predicted states are rounding,
#: not noise: the robust scale is floored there so that noise-free data do not turn
#: rounding errors into outliers.
SCALE_FLOOR = 1e-9

#: A solution that needs more than this fraction of the rows (of one run or all) to be
#: spurious is no solution: the data do not follow one linear model. The design point of
#: the robust mode is a fifth of the transitions glitched; this leaves a margin above it
#: and stays well below the half at which "spurious" and "the data" trade places.
MAX_SPURIOUS_FRACTION = 0.3

#: Elemental subsets of the start: enough that one of them avoids every spoiled equation
#: with probability 1 - 1e-3 when half the equations are spoiled (a fifth of the rows
#: glitched), at least ``LTS_MIN_SUBSETS`` and at most ``LTS_MAX_SUBSETS``.
LTS_MIN_SUBSETS = 500
LTS_MAX_SUBSETS = 3000
LTS_MISS_PROBABILITY = 1e-3
#: Trimming fractions of the LTS starts (share of equations kept). 1/2 is the classic
#: highest breakdown for equations; a fifth of the samples wrong can leave fewer clean
#: equations than that, hence the lower fractions.
LTS_FRACTIONS = (0.5, 0.35, 0.2)
#: Per trimming fraction: the elemental fits with the best trimmed sums take a few
#: concentration steps (FAST-LTS's pre-selection), the best of those become starts,
#: concentrated to convergence.
LTS_PRESELECT = 50
LTS_PRESTEPS = 2
LTS_STARTS_PER_FRACTION = 4
LTS_CSTEPS = 20
#: The start and its concentration steps run on an evenly strided subsample of at most
#: this many equations (a start needs only to be close; the refinement sees every sample).
LTS_SAMPLE = 2000
#: The robust scale of a long log is the MAD of an evenly strided subsample of this many
#: equations (relative error ~1.17/sqrt(size), 0.8%: plenty for a threshold).
SCALE_SAMPLE = 20_000
#: The asymptotic relative standard error of a MAD scale estimate at Gaussian noise is
#: 1.17 / sqrt(n) (1 / (4 n phi(0.6745)^2 0.6745^2) of the variance).
MAD_RELATIVE_ERROR = 1.17
#: Above ``LTS_SAMPLE`` equations each refinement reads the whole log several times: the
#: pre-selection is shorter, only the best start of each trimming fraction is concentrated,
#: and only the one of those with the smallest robust scale on the subsample is refined
#: (besides the plain fit).
LTS_PRESELECT_LONG_LOG = 15
LTS_STARTS_LONG_LOG = 1

#: The random subsets are drawn with this seed, so that a log always gives the same fit.
ROBUST_SEED = 0

#: Exhaustive search for the fewest samples explaining a window runs while the number of
#: subsets of one size times the numbers each costs stays below this (batched, ~10 ms).
EXHAUSTIVE_WORK = 2_000_000

#: Rounds of the sample-level concentration steps before settling for the last set; and
#: alternations of (errors of the flagged samples, [A B]) within a round.
ROBUST_MAX_ROUNDS = 20
JOINT_MAX_ITER = 10
JOINT_RTOL = 1e-10

#: Ridge added to the Gram matrix of a window's error patterns (relative to its mean
#: diagonal): keeps the downdating formulas defined when patterns are dependent (a run's
#: first and last rows are seen by one equation only), far below any real pattern.
PATTERN_RIDGE = 1e-10

#: Kinds of sample.
_STATE, _INPUT = 0, 1


@dataclass(frozen=True)
class RobustOutcome:
    """The spurious samples and the regression with them repaired."""

    cells: tuple[tuple[int, str, int, float], ...]  # (row, "state"|"input", column, error)
    repaired: _Regression
    scale: np.ndarray  # robust residual scale of the fitted rows, data units


class _SampleMap:
    """Where each logged sample enters the regression.

    ``entries(row, kind, col)`` lists ``(equation, is_target, column, coefficient)``:
    the sample changes ``Y[equation, column]`` (a target) or ``Z[equation, column]`` by
    ``coefficient`` per unit of its error.
    """

    def __init__(self, d: _Data, reg: _Regression) -> None:
        self.n = len(d.states)
        self.npos = d.npos
        self.m = len(d.inputs)
        self.ncols = d.npos or self.n
        self.q = reg.Y.shape[1]
        self.eq_rows = reg.eq_rows
        top = 0
        for run in d.runs:
            if run.raw_rows.size:
                top = max(top, int(run.raw_rows[-1]))
        size = top + 3
        self.eq_at = np.full(size, -1, dtype=np.intp)
        self.eq_at[reg.eq_rows] = np.arange(reg.eq_rows.size)
        self.run_of = np.full(size, -1, dtype=np.intp)
        self.rows = 0
        for i, run in enumerate(d.runs):
            if run.raw_rows.size:
                self.run_of[run.raw_rows] = i
                self.rows += run.raw_rows.size

    def _eq(self, row: int, run: int) -> int:
        if row < 0 or row >= self.run_of.size or self.run_of[row] != run:
            return -1
        return int(self.eq_at[row])

    def entries(self, row: int, kind: int, col: int) -> list[tuple[int, bool, int, float]]:
        if row < 0 or row >= self.run_of.size or self.run_of[row] < 0:
            return []
        run = int(self.run_of[row])
        out = []
        now = self._eq(row, run)
        if kind == _STATE:
            before = self._eq(row - 1, run)
            if before >= 0:  # x(k+1) of the transition into this row
                out.append((before, True, col, 1.0))
            if now >= 0:  # x(k) of the transition from it: the position and its difference
                out.append((now, False, col, 1.0))
                if self.npos:
                    out.append((now, False, self.npos + col, 1.0))
            after = self._eq(row + 1, run)
            if self.npos and after >= 0:  # p(k-1) in the next difference
                out.append((after, False, self.npos + col, -1.0))
        elif now >= 0:
            out.append((now, False, self.n + col, 1.0))
        return out

    def candidates(self, lo: int, hi: int, inputs: bool) -> list[tuple[int, int, int]]:
        """Every sample of rows ``lo..hi`` that enters some equation."""
        out = []
        for row in range(lo, hi + 1):
            for col in range(self.ncols):
                if self.entries(row, _STATE, col):
                    out.append((row, _STATE, col))
            if inputs:
                for col in range(self.m):
                    if self.entries(row, _INPUT, col):
                        out.append((row, _INPUT, col))
        return out

    def patterns(self, cands, theta: np.ndarray, s: np.ndarray):
        """The standardized residual change per unit error of each candidate, on the
        equations they touch: ``(equations, S)`` with ``S`` (equations * q, candidates)."""
        entries = [self.entries(*c) for c in cands]
        eqs = sorted({e for ent in entries for e, *_ in ent})
        where = {e: i for i, e in enumerate(eqs)}
        S = np.zeros((len(eqs), self.q, len(cands)))
        for j, ent in enumerate(entries):
            for e, target, col, a in ent:
                if target:  # dR = dY - dZ theta
                    S[where[e], col, j] += a
                else:
                    S[where[e], :, j] -= a * theta[col]
        S /= s[None, :, None]
        return eqs, S.reshape(len(eqs) * self.q, len(cands))

    def touched(self, cells) -> np.ndarray:
        """Equations that use any of ``cells``."""
        mask = np.zeros(self.eq_rows.size, bool)
        for row, kind, col, *_ in cells:
            for e, *_ in self.entries(row, kind, col):
                mask[e] = True
        return mask

    def repair(self, reg: _Regression, cells) -> _Regression:
        """The regression with the errors of ``cells`` (row, kind, col, error) removed; its
        Gram matrix updated on the repaired rows only, when the original has one."""
        Z, Y = reg.Z.copy(), reg.Y.copy()
        for row, kind, col, delta in cells:
            for e, target, c, a in self.entries(row, kind, col):
                if target:
                    Y[e, c] -= a * delta
                else:
                    Z[e, c] -= a * delta
        ZtZ = zsum = None
        if reg.ZtZ is not None and reg.zsum is not None:
            idx = np.flatnonzero(self.touched(cells))
            Z0, Z1 = reg.Z[idx], Z[idx]
            ZtZ = reg.ZtZ - Z0.T @ Z0 + Z1.T @ Z1
            zsum = reg.zsum - Z0.sum(axis=0) + Z1.sum(axis=0)
        return _Regression(Z, Y, reg.eq_rows, reg.scale, reg.yscale, ZtZ, zsum)


class _Gram:
    """``Z^T Z`` and ``Z^T Y`` of the data (column-scaled), updated for a few repaired
    equations: a refit after repairs costs the repaired rows only (a 10^6-sample log is
    not re-read)."""

    def __init__(self, reg: _Regression) -> None:
        self.reg = reg
        if reg.ZtZ is not None:
            self.ZtZ = reg.ZtZ / np.outer(reg.scale, reg.scale)
        else:
            Zs = reg.Z / reg.scale
            self.ZtZ = Zs.T @ Zs
        self.ZtY = (reg.Z.T @ reg.Y) / np.outer(reg.scale, reg.yscale)

    def repaired_rows(self, smap: _SampleMap, cells, idx: np.ndarray):
        """Scaled ``Z`` and ``Y`` of the equations ``idx`` with ``cells`` repaired."""
        reg = self.reg
        where = {int(e): i for i, e in enumerate(idx)}
        Z, Y = reg.Z[idx].copy(), reg.Y[idx].copy()
        for row, kind, col, delta in cells:
            for e, target, c, a in smap.entries(row, kind, col):
                i = where.get(e)
                if i is None:
                    continue
                if target:
                    Y[i, c] -= a * delta
                else:
                    Z[i, c] -= a * delta
        return Z / reg.scale, Y / reg.yscale

    def normal(self, smap: _SampleMap, cells):
        """``(Zs^T Zs, Zs^T Ys)`` of the data with ``cells`` repaired."""
        G, b = self.ZtZ, self.ZtY
        if cells:
            idx = np.flatnonzero(smap.touched(cells))
            Z1, Y1 = self.repaired_rows(smap, cells, idx)
            Z0, Y0 = self.reg.Z[idx] / self.reg.scale, self.reg.Y[idx] / self.reg.yscale
            G = G - Z0.T @ Z0 + Z1.T @ Z1
            b = b - Z0.T @ Y0 + Z1.T @ Y1
        return G, b

    def solve(self, smap: _SampleMap, cells) -> np.ndarray:
        """``theta`` (data units) of the least-squares fit with ``cells`` repaired."""
        G, b = self.normal(smap, cells)
        eta = scipy.linalg.solve(G, b, assume_a="pos")
        return eta * self.reg.yscale / self.reg.scale[:, None]


# ------------------------------------------------------------------ the fewest samples
def _worst(left: np.ndarray) -> float:
    return float(np.max(np.abs(left))) if left.size else 0.0


def _lstsq(S: np.ndarray, r: np.ndarray, idx) -> tuple[np.ndarray, np.ndarray]:
    if len(idx) == 0:
        return np.zeros(0), r
    Sa = S[:, list(idx)]
    eps = np.linalg.lstsq(Sa, r, rcond=None)[0]
    return eps, r - Sa @ eps


def _backward(S: np.ndarray, r: np.ndarray, start: list[int] | None = None
              ) -> list[int] | None:
    """From every candidate (or those of ``start``), drop the one whose loss the others
    absorb best while the rest still explain the window, until none can go; None if the
    starting set does not explain the window. The inverse Gram matrix is downdated, not
    recomputed, at each removal."""
    active = list(range(S.shape[1])) if start is None else list(start)
    if not active:
        return [] if _worst(r) <= SPURIOUS_Z else None
    Sa = S[:, active]
    G = Sa.T @ Sa
    G[np.diag_indices_from(G)] += PATTERN_RIDGE * max(np.trace(G) / len(active), 1e-300)
    Gi = np.linalg.inv(G)
    eps = Gi @ (Sa.T @ r)
    left = r - Sa @ eps
    if _worst(left) > SPURIOUS_Z:
        return None
    while active:
        # the residual without candidate i: left + (S Gi)[:, i] eps_i / Gi_ii
        d = np.diag(Gi)
        P = Sa @ Gi
        L = left[:, None] + P * (eps / d)[None, :]
        ok = np.max(np.abs(L), axis=0) <= SPURIOUS_Z
        if not np.any(ok):
            break
        rss = np.einsum("ij,ij->j", L, L)
        i = int(np.flatnonzero(ok)[np.argmin(rss[ok])])
        left = L[:, i].copy()
        keep = np.arange(len(active)) != i
        g = Gi[keep, i]
        eps = eps[keep] - g * (eps[i] / d[i])
        Gi = Gi[np.ix_(keep, keep)] - np.outer(g, g) / d[i]
        Sa = Sa[:, keep]
        del active[i]
    return active


def _forward(S: np.ndarray, r: np.ndarray) -> list[int] | None:
    """Greedy: add the candidate that leaves the least residual jointly with those chosen,
    until the window is explained; then drop any the others explain without."""
    chosen: list[int] = []
    left = r.copy()
    perp = S.copy()  # the candidates' patterns orthogonal to the chosen ones
    norm0 = np.einsum("ij,ij->j", S, S)
    for _ in range(min(S.shape)):
        if _worst(left) <= SPURIOUS_Z:
            break
        norm2 = np.einsum("ij,ij->j", perp, perp)
        live = norm2 > 1e-20 * np.maximum(norm0, 1e-300)
        gain = np.where(live, (perp.T @ left) ** 2 / np.where(live, norm2, 1.0), -1.0)
        gain[chosen] = -1.0
        best = int(np.argmax(gain))
        if gain[best] <= 0:
            return None
        chosen.append(best)
        qn = perp[:, best] / math.sqrt(norm2[best])
        perp -= np.outer(qn, qn @ perp)
        left -= qn * (qn @ left)
    if _worst(left) > SPURIOUS_Z:
        return None
    return _backward(S, r, chosen)


def _exhaustive(S: np.ndarray, r: np.ndarray, size: int) -> list[int] | None:
    """The best-fitting subset of ``size`` candidates that explains the window, if any."""
    subsets = np.array(list(combinations(range(S.shape[1]), size)), dtype=np.intp)
    G = S.T @ S
    G[np.diag_indices_from(G)] += PATTERN_RIDGE * max(np.trace(G) / S.shape[1], 1e-300)
    b = S.T @ r
    Gs = G[subsets[:, :, None], subsets[:, None, :]]
    eps = np.linalg.solve(Gs, b[subsets][:, :, None])[:, :, 0]
    left = r[None, :] - np.einsum("mkj,kj->km", S[:, subsets], eps)
    ok = np.max(np.abs(left), axis=1) <= SPURIOUS_Z
    if not np.any(ok):
        return None
    rss = np.einsum("km,km->k", left, left)
    best = np.flatnonzero(ok)[np.argmin(rss[ok])]
    return subsets[best].tolist()


def _fewest(S: np.ndarray, r: np.ndarray, exhaustive: bool) -> list[int] | None:
    """The fewest candidates whose errors explain the window (every standardized residual
    within ``SPURIOUS_Z``), the best-fitting among equally few; None if none do.

    Greedy forward selection always; with ``exhaustive`` (once the concentration steps
    have reached a fixed point) also backward elimination from every candidate and, while
    affordable, every smaller subset: greedy choices can need more samples than the
    truth where patterns overlap (neighbouring glitches, a run's first or last rows)."""
    found = [_forward(S, r)]
    if exhaustive or found[0] is None:
        found.append(_backward(S, r))
    found = [c for c in found if c is not None]
    if not found:
        return None
    best = min(found, key=lambda c: (len(c), float(np.sum(_lstsq(S, r, c)[1] ** 2))))
    if exhaustive:
        k = S.shape[1]
        for size in range(1, len(best)):
            if math.comb(k, size) * (S.shape[0] + size * size) > EXHAUSTIVE_WORK:
                break
            smaller = _exhaustive(S, r, size)
            if smaller is not None:
                return smaller
    return best


def _windows(smap: _SampleMap, flagged: np.ndarray) -> list[tuple[int, int]]:
    """Row ranges of the samples that can explain the flagged equations, merged where they
    touch."""
    rows = smap.eq_rows[flagged]
    lo = rows - (1 if smap.npos else 0)
    hi = rows + 1
    order = np.argsort(lo, kind="stable")
    out: list[tuple[int, int]] = []
    for i in order:
        a, b = int(lo[i]), int(hi[i])
        if out and a <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def _explain(R: np.ndarray, s: np.ndarray, theta: np.ndarray, smap: _SampleMap, *,
             exhaustive: bool) -> list[tuple[int, int, int, float]]:
    """The fewest samples that explain every residual beyond ``SPURIOUS_Z``, with errors.

    Per window: sensor (state) samples first; inputs too when the states alone do not
    explain it or need more samples (encoders glitch; the logged command is what the
    program computed, but a spike in the log is possible and near a run's ends a wrong
    state and a wrong input can leave the same pattern)."""
    flagged = np.flatnonzero(np.any(np.abs(R) > SPURIOUS_Z * s, axis=1))
    cells: list[tuple[int, int, int, float]] = []
    for lo, hi in _windows(smap, flagged):
        best = None
        for inputs in (False, True):
            if inputs and (smap.m == 0 or (best is not None and len(best[0]) <= 1)):
                break
            cands = smap.candidates(lo, hi, inputs)
            if not cands:
                continue
            eqs, S = smap.patterns(cands, theta, s)
            r = (R[eqs] / s).reshape(-1)
            chosen = _fewest(S, r, exhaustive)
            if chosen is None:
                continue
            if best is None or len(chosen) < len(best[0]):
                eps = _lstsq(S, r, chosen)[0]
                best = ([cands[i] for i in chosen], eps)
        if best is not None:
            cells += [(*c, float(e)) for c, e in zip(best[0], best[1], strict=True)]
    return cells


# ------------------------------------------------------------------ start and refinement
def _scale(reg: _Regression, theta: np.ndarray, keep: np.ndarray | None, floor: np.ndarray
           ) -> np.ndarray:
    """Robust residual scale (per fitted row, data units) of the equations in ``keep`` (all
    when None): 1.4826 MAD, over an evenly strided subsample of at most ``SCALE_SAMPLE``
    equations of a long log."""
    N = reg.Z.shape[0]
    idx = np.arange(N) if keep is None else np.flatnonzero(keep)
    if idx.size > SCALE_SAMPLE:
        idx = idx[np.linspace(0, idx.size - 1, SCALE_SAMPLE).astype(np.intp)]
    return _mad(reg.Y[idx] - reg.Z[idx] @ theta, floor)


def _mad(R: np.ndarray, floor: np.ndarray) -> np.ndarray:
    if R.shape[0] == 0:
        return floor.copy()
    s = 1.4826 * np.median(np.abs(R - np.median(R, axis=0)), axis=0)
    return np.maximum(s, floor)


def _lts_starts(reg: _Regression, rng: np.random.Generator) -> list[tuple[np.ndarray,
                                                                        np.ndarray]]:
    """FAST-LTS starts: ``(theta, scale)`` per distinct concentrated start.

    Per trimming fraction: every elemental fit is scored by its trimmed sum of squares,
    the ``LTS_PRESELECT`` best take ``LTS_PRESTEPS`` concentration steps, and the
    ``LTS_STARTS_PER_FRACTION`` best of those are concentrated to convergence."""
    N, p = reg.Z.shape
    sub = np.arange(N) if N <= LTS_SAMPLE else np.linspace(0, N - 1, LTS_SAMPLE).astype(np.intp)
    Zs, Ys = reg.Z[sub] / reg.scale, reg.Y[sub] / reg.yscale
    n_eq = sub.size
    if n_eq <= p:
        return []
    clean = 0.5**p  # chance that p equations avoid every spoiled one at half spoiled
    K = int(np.clip(math.ceil(math.log(LTS_MISS_PROBABILITY) / math.log1p(-clean)),
                    LTS_MIN_SUBSETS, LTS_MAX_SUBSETS))
    pick = np.argsort(rng.random((K, n_eq)), axis=1)[:, :p]
    Zk, Yk = Zs[pick], Ys[pick]
    sv = np.linalg.svd(Zk, compute_uv=False)
    ok = sv[:, -1] > 1e-10 * sv[:, 0]
    if not np.any(ok):
        return []
    thetas = np.linalg.solve(Zk[ok], Yk[ok])  # (K, p, q)
    res = Ys[None] - Zs[None] @ thetas
    d = np.sort(np.einsum("kij,kij->ki", res, res), axis=1)

    def concentrate(t: np.ndarray, h: int, steps: int) -> tuple[np.ndarray, float]:
        for _ in range(steps):
            dd = np.einsum("ij,ij->i", Ys - Zs @ t, Ys - Zs @ t)
            keep = np.argpartition(dd, h - 1)[:h]
            Zk = Zs[keep]
            try:  # normal equations of the column-scaled data: well conditioned here
                t_new = np.linalg.solve(Zk.T @ Zk, Zk.T @ Ys[keep])
            except np.linalg.LinAlgError:
                t_new = np.linalg.lstsq(Zk, Ys[keep], rcond=None)[0]
            converged = np.max(np.abs(t_new - t)) <= 1e-12 * max(np.max(np.abs(t)), 1.0)
            t = t_new
            if converged:
                break
        dd = np.einsum("ij,ij->i", Ys - Zs @ t, Ys - Zs @ t)
        return t, float(np.sum(np.partition(dd, h - 1)[:h]))

    starts: list[tuple[np.ndarray, np.ndarray]] = []
    for frac in LTS_FRACTIONS:
        h = (n_eq + p + 1) // 2 if frac >= 0.5 else max(int(math.ceil(frac * n_eq)), 2 * p)
        h = min(h, n_eq)
        alpha = h / n_eq
        zq = norm.ppf((1 + alpha) / 2)
        consistency = 1 - 2 * zq * norm.pdf(zq) / alpha if alpha < 1 else 1.0
        objective = d[:, :h].sum(axis=1)
        pre = [concentrate(thetas[b], h, LTS_PRESTEPS)
               for b in np.argsort(objective)[:LTS_PRESELECT if N <= LTS_SAMPLE
                                              else LTS_PRESELECT_LONG_LOG]]
        pre.sort(key=lambda tp: tp[1])
        taken = 0
        per_fraction = LTS_STARTS_PER_FRACTION if N <= LTS_SAMPLE else LTS_STARTS_LONG_LOG
        for t, _ in pre:
            if taken == per_fraction:
                break
            t, _ = concentrate(t, h, LTS_CSTEPS)
            theta = t * reg.yscale / reg.scale[:, None]
            if any(np.allclose(theta, t0, rtol=1e-9, atol=0) for t0, _ in starts):
                continue
            dd = np.einsum("ij,ij->i", Ys - Zs @ t, Ys - Zs @ t)
            keep = np.argpartition(dd, h - 1)[:h]
            Rk = reg.Y[sub[keep]] - reg.Z[sub[keep]] @ theta
            scale = np.sqrt(np.einsum("ij,ij->j", Rk, Rk) / (h * consistency))
            starts.append((theta, scale))
            taken += 1
    if N > LTS_SAMPLE and starts:
        floor = SCALE_FLOOR * reg.yscale
        spread = [float(np.sum(np.log(_mad(reg.Y[sub] - reg.Z[sub] @ t, floor) / reg.yscale)))
                  for t, _ in starts]
        starts = [starts[int(np.argmin(spread))]]
    return starts


def _refine(reg: _Regression, gram: _Gram, smap: _SampleMap, theta: np.ndarray,
            s: np.ndarray, floor: np.ndarray, memo: dict):
    """Sample-level concentration steps from ``theta``: ``(theta, cells, scale)``.

    After the joint fit the state (``[A B]``, errors, scale) depends on the set of
    samples alone, so a set that an earlier start went through (``memo``) ends where that
    start ended."""
    history: list[tuple[frozenset, np.ndarray, list, np.ndarray]] = []
    exhaustive = False
    result = None
    for _ in range(ROBUST_MAX_ROUNDS):
        R = reg.Y - reg.Z @ theta
        cells = _explain(R, s, theta, smap, exhaustive=exhaustive)
        if len({c[0] for c in cells}) > MAX_SPURIOUS_FRACTION * smap.rows:
            result = (theta, cells, s)
            break
        key = frozenset(c[:3] for c in cells)
        if key in memo:
            result = memo[key]
            break
        try:
            theta, cells = _joint(reg, gram, smap, cells, theta, s)
        except np.linalg.LinAlgError:
            # repairing these samples leaves the regressors rank-deficient: no model is
            # identifiable with them spurious, so this set is not the answer; the start ends
            # where it stood before it (nothing repaired, if it was its first set)
            result = history[-1][1:] if history else (theta, [], s)
            break
        untouched = ~smap.touched(cells)
        s = _scale(reg, theta, untouched, floor)
        seen = [h[0] for h in history]
        history.append((key, theta, cells, s))
        if key in seen:
            if not exhaustive and _neighbours(cells):
                # a fixed point with samples close enough to share a window: greedy
                # choices can need more of them than the truth; look for fewer once more
                exhaustive = True
                continue
            # a fixed point or a cycle between sets: the fewest samples of the cycle
            cycle = history[seen.index(key):]
            _, theta, cells, s = min(cycle, key=lambda h: (len(h[0]), float(np.sum(
                np.log(h[3])))))
            break
    if result is None:
        result = (theta, cells, s)
    for h in history:
        memo[h[0]] = result
    return result


def _neighbours(cells) -> bool:
    """Whether two of the samples are close enough (within 3 rows) to share a window."""
    rows = sorted(c[0] for c in cells)
    return any(b - a <= 3 for a, b in zip(rows[:-1], rows[1:], strict=True))


def _joint(reg: _Regression, gram: _Gram, smap: _SampleMap, cells, theta: np.ndarray,
           s: np.ndarray):
    """The errors of ``cells`` and ``[A B]`` estimated jointly: least squares over both.

    Variable projection: ``[A B]`` is the least-squares fit for given errors; the errors
    take Gauss-Newton steps on the residual with ``[A B]`` projected out (Kaufman's
    approximation; the projection needs only the equations the samples touch, through
    ``S^T S - (Z^T S)^T (Z^T Z)^-1 (Z^T S)``)."""
    theta = gram.solve(smap, cells)
    if not cells:
        return theta, cells
    keys = [c[:3] for c in cells]
    delta = np.array([c[3] for c in cells])
    q = reg.Y.shape[1]

    def with_delta():
        return [(*k, float(v)) for k, v in zip(keys, delta, strict=True)]

    for _ in range(JOINT_MAX_ITER):
        eqs, S = smap.patterns(keys, theta, s)  # (len(eqs) * q, K), standardized
        idx = np.asarray(eqs, dtype=np.intp)
        current = with_delta()
        Zt, Yt = gram.repaired_rows(smap, current, idx)  # column-scaled
        eta = theta * reg.scale[:, None] / reg.yscale
        r = ((Yt - Zt @ eta) * (reg.yscale / s)).reshape(-1)  # standardized residual
        G, _ = gram.normal(smap, current)
        Gi = np.linalg.inv(G)
        H = S.T @ S
        Sj = S.reshape(len(eqs), q, -1)
        for j in range(q):
            # the output's standardized residual is (Ys - Zs eta)_j * yscale_j / s_j
            ZS = Zt.T @ Sj[:, j, :]
            H -= (ZS.T @ Gi @ ZS)
        H[np.diag_indices_from(H)] += PATTERN_RIDGE * max(np.trace(H) / H.shape[0], 1e-300)
        step = np.linalg.solve(H, S.T @ r)
        delta = delta + step
        theta = gram.solve(smap, with_delta())
        if np.max(np.abs(step)) <= JOINT_RTOL * max(np.max(np.abs(delta)), 1e-300):
            break
    return theta, with_delta()


def robust_fit(d: _Data, reg: _Regression) -> RobustOutcome:
    """Find the spurious samples of ``d`` and repair them (see the module docstring).

    Raises
    ------
    IdentificationError
        No start finds a solution with at most ``MAX_SPURIOUS_FRACTION`` of the rows
        spurious: the data do not follow one linear model.
    """
    smap = _SampleMap(d, reg)
    gram = _Gram(reg)
    floor = SCALE_FLOOR * reg.yscale
    rng = np.random.default_rng(ROBUST_SEED)
    best = None
    plain = gram.solve(smap, [])
    starts = _lts_starts(reg, rng) + [(plain, _scale(reg, plain, None, floor))]
    found = []
    memo: dict = {}
    for theta0, s0 in starts:
        theta, cells, s = _refine(reg, gram, smap, theta0, np.maximum(s0, floor), floor, memo)
        rows = {c[0] for c in cells}
        if len(rows) > MAX_SPURIOUS_FRACTION * smap.rows:
            continue
        found.append((theta, cells, s, smap.touched(cells)))
    # Judge every solution on the equations none of them touches: a solution gains nothing
    # by calling one more sample spurious.
    common = ~np.any([f[3] for f in found], axis=0) if found else None
    for theta, cells, s, touched in found:
        judge = common if np.count_nonzero(common) > reg.Z.shape[1] else ~touched
        count = np.count_nonzero(judge)
        if count <= reg.Z.shape[1]:
            continue
        crit = float(np.sum(np.log(_scale(reg, theta, judge, floor) / reg.yscale)))
        # scales that agree within a MAD's own sampling error (relative 1.17 / sqrt(n) per
        # fitted row) are equally good: then the fewer spurious samples win
        tie = MAD_RELATIVE_ERROR * math.sqrt(reg.Y.shape[1] / min(count, SCALE_SAMPLE))
        if best is None or crit < best[0] - tie or (crit <= best[0] + tie and len(cells) < len(
                best[2])):
            best = (crit, theta, cells, s)
    if best is None:
        raise IdentificationError(
            f"{d.source}: robust mode found no model that more than "
            f"{100 * (1 - MAX_SPURIOUS_FRACTION):.0f}% of the samples follow; the data do "
            "not follow one linear model; check the log"
        )
    _, theta, cells, s = best
    out = tuple((int(row), "state" if kind == _STATE else "input", int(col), float(delta))
                for row, kind, col, delta in sorted(cells))
    repaired = smap.repair(reg, cells) if cells else reg
    return RobustOutcome(out, repaired, s)
