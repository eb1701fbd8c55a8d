"""Model-error study: deadbeat feedback when the model is wrong.

The paper changed "the components of A and B arbitrarily by 10%" and found the
deadbeat loop still settled, "in some cases [taking] an extra 6 steps". Here
every entry is scaled independently by ``1 + F u`` with ``u`` uniform on
``[-1, 1]`` (a relative perturbation: structural zeros stay zero), from a
seeded generator, and all draws are simulated at once. Two readings:

``design="nominal"`` (default)
    the nominal gain drives each perturbed model (the plant is wrong);
``design="perturbed"``
    the paper's wording: the gain is designed on each perturbed ("incorrect")
    model and drives the nominal one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .._checks import as_count, as_fraction, as_vector, one_of, renamed
from .._repr import short_repr
from ..errors import ModelError
from ..models import DiscreteModel
from ._saturation import (
    DEFAULT_STEPS,
    MAX_TRAJECTORY_BYTES,
    _gain,
    _limit,
    _steps,
    _tol,
    settled_per_run,
    simulate_batch,
)

#: The two readings of the study (the module docstring).
DESIGNS = ("nominal", "perturbed")

__all__ = ["RobustnessResult", "robustness_study", "perturbed_models", "MAX_DRAWS",
           "MAX_STUDY_STEPS"]

#: Most perturbed models in one study: a failure fraction is then known to
#: +-0.3% (95%), far finer than the perturbation model itself.
MAX_DRAWS = 100_000
#: Most simulated steps in one study, draws times steps: 1e8 take about 20 s at
#: n = 4 (2e7 measured at 3.8 s). Both bounds are checked before any work.
MAX_STUDY_STEPS = 100_000_000

#: Draws simulated per batch (bounds memory at ~30 MB for n = 4 and 1000 steps).
_CHUNK = 256


@dataclass(frozen=True, eq=False)
class RobustnessResult:
    """The distribution of settling over perturbed plants.

    Attributes
    ----------
    perturb : float
        Largest relative change of each entry of ``A`` and ``B``.
    draws : int
    seed : int
    nominal_settled_step : int or None
        Settling step on the unperturbed model.
    settled_steps : (draws,) ndarray of int
        Per draw, the settling step, or -1 where the run did not settle.
    extra_steps : (k,) ndarray of int
        ``settled_steps - nominal_settled_step`` over the draws that settled.
    failed_fraction : float
        Fraction of draws that did not settle within the run.
    spectral_radius : (draws,) ndarray
        ``max |eig(A_p + B_p G)|`` of each perturbed linear loop.
    tol : float
        Settling tolerance used.
    """

    perturb: float
    draws: int
    seed: int
    nominal_settled_step: int | None
    settled_steps: np.ndarray
    extra_steps: np.ndarray
    failed_fraction: float
    spectral_radius: np.ndarray
    tol: float

    def __repr__(self) -> str:
        return short_repr(self)

    @property
    def max_extra_steps(self) -> int | None:
        """The most extra steps any settling draw took (None if none settled)."""
        return int(self.extra_steps.max()) if self.extra_steps.size else None

    def plot(self, *, title: str | None = None):
        """The number of draws against their extra steps to settle (failures apart).

        Examples
        --------
        >>> from deadbeat.models import load_model
        >>> from deadbeat.synthesis import deadbeat_gain
        >>> from deadbeat.analysis import robustness_study
        >>> m = load_model("experiment")
        >>> r = robustness_study(m, deadbeat_gain(m), [-30, -10, 0, 0], perturb=0.01, draws=50)
        >>> r.plot().axes[0].get_xlabel()
        'extra steps to settle (samples)'
        """
        from .._plotting import new_figure, style_axes

        fig, (ax,) = new_figure(rows=1)
        hist = self.histogram()
        ax.bar(list(hist), list(hist.values()), width=0.8, label="settled draws")
        style_axes(ax, xlabel="extra steps to settle (samples)", ylabel="draws", legend=True,
                   title=title or f"{self.draws} models within {self.perturb:.0%}: "
                   f"{self.failed_fraction:.1%} never settle")
        return fig

    def histogram(self) -> dict[int, int]:
        """Extra steps to the number of draws that took them."""
        values, counts = np.unique(self.extra_steps, return_counts=True)
        return {int(v): int(c) for v, c in zip(values, counts, strict=True)}


def perturbed_models(model: DiscreteModel, *, perturb: float, draws: int, seed: int = 0):
    """The perturbed ``A`` (draws, n, n) and ``B`` (draws, n, m) of a study.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.analysis import perturbed_models
    >>> A, B = perturbed_models(load_model("experiment"), perturb=0.1, draws=3, seed=1)
    >>> A.shape, B.shape
    ((3, 4, 4), (3, 4, 1))
    """
    perturb = _perturb(perturb)
    draws = _draws(draws)
    _check_study_size(model, draws, 1)
    rng = np.random.default_rng(seed)
    A = model.A * (1 + perturb * rng.uniform(-1, 1, (draws, *model.A.shape)))
    B = model.B * (1 + perturb * rng.uniform(-1, 1, (draws, *model.B.shape)))
    return A, B


def _perturb(value) -> float:
    return as_fraction(value, "perturb")


def _draws(value) -> int:
    return as_count(value, "draws", maximum=MAX_DRAWS, why="(MAX_DRAWS)")


def _check_study_size(model: DiscreteModel, draws: int, steps: int) -> None:
    if draws * steps > MAX_STUDY_STEPS:
        raise ModelError(f"{draws} draws of {steps} steps are {draws * steps:.3g} simulated "
                         f"steps; a study runs at most {MAX_STUDY_STEPS:.0e} (MAX_STUDY_STEPS)")
    # The perturbed A and B (and the uniform draws that make them) are held at once.
    need = 3 * draws * model.n * (model.n + model.m) * 8
    if need > MAX_TRAJECTORY_BYTES:
        raise ModelError(f"{draws} perturbed models of {model.n} states would need about "
                         f"{need / 2**30:.1f} GiB (at most {MAX_TRAJECTORY_BYTES / 2**30:g} "
                         "GiB, MAX_TRAJECTORY_BYTES)")


def robustness_study(
    model: DiscreteModel,
    G,
    x0,
    *,
    perturb: float,
    draws: int,
    seed: int = 0,
    umax=None,
    steps: int = DEFAULT_STEPS,
    tol: float | None = None,
    design: str = "nominal",
    progress: Callable[[int, int], None] | None = None,
    limit=None,
) -> RobustnessResult:
    """Deadbeat feedback over ``draws`` randomly perturbed models.

    Parameters
    ----------
    model : DiscreteModel
        The nominal (design) model.
    G : (m, n) array_like
        The nominal gain (``deadbeat_gain(model.A, model.B).G``).
    x0 : (n,) array_like
        Initial error.
    perturb : float
        Each entry of ``A`` and ``B`` is scaled by ``1 + perturb * u``, ``u ~ U[-1, 1]``.
    draws : int
        Number of perturbed models.
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same study.
    umax : float or (m,) array_like, optional
        Saturation levels (default: none).
    steps, tol :
        Run length and settling tolerance (as in :func:`saturated_deadbeat`).
    design : str
        ``"nominal"``: ``G`` drives each perturbed model. ``"perturbed"``: a
        deadbeat gain designed on each perturbed model (``deadbeat_gain``)
        drives the nominal model (``G`` is then the nominal loop's gain, used
        for ``nominal_settled_step``); a draw whose model is not controllable
        counts as failed.
    progress : callable, optional
        Called as ``progress(done, total)`` as the draws are designed (with
        ``design="perturbed"``) and simulated (the command line's progress bar).
    limit : float or (m,) array_like, optional
        Deprecated name of ``umax`` (warns).

    Returns
    -------
    RobustnessResult
        ``spectral_radius`` is that of the loop actually run.

    Raises
    ------
    ModelError
        ``perturb`` outside ``[0, 1)``, ``draws`` not a positive integer or
        above :data:`MAX_DRAWS`, ``draws * steps`` above
        :data:`MAX_STUDY_STEPS`, an unknown ``design``, bad shapes.

    Examples
    --------
    >>> from deadbeat.models import load_model
    >>> from deadbeat.synthesis import deadbeat_gain
    >>> from deadbeat.analysis import robustness_study
    >>> m = load_model("experiment"); G = deadbeat_gain(m.A, m.B).G
    >>> r = robustness_study(m, G, [-30, -10, 0, 0], perturb=0.0, draws=4)
    >>> r.failed_fraction, r.extra_steps.tolist()
    (0.0, [0, 0, 0, 0])
    """
    G = _gain(model, G)
    x = as_vector(x0, model.n, "x0")
    perturb = _perturb(perturb)
    draws = _draws(draws)
    K = _steps(steps)
    _check_study_size(model, draws, K)
    t = _tol(tol, x)
    lim = _limit(renamed(umax, limit, "umax", "limit"), model.m)
    lim_row = np.full(model.m, np.inf) if lim is None else lim
    nominal, _ = simulate_batch(model.A, model.B, G, x[None], lim_row[None], K)
    nominal_step = int(settled_per_run(nominal, t)[0])
    one_of(design, DESIGNS, "design")
    Ap, Bp = perturbed_models(model, perturb=perturb, draws=draws, seed=seed)
    designable = np.ones(draws, dtype=bool)
    if design == "nominal":
        A, B, Gs = Ap, Bp, G
    else:
        from ..errors import NotControllableError
        from ..synthesis import deadbeat_gain

        Gs = np.empty((draws, model.m, model.n))
        for i in range(draws):
            try:
                Gs[i] = deadbeat_gain(Ap[i], Bp[i]).G
            except NotControllableError:
                Gs[i] = 0.0
                designable[i] = False
            if progress is not None and (i + 1) % _CHUNK == 0:
                progress(i + 1, 2 * draws)
        A, B = model.A, model.B
    steps_out = np.empty(draws, dtype=int)
    for i in range(0, draws, _CHUNK):
        sl = slice(i, min(i + _CHUNK, draws))
        P = sl.stop - sl.start
        states, _ = simulate_batch(
            A if A.ndim == 2 else A[sl], B if B.ndim == 2 else B[sl],
            Gs if Gs.ndim == 2 else Gs[sl], np.broadcast_to(x, (P, model.n)),
            np.broadcast_to(lim_row, (P, model.m)), K,
        )
        steps_out[sl] = settled_per_run(states, t)
        if progress is not None:
            done = sl.stop + (draws if design == "perturbed" else 0)
            progress(done, 2 * draws if design == "perturbed" else draws)
    steps_out[~designable] = -1
    radius = np.max(np.abs(np.linalg.eigvals(A + B @ Gs)), axis=-1)
    radius = np.broadcast_to(radius, (draws,)).copy()
    ok = steps_out >= 0
    nominal_settled = nominal_step if nominal_step >= 0 else None
    extra = steps_out[ok] - nominal_step if nominal_settled is not None else np.zeros(0, int)
    for arr in (steps_out, extra, radius):
        arr.setflags(write=False)
    return RobustnessResult(
        perturb=perturb, draws=draws, seed=int(seed), nominal_settled_step=nominal_settled,
        settled_steps=steps_out, extra_steps=extra, failed_fraction=float(1 - ok.mean()),
        spectral_radius=radius, tol=t,
    )
