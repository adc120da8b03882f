"""Online re-evaluation during execution: per-step signals and a functional conformal alarm band.

The paper routes once, on the first frame. The monitor watches every chunk boundary of an acting episode:

- **Signals** (higher = more unusual), from what a Step computes anyway:

  - ``gmm_fused``: S_GMM (Eq. 2) of the step's z_vis fused with the episode's z_text, against a shrunk GMM
    fitted on successful rollouts' steps at comparable normalised progress (``n_progress_bins`` equal-width
    bins of t / horizon, one GMM per bin);
  - ``knn_vision``: S_kNN (Eq. 3) of the step's z_vis against the same bin's successful steps;
  - ``action_disagreement`` (VLA-FAIL's chunk consistency, :func:`chunk_disagreement`): the mean L2 distance
    between the still-unexecuted tail of the previous chunk and the new chunk's head over the same timesteps;
  - ``probe`` (SAFE's MLP, a baseline kept beside the alarm): :class:`~detector.baselines.SafeMLPDetector` on
    the step's fused PCA projection with the normalised time appended, trained on successes and failures.

- **Threshold** (:class:`FunctionalConformalBand`, the time-varying band of SAFE and FAIL-Detect): on one half of
  held-out successful trajectories, a centre c_k(tau) and scale sigma_k(tau) per signal and progress cell; on the
  other half, each trajectory's statistic max over its steps and signals of (s_k - c_k) / sigma_k, and q the
  ceil((n + 1)(1 - alpha))-th smallest of those n statistics. The band is c_k + q sigma_k; an episode alarms at
  its first step where some signal lies strictly above it. A fresh successful trajectory exchangeable with the
  calibration ones has statistic > q with probability at most alpha, so at most alpha of successful episodes
  alarm, in expectation (and at least alpha - 1 / (n + 1) for continuous statistics).

Fitting follows scikit-learn's contract (hyper-parameters in ``__init__``, ``fit`` returns self, fitted attributes
end in ``_``). :meth:`StepMonitor.start_episode` gives the per-episode serving state: the text half of the fused
projection is computed once, so a step costs two small GEMMs, K Mahalanobis distances and a 1-NN search.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_is_fitted

from detector.baselines import SafeMLPDetector
from detector.conformal import conformal_quantile, minimum_rows
from detector.dataset import Dataset, unit_rows
from detector.estimators import FeatureProjector, NearestNeighborDetector, ShrunkGaussianMixture

F32 = npt.NDArray[np.float32]
Array = npt.NDArray[np.floating]

EMBEDDING_SIGNALS = ("gmm_fused", "knn_vision")
DISAGREEMENT = "action_disagreement"
PROBE = "probe"
SIGNALS = (*EMBEDDING_SIGNALS, DISAGREEMENT, PROBE)
# A trajectory with no finite score can never alarm: its statistic is the lowest finite number, so it still
# counts in the conformal rank (conformal_quantile takes finite scores only).
_NEVER = float(np.finfo(np.float64).min)


# ----------------------------------------------------------------------------- chunk consistency


def chunk_disagreement(previous: npt.ArrayLike, executed: int, new: npt.ArrayLike) -> float:
    """Mean L2 distance between ``previous[executed:]`` and ``new`` over the timesteps both cover.

    ``previous`` (Tp, A) is the last chunk, of which ``executed`` actions ran before ``new`` (Tn, A) was
    predicted; both then plan the same timesteps executed .. Tp - 1 of the old chunk, i.e. 0 .. Tp - executed - 1
    of the new one. NaN when they share none (the whole previous chunk ran): the signal is then unknown.
    """
    prev = np.asarray(previous, dtype=np.float64)
    nxt = np.asarray(new, dtype=np.float64)
    for name, chunk in (("previous", prev), ("new", nxt)):
        if chunk.ndim != 2 or chunk.shape[0] == 0:
            raise ValueError(f"{name}: must be a non-empty (T, action_dim) chunk, got shape {chunk.shape}")
        if not np.isfinite(chunk).all():
            raise ValueError(f"{name}: contains NaN or Inf")
    if prev.shape[1] != nxt.shape[1]:
        raise ValueError(f"new: has action_dim {nxt.shape[1]} but previous has {prev.shape[1]}")
    if isinstance(executed, bool) or not isinstance(executed, int | np.integer) or executed < 0:
        raise ValueError(f"executed: must be a non-negative int, got {executed!r}")
    overlap = min(prev.shape[0] - int(executed), nxt.shape[0])
    if overlap <= 0:
        return math.nan
    diff = prev[int(executed) : int(executed) + overlap] - nxt[:overlap]
    return float(np.mean(np.sqrt(np.vecdot(diff, diff))))


# ----------------------------------------------------------------------------- the conformal band


def _progress_cells(progress: Array, n_cells: int) -> npt.NDArray[np.int64]:
    """Equal-width cell of each normalised progress value in [0, 1] (values outside are clipped)."""
    return np.clip((np.asarray(progress, dtype=np.float64) * n_cells).astype(np.int64), 0, n_cells - 1)


def _check_trajectories(scores: Array, progress: Array, valid: npt.NDArray[np.bool_]) -> None:
    if scores.ndim != 3:
        raise ValueError(f"scores: must be (N, T, K), got shape {scores.shape}")
    if progress.shape != scores.shape[:2]:
        raise ValueError(f"progress: must have shape {scores.shape[:2]}, got {progress.shape}")
    if valid.shape != scores.shape[:2] or valid.dtype != np.bool_:
        raise ValueError(f"valid: must be bool of shape {scores.shape[:2]}, got {valid.dtype} {valid.shape}")
    if np.isinf(scores[valid]).any():
        raise ValueError("scores: contains Inf (NaN marks an unknown score)")
    if not np.isfinite(progress[valid]).all():
        raise ValueError("progress: contains NaN or Inf at a valid step")


class FunctionalConformalBand(BaseEstimator):
    """Time-varying threshold over K score trajectories with a split-conformal false-alarm guarantee.

    ``fit(scores, progress, valid)`` takes successful trajectories only: ``scores`` (N, T, K) (NaN where a
    signal is unknown: it never alarms and is left out of every statistic), ``progress`` (N, T) normalised time
    in [0, 1], ``valid`` (N, T) bool. A seeded ``calibration_fraction`` of the episodes calibrates q; the rest fit
    ``center_`` and ``scale_`` (``n_cells`` progress cells x K: mean and standard deviation, the scale floored at
    ``min_scale`` times the signal's overall spread; cells without data take the nearest filled cell's values).
    ``quantile_`` is q; ``threshold(progress)`` is the band c + q sigma. See the module docstring.
    """

    def __init__(
        self,
        alpha: float = 0.05,
        n_cells: int = 10,
        calibration_fraction: float = 0.5,
        min_scale: float = 1e-3,
        random_state: int = 0,
    ) -> None:
        self.alpha = alpha
        self.n_cells = n_cells
        self.calibration_fraction = calibration_fraction
        self.min_scale = min_scale
        self.random_state = random_state

    def _check_params(self) -> None:
        if not 0.0 < float(self.alpha) < 1.0:
            raise ValueError(f"alpha: must be in (0, 1), got {self.alpha}")
        if int(self.n_cells) < 1:
            raise ValueError(f"n_cells: must be >= 1, got {self.n_cells}")
        if not 0.0 < float(self.calibration_fraction) < 1.0:
            raise ValueError(f"calibration_fraction: must be in (0, 1), got {self.calibration_fraction}")
        if not float(self.min_scale) > 0:
            raise ValueError(f"min_scale: must be > 0, got {self.min_scale}")

    def fit(
        self, scores: npt.ArrayLike, progress: npt.ArrayLike, valid: npt.ArrayLike
    ) -> FunctionalConformalBand:
        self._check_params()
        values = np.asarray(scores, dtype=np.float64)
        times = np.asarray(progress, dtype=np.float64)
        mask = np.asarray(valid)
        _check_trajectories(values, times, mask)
        n = values.shape[0]
        n_cal = int(round(float(self.calibration_fraction) * n))
        needed = minimum_rows(float(self.alpha))
        if n_cal < needed or n - n_cal < 1:
            raise ValueError(
                f"scores: alpha={self.alpha} needs at least {needed} calibration successes and one to fit the "
                f"band's shape, got {n} successful trajectories ({n_cal} for calibration)"
            )
        order = np.random.default_rng(int(self.random_state)).permutation(n)
        cal, shape = np.sort(order[:n_cal]), np.sort(order[n_cal:])
        self._fit_shape(values[shape], times[shape], mask[shape])
        statistics = self.statistics(values[cal], times[cal], mask[cal])
        quantile = conformal_quantile(statistics, float(self.alpha))
        if quantile is None:  # excluded by the minimum_rows check above
            raise ValueError(f"scores: too few calibration successes for alpha={self.alpha}")
        self.quantile_ = float(quantile)
        self.n_calibration_ = n_cal
        self.n_shape_ = int(shape.size)
        self.calibration_rows_ = cal
        return self

    def _fit_shape(self, values: Array, times: Array, mask: npt.NDArray[np.bool_]) -> None:
        n_cells, n_signals = int(self.n_cells), values.shape[2]
        cells = _progress_cells(times, n_cells)
        center = np.full((n_cells, n_signals), np.nan)
        scale = np.full((n_cells, n_signals), np.nan)
        for k in range(n_signals):
            column = values[..., k]
            known = mask & np.isfinite(column)
            if not known.any():
                raise ValueError(f"scores: signal {k} has no finite value on the band's fit trajectories")
            spread = float(column[known].std())
            floor = float(self.min_scale) * max(spread, 1e-12)
            for cell in range(n_cells):
                here = column[known & (cells == cell)]
                if here.size:
                    center[cell, k] = here.mean()
                    scale[cell, k] = max(float(here.std()), floor) if here.size > 1 else max(spread, floor)
            filled = np.flatnonzero(np.isfinite(center[:, k]))
            nearest = filled[np.argmin(np.abs(np.arange(n_cells)[:, None] - filled[None, :]), axis=1)]
            center[:, k], scale[:, k] = center[nearest, k], scale[nearest, k]
        self.center_: Array = center
        self.scale_: Array = scale
        self.n_signals_ = n_signals

    def standardised(self, scores: Array, progress: Array) -> Array:
        """(s - c(tau)) / sigma(tau) for scores (..., K) at progress (...); NaN stays NaN. No validation."""
        cells = _progress_cells(progress, self.center_.shape[0])
        return (np.asarray(scores, dtype=np.float64) - self.center_[cells]) / self.scale_[cells]

    def statistics(self, scores: Array, progress: Array, valid: npt.NDArray[np.bool_]) -> Array:
        """Each trajectory's max over valid steps and known signals of the standardised score (N,)."""
        z = self.standardised(scores, progress)
        z = np.where(valid[..., None] & np.isfinite(z), z, -np.inf)
        stat = z.reshape(z.shape[0], -1).max(axis=1, initial=-np.inf)
        return np.where(np.isfinite(stat), stat, _NEVER)

    def threshold(self, progress: npt.ArrayLike) -> Array:
        """The band c + q sigma at each progress value: (..., K)."""
        check_is_fitted(self, "quantile_")
        cells = _progress_cells(np.asarray(progress, dtype=np.float64), self.center_.shape[0])
        return self.center_[cells] + self.quantile_ * self.scale_[cells]

    def exceeded(self, scores: npt.ArrayLike, progress: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Which signals lie strictly above the band (..., K); an unknown (NaN) score never does."""
        values = np.asarray(scores, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return np.asarray(values > self.threshold(progress))

    def first_alarm(
        self, scores: npt.ArrayLike, progress: npt.ArrayLike, valid: npt.ArrayLike
    ) -> npt.NDArray[np.int64]:
        """Index of each trajectory's first alarming step, -1 where it never alarms (N,)."""
        values = np.asarray(scores, dtype=np.float64)
        times = np.asarray(progress, dtype=np.float64)
        mask = np.asarray(valid)
        _check_trajectories(values, times, mask)
        fired = self.exceeded(values, times).any(axis=-1) & mask
        return np.where(fired.any(axis=1), np.argmax(fired, axis=1), -1).astype(np.int64)

    def arrays(self) -> dict[str, np.ndarray]:
        check_is_fitted(self, "quantile_")
        return {"center": self.center_, "scale": self.scale_, "quantile": np.array([self.quantile_])}

    @classmethod
    def from_arrays(
        cls, params: Mapping[str, Any], arrays: Mapping[str, np.ndarray]
    ) -> FunctionalConformalBand:
        band = cls(**params)
        band._check_params()
        center, scale = np.asarray(arrays["center"], np.float64), np.asarray(arrays["scale"], np.float64)
        quantile = np.asarray(arrays["quantile"], np.float64)
        if center.ndim != 2 or center.shape != scale.shape or center.shape[0] != int(band.n_cells):
            raise ValueError(f"band: center {center.shape} / scale {scale.shape} must be ({band.n_cells}, K)")
        if quantile.shape != (1,) or not np.isfinite(quantile).all():
            raise ValueError(f"band: quantile must be one finite number, got {quantile}")
        if not (np.isfinite(center).all() and np.isfinite(scale).all() and (scale > 0).all()):
            raise ValueError("band: center and scale must be finite, the scale positive")
        band.center_, band.scale_, band.quantile_ = center, scale, float(quantile[0])
        band.n_signals_ = int(center.shape[1])
        return band


# ----------------------------------------------------------------------------- rollouts with per-step arrays


@dataclass(frozen=True)
class Rollouts:
    """Per-step arrays of N episodes (the dataset's ``steps_*`` arrays with each episode's z_text and outcome)."""

    z_vis: F32  # (N, T, Dv)
    z_text: F32  # (N, Dt)
    t: npt.NDArray[np.int32]  # (N, T) env step of each entry
    valid: npt.NDArray[np.bool_]  # (N, T)
    outcome: npt.NDArray[np.int8]  # (N,)
    disagreement: F32 | None = None  # (N, T), NaN where unknown

    def __post_init__(self) -> None:
        n, steps = self.valid.shape
        if self.z_vis.shape[:2] != (n, steps) or self.t.shape != (n, steps) or self.outcome.shape != (n,):
            raise ValueError(
                f"rollouts: z_vis {self.z_vis.shape}, t {self.t.shape}, outcome {self.outcome.shape} "
                f"do not fit valid {self.valid.shape}"
            )
        if self.z_text.shape[0] != n:
            raise ValueError(f"rollouts: z_text has {self.z_text.shape[0]} rows, expected {n}")
        if self.disagreement is not None and self.disagreement.shape != (n, steps):
            raise ValueError(f"rollouts: disagreement must have shape {(n, steps)}")

    def __len__(self) -> int:
        return int(self.valid.shape[0])

    @classmethod
    def from_dataset(cls, dataset: Dataset, rows: npt.ArrayLike | None = None) -> Rollouts:
        if dataset.steps_z_vis is None or dataset.steps_valid is None or dataset.steps_t is None:
            raise ValueError(
                "dataset: the monitor needs the per-step arrays steps_z_vis, steps_valid, steps_t"
            )
        idx = np.arange(len(dataset)) if rows is None else np.asarray(rows)
        disagreement = dataset.steps_action_disagreement
        return cls(
            z_vis=dataset.steps_z_vis[idx],
            z_text=dataset.z_text[idx],
            t=dataset.steps_t[idx],
            valid=dataset.steps_valid[idx],
            outcome=dataset.outcome[idx],
            disagreement=None if disagreement is None else disagreement[idx],
        )

    def subset(self, rows: npt.ArrayLike) -> Rollouts:
        idx = np.asarray(rows)
        return Rollouts(
            self.z_vis[idx],
            self.z_text[idx],
            self.t[idx],
            self.valid[idx],
            self.outcome[idx],
            None if self.disagreement is None else self.disagreement[idx],
        )

    def lengths(self) -> npt.NDArray[np.float64]:
        """Each episode's length in env steps: its last valid entry's t + 1 (0 when it has none)."""
        last = np.where(self.valid, self.t, -1).max(axis=1, initial=-1)
        return (last + 1).astype(np.float64)


# ----------------------------------------------------------------------------- the monitor


@dataclass(frozen=True)
class MonitorStep:
    """One step's verdict: every signal's score and band, and whether (and by which signals) the alarm fired."""

    progress: float
    scores: dict[str, float]
    thresholds: dict[str, float]
    fired: bool
    fired_signals: tuple[str, ...] = field(default=())


class StepMonitor(BaseEstimator):
    """Per-step signals and their conformal alarm band; see the module docstring.

    ``fit(reference, calibration)``: ``reference`` rollouts give the projections, the per-progress-bin GMMs and
    kNN references (their successes) and the probe (successes and failures); the successes of ``calibration``
    (held out from ``reference``) give the band, fitted on ``alarm_signals_``: the embedding signals, and the
    chunk disagreement where the calibration rollouts have it. ``horizon`` (env steps) normalises time; None
    takes the longest episode seen in fitting. ``probe_band_`` is the baseline's own band over ``probe`` alone.
    """

    def __init__(
        self,
        alpha: float = 0.05,
        n_progress_bins: int = 4,
        n_band_cells: int = 10,
        n_components: int = 3,
        pca_components: int = 64,
        shrinkage: float = 0.01,
        horizon: int | None = None,
        probe: bool = True,
        probe_hidden: int = 64,
        probe_epochs: int = 100,
        random_state: int = 0,
    ) -> None:
        self.alpha = alpha
        self.n_progress_bins = n_progress_bins
        self.n_band_cells = n_band_cells
        self.n_components = n_components
        self.pca_components = pca_components
        self.shrinkage = shrinkage
        self.horizon = horizon
        self.probe = probe
        self.probe_hidden = probe_hidden
        self.probe_epochs = probe_epochs
        self.random_state = random_state

    def _check_params(self) -> None:
        if not 0.0 < float(self.alpha) < 1.0:
            raise ValueError(f"alpha: must be in (0, 1), got {self.alpha}")
        for name in ("n_progress_bins", "n_band_cells", "n_components", "pca_components", "probe_hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.horizon is not None and int(self.horizon) < 1:
            raise ValueError(f"horizon: must be >= 1 or None, got {self.horizon}")

    # --------------------------------------------------------------- fitting
    def fit(self, reference: Rollouts, calibration: Rollouts) -> StepMonitor:
        self._check_params()
        for name, rollouts in (("reference", reference), ("calibration", calibration)):
            if (
                rollouts.z_vis.shape[2] != reference.z_vis.shape[2]
                or rollouts.z_text.shape[1] != reference.z_text.shape[1]
            ):
                raise ValueError(f"{name}: embedding dims differ from the reference rollouts'")
            if (
                not np.isfinite(rollouts.z_vis[rollouts.valid]).all()
                or not np.isfinite(rollouts.z_text).all()
            ):
                raise ValueError(f"{name}: embeddings contain NaN or Inf at a valid step")
        seen = max(float(reference.lengths().max(initial=0)), float(calibration.lengths().max(initial=0)))
        self.horizon_ = int(self.horizon) if self.horizon is not None else max(1, int(seen))
        self.vision_dim_, self.text_dim_ = int(reference.z_vis.shape[2]), int(reference.z_text.shape[1])
        ok = reference.valid & (reference.outcome[:, None] == 1)
        if ok.sum() < 2:
            raise ValueError("reference: needs at least 2 valid steps of successful rollouts")
        episode, _ = np.nonzero(ok)
        vis = reference.z_vis[ok]
        fused = np.concatenate([unit_rows(vis), unit_rows(reference.z_text[episode])], axis=1)
        seed = int(self.random_state)
        self.vision_projector_ = FeatureProjector(int(self.pca_components), random_state=seed).fit(vis)
        self.fused_projector_ = FeatureProjector(int(self.pca_components), random_state=seed).fit(fused)
        bins = _progress_cells(reference.t[ok] / self.horizon_, int(self.n_progress_bins))
        fused_pca = self.fused_projector_.project(fused.astype(np.float64))
        vis_pca = self.vision_projector_.project(vis.astype(np.float64))
        self.mixtures_: list[ShrunkGaussianMixture] = []
        self.references_: list[NearestNeighborDetector] = []
        fitted_bins = []
        for b in range(int(self.n_progress_bins)):
            rows = bins == b
            if rows.sum() < 2:
                continue
            fitted_bins.append(b)
            self.mixtures_.append(
                ShrunkGaussianMixture(
                    int(self.n_components), shrinkage=float(self.shrinkage), random_state=seed
                ).fit(fused_pca[rows])
            )
            self.references_.append(NearestNeighborDetector(random_state=seed).fit(vis_pca[rows]))
        self._set_bins(np.asarray(fitted_bins, dtype=np.int64))
        self.probe_ = self._fit_probe(reference) if self.probe else None
        self.alarm_signals_: tuple[str, ...] = EMBEDDING_SIGNALS
        if calibration.disagreement is not None:
            successes = calibration.valid & (calibration.outcome[:, None] == 1)
            if np.isfinite(calibration.disagreement[successes]).any():
                self.alarm_signals_ = (*EMBEDDING_SIGNALS, DISAGREEMENT)
        successes = calibration.subset(np.flatnonzero(calibration.outcome == 1))
        trajectories = self.score_trajectories(successes)
        progress = successes.t / self.horizon_
        self.band_ = self._band().fit(
            self._stack(trajectories, self.alarm_signals_), progress, successes.valid
        )
        self.probe_band_ = None
        if self.probe_ is not None:
            self.probe_band_ = self._band().fit(
                self._stack(trajectories, (PROBE,)), progress, successes.valid
            )
        self.n_calibration_successes_ = len(successes)
        return self

    def _band(self) -> FunctionalConformalBand:
        return FunctionalConformalBand(
            float(self.alpha), int(self.n_band_cells), random_state=int(self.random_state)
        )

    def _set_bins(self, fitted: npt.NDArray[np.int64]) -> None:
        """Each progress bin's model: its own, or the nearest fitted bin's when it had too few steps."""
        if fitted.size == 0:
            raise ValueError("reference: no progress bin has 2 successful steps")
        self.fitted_bins_ = fitted
        all_bins = np.arange(int(self.n_progress_bins))
        self.bin_model_ = np.argmin(np.abs(all_bins[:, None] - fitted[None, :]), axis=1).astype(np.int64)

    def _fit_probe(self, reference: Rollouts) -> SafeMLPDetector | None:
        if len(np.unique(reference.outcome)) < 2:
            return None  # SAFE's probe needs failures to learn from
        features, labels = (
            self._probe_features(reference),
            np.broadcast_to(1 - reference.outcome[:, None], reference.valid.shape),
        )
        probe = SafeMLPDetector(
            hidden_dim=int(self.probe_hidden),
            epochs=int(self.probe_epochs),
            random_state=int(self.random_state),
        )
        return probe.fit(features, labels[reference.valid].astype(np.int64))

    def _probe_features(self, rollouts: Rollouts) -> Array:
        episode, _ = np.nonzero(rollouts.valid)
        fused = np.concatenate(
            [unit_rows(rollouts.z_vis[rollouts.valid]), unit_rows(rollouts.z_text[episode])], axis=1
        )
        pca = self.fused_projector_.project(fused.astype(np.float64))
        progress = np.clip(rollouts.t[rollouts.valid] / self.horizon_, 0.0, 1.0)
        return np.concatenate([pca, progress[:, None]], axis=1)

    @staticmethod
    def _stack(trajectories: Mapping[str, Array], names: tuple[str, ...]) -> Array:
        return np.stack([trajectories[name] for name in names], axis=-1)

    # --------------------------------------------------------------- batch scoring
    def score_trajectories(self, rollouts: Rollouts) -> dict[str, Array]:
        """Every signal per step (N, T), NaN at invalid steps (and where the disagreement is unknown)."""
        check_is_fitted(self, "fitted_bins_")
        shape = rollouts.valid.shape
        out = {name: np.full(shape, np.nan) for name in SIGNALS}
        if not rollouts.valid.any():
            return out
        episode, _ = np.nonzero(rollouts.valid)
        vis = rollouts.z_vis[rollouts.valid].astype(np.float64)
        fused = np.concatenate([unit_rows(vis), unit_rows(rollouts.z_text[episode])], axis=1).astype(
            np.float64
        )
        models = self.bin_model_[
            _progress_cells(rollouts.t[rollouts.valid] / self.horizon_, int(self.n_progress_bins))
        ]
        fused_pca, vis_pca = self.fused_projector_.project(fused), self.vision_projector_.project(vis)
        gmm, knn = np.empty(models.size), np.empty(models.size)
        for m in np.unique(models):
            rows = models == m
            gmm[rows] = self.mixtures_[m].distances(fused_pca[rows])
            knn[rows] = self.references_[m].distances(vis_pca[rows])
        out["gmm_fused"][rollouts.valid], out["knn_vision"][rollouts.valid] = gmm, knn
        if rollouts.disagreement is not None:
            out[DISAGREEMENT] = np.where(rollouts.valid, rollouts.disagreement, np.nan).astype(np.float64)
        probe = getattr(self, "probe_", None)
        if probe is not None:
            out[PROBE][rollouts.valid] = probe.scores(self._probe_features(rollouts))
        return out

    def alarm_statistic(self, rollouts: Rollouts, scores: Mapping[str, Array] | None = None) -> Array:
        """The alarm's standardised score per step (N, T): max over alarm signals of (s - c) / sigma; -inf invalid.
        ``scores``: :meth:`score_trajectories` of the same rollouts, when the caller has them already."""
        check_is_fitted(self, "band_")
        if scores is None:
            scores = self.score_trajectories(rollouts)
        return self._running(self.band_, self._stack(scores, self.alarm_signals_), rollouts)

    def _running(self, band: FunctionalConformalBand, stacked: Array, rollouts: Rollouts) -> Array:
        z = band.standardised(stacked, rollouts.t / self.horizon_)
        z = np.where(np.isfinite(z), z, -np.inf).max(axis=-1)
        return np.where(rollouts.valid, z, -np.inf)

    # --------------------------------------------------------------- serving
    def start_episode(self, z_text: npt.ArrayLike) -> MonitorEpisode:
        """Per-episode state for :meth:`MonitorEpisode.step`; ``z_text`` (Dt,) or (1, Dt) is the episode's."""
        check_is_fitted(self, "band_")
        text = np.asarray(z_text, dtype=np.float32).reshape(-1)
        if text.shape != (self.text_dim_,):
            raise ValueError(f"z_text: expected {self.text_dim_} values, got shape {np.shape(z_text)}")
        if not np.isfinite(text).all():
            raise ValueError("z_text: contains NaN or Inf")
        return MonitorEpisode(self, text)

    # --------------------------------------------------------------- persistence
    def arrays(self) -> dict[str, np.ndarray]:
        """Every fitted tensor, for safetensors (names are the keys; see :meth:`from_arrays`)."""
        check_is_fitted(self, "band_")
        out: dict[str, np.ndarray] = {
            "vision_projection.weight": self.vision_projector_.weight_,
            "vision_projection.bias": self.vision_projector_.bias_,
            "fused_projection.weight": self.fused_projector_.weight_,
            "fused_projection.bias": self.fused_projector_.bias_,
            "fitted_bins": self.fitted_bins_,
        }
        for i, (mixture, reference) in enumerate(zip(self.mixtures_, self.references_, strict=True)):
            out[f"bin{i}.means"] = mixture.means_
            out[f"bin{i}.covariances"] = mixture.covariances_
            out[f"bin{i}.weights"] = mixture.weights_
            out[f"bin{i}.reference"] = reference.reference_
        out.update({f"band.{k}": v for k, v in self.band_.arrays().items()})
        if self.probe_band_ is not None and self.probe_ is not None:
            out.update({f"probe_band.{k}": v for k, v in self.probe_band_.arrays().items()})
            out.update({f"probe.{k}": v for k, v in self.probe_.arrays().items()})
        return {key: np.ascontiguousarray(value) for key, value in out.items()}

    def manifest_entry(self) -> dict[str, Any]:
        """What the bundle manifest records about the monitor (the tensors hold the rest)."""
        check_is_fitted(self, "band_")
        return {
            "params": self.get_params(),
            "horizon": self.horizon_,
            "vision_dim": self.vision_dim_,
            "text_dim": self.text_dim_,
            "alarm_signals": list(self.alarm_signals_),
            "probe": None if self.probe_ is None else self.probe_.get_params(),
            "band_quantile": self.band_.quantile_,
            "calibration_successes": self.n_calibration_successes_,
            "band_calibration_successes": self.band_.n_calibration_,
        }

    @classmethod
    def from_arrays(cls, entry: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> StepMonitor:
        """Rebuild a fitted monitor from ``manifest_entry()`` and ``arrays()``; ValueError naming what is wrong."""
        try:
            monitor = cls(**dict(entry["params"]))
            monitor._check_params()
            monitor.horizon_ = int(entry["horizon"])
            monitor.vision_dim_, monitor.text_dim_ = int(entry["vision_dim"]), int(entry["text_dim"])
            signals = tuple(str(s) for s in entry["alarm_signals"])
            monitor.n_calibration_successes_ = int(entry["calibration_successes"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"monitor: manifest entry lacks or mistypes {exc}") from exc
        if not signals or any(s not in (*EMBEDDING_SIGNALS, DISAGREEMENT) for s in signals):
            raise ValueError(f"monitor: alarm_signals {list(signals)} must be among {SIGNALS[:3]}")
        if monitor.horizon_ < 1:
            raise ValueError(f"monitor: horizon must be >= 1, got {monitor.horizon_}")
        monitor.alarm_signals_ = signals
        try:
            monitor.vision_projector_ = FeatureProjector.from_affine(
                arrays["vision_projection.weight"], arrays["vision_projection.bias"]
            )
            monitor.fused_projector_ = FeatureProjector.from_affine(
                arrays["fused_projection.weight"], arrays["fused_projection.bias"]
            )
            fitted = np.asarray(arrays["fitted_bins"], dtype=np.int64)
            if (
                fitted.ndim != 1
                or np.any(np.diff(fitted) <= 0)
                or fitted.min(initial=0) < 0
                or fitted.max(initial=0) >= int(monitor.n_progress_bins)
            ):
                raise ValueError(
                    f"fitted_bins {fitted.tolist()} must increase within 0..{monitor.n_progress_bins - 1}"
                )
            monitor._set_bins(fitted)
            monitor.mixtures_ = [
                ShrunkGaussianMixture.from_arrays(
                    arrays[f"bin{i}.means"], arrays[f"bin{i}.covariances"], arrays[f"bin{i}.weights"]
                )
                for i in range(fitted.size)
            ]
            monitor.references_ = [
                NearestNeighborDetector.from_reference(arrays[f"bin{i}.reference"])
                for i in range(fitted.size)
            ]
            band_params = {"alpha": float(monitor.alpha), "n_cells": int(monitor.n_band_cells)}
            monitor.band_ = FunctionalConformalBand.from_arrays(band_params, _prefixed(arrays, "band."))
            monitor.probe_, monitor.probe_band_ = None, None
            if entry.get("probe") is not None:
                dim = monitor.fused_projector_.n_components_ + 1
                monitor.probe_ = SafeMLPDetector.from_arrays(entry["probe"], _prefixed(arrays, "probe."), dim)
                monitor.probe_band_ = FunctionalConformalBand.from_arrays(
                    band_params, _prefixed(arrays, "probe_band.")
                )
        except KeyError as exc:
            raise ValueError(f"monitor: lacks the tensor {exc}") from exc
        for name, projector, dim in (
            ("vision_projection", monitor.vision_projector_, monitor.vision_dim_),
            ("fused_projection", monitor.fused_projector_, monitor.vision_dim_ + monitor.text_dim_),
        ):
            if projector.n_features_in_ != dim:
                raise ValueError(
                    f"monitor: {name}.weight maps {projector.n_features_in_} features, expected {dim}"
                )
        if monitor.band_.n_signals_ != len(signals):
            raise ValueError(
                f"monitor: band has {monitor.band_.n_signals_} signals, alarm_signals {len(signals)}"
            )
        for mixture, reference in zip(monitor.mixtures_, monitor.references_, strict=True):
            if (
                mixture.n_features_in_ != monitor.fused_projector_.n_components_
                or reference.n_features_in_ != monitor.vision_projector_.n_components_
            ):
                raise ValueError(
                    "monitor: a progress bin's GMM or kNN reference does not fit the projections"
                )
        return monitor


def _prefixed(arrays: Mapping[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
    return {key.removeprefix(prefix): value for key, value in arrays.items() if key.startswith(prefix)}


class MonitorEpisode:
    """One acting episode's monitor: the text half of the fused projection is computed once, at the start."""

    def __init__(self, monitor: StepMonitor, z_text: F32) -> None:
        self.monitor = monitor
        fused = monitor.fused_projector_
        dv = monitor.vision_dim_
        # fuse(v, t) @ W + b = (v @ W_v) / |v| + (t @ W_t) / |t| + b: the text term is constant for the episode.
        text_unit = z_text / max(float(np.linalg.norm(z_text)), 1e-12)
        self._text_term = (text_unit @ fused._weight32[dv:] + fused._bias32).astype(np.float32)
        self._vis_weight = fused._weight32[:dv]
        self.alarmed = False
        self.steps = 0

    def scores(
        self, z_vis: npt.ArrayLike, t: int, disagreement: float = math.nan, probe: bool = False
    ) -> tuple[float, dict[str, float]]:
        """(progress, every signal's score) for one step's z_vis (Dv,) at env step ``t``; the probe (a baseline
        the alarm does not use) only with ``probe``, else NaN."""
        monitor = self.monitor
        vis = np.asarray(z_vis, dtype=np.float32).reshape(-1)
        if vis.shape != (monitor.vision_dim_,):
            raise ValueError(f"z_vis: expected {monitor.vision_dim_} values, got shape {np.shape(z_vis)}")
        if not np.isfinite(vis).all():
            raise ValueError("z_vis: contains NaN or Inf")
        if isinstance(t, bool) or not isinstance(t, int | np.integer) or t < 0:
            raise ValueError(f"t: must be a non-negative env step, got {t!r}")
        if not (math.isnan(disagreement) or (math.isfinite(disagreement) and disagreement >= 0)):
            raise ValueError(f"disagreement: must be >= 0 or NaN (unknown), got {disagreement!r}")
        progress = min(1.0, int(t) / monitor.horizon_)
        model = int(
            monitor.bin_model_[_progress_cells(np.array([progress]), int(monitor.n_progress_bins))[0]]
        )
        row = vis[None, :]
        fused_pca = (row @ self._vis_weight) / max(float(np.linalg.norm(vis)), 1e-12) + self._text_term
        scores = {
            "gmm_fused": float(monitor.mixtures_[model].distances(fused_pca)[0]),
            "knn_vision": float(
                monitor.references_[model].distances(monitor.vision_projector_.project(row))[0]
            ),
            DISAGREEMENT: float(disagreement),
            PROBE: math.nan,
        }
        if probe and monitor.probe_ is not None:
            features = np.concatenate([fused_pca, np.array([[progress]], dtype=np.float32)], axis=1)
            scores[PROBE] = float(monitor.probe_.scores(features)[0])
        return progress, scores

    def step(
        self, z_vis: npt.ArrayLike, t: int, disagreement: float = math.nan, probe: bool = False
    ) -> MonitorStep:
        """Score one chunk boundary and test it against the band; ``alarmed`` stays True once it fired."""
        progress, scores = self.scores(z_vis, t, disagreement, probe)
        names = self.monitor.alarm_signals_
        band = self.monitor.band_.threshold(np.array(progress))
        thresholds = {name: float(band[k]) for k, name in enumerate(names)}
        fired = tuple(name for name in names if scores[name] > thresholds[name])  # NaN never fires
        self.steps += 1
        self.alarmed = self.alarmed or bool(fired)
        return MonitorStep(progress, scores, thresholds, bool(fired), fired)
