"""Density estimators of paper Sec. III-B, following scikit-learn's estimator contract.

- :class:`FeatureProjector`: feature normalisation + PCA to D' = 64 (the z' of the paper).
- :class:`ShrunkGaussianMixture`: K-component GMM fitted by EM (5 random starts) whose covariances are shrunk
  toward the scaled identity (Ledoit-Wolf style, rho = 0.01); ``gmm_score`` is Eq. 2, the Mahalanobis distance
  (Eq. 1) to the closest component, computed from precomputed Cholesky factors of the precisions.
- :class:`NearestNeighborDetector`: ``knn_score`` is Eq. 3, the Euclidean distance to the nearest reference row.

Following scikit-learn, ``score_samples`` is "higher = more typical", i.e. the negated distance.
"""

from __future__ import annotations

import warnings

import numpy as np
import numpy.typing as npt
from scipy.linalg import cholesky, solve_triangular
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture
from sklearn.neighbors import NearestNeighbors
from sklearn.preprocessing import StandardScaler
from sklearn.utils import check_random_state
from sklearn.utils.validation import check_is_fitted, validate_data

Array = npt.NDArray[np.floating]

KNN_ALGORITHMS = ("ivf", "brute", "sklearn")
# The "ivf" index: at most this many k-means cells (sqrt(n) / 2 by default), fitted with few Lloyd iterations
# (the partition only has to be reasonable: the search is exact for any partition).
_MAX_CELLS = 256
_KMEANS_ITERATIONS = 20
# Batches up to this size are searched one query at a time (less bookkeeping than the grouped batch path).
_FEW_QUERIES = 8
# n_clusters=None: below this many reference rows the cell count is sqrt(n)/2; from it on, the candidates
# sqrt(n) x _CELL_FACTORS are tried on _CELL_TRIAL_QUERIES held-out rows and the cheapest is kept.
_CELL_SEARCH_MIN_ROWS = 4096
_CELL_FACTORS = (0.25, 0.5, 1.0, 2.0)
_CELL_TRIAL_QUERIES = 512


def _need_two_samples(name: str, n_samples: int) -> None:
    if n_samples < 2:
        raise ValueError(f"{name} needs at least 2 samples to fit, got n_samples = {n_samples}")


def shrink_covariance(covariance: npt.ArrayLike, shrinkage: float) -> npt.NDArray[np.float64]:
    """Sigma <- (1 - rho) Sigma + rho (tr(Sigma) / d) I for one (d, d) or a stack (K, d, d) of covariances."""
    cov = np.asarray(covariance, dtype=np.float64)
    if not 0.0 <= shrinkage <= 1.0:
        raise ValueError(f"shrinkage must be in [0, 1], got {shrinkage}")
    d = cov.shape[-1]
    scale = np.trace(cov, axis1=-2, axis2=-1) / d
    return (1.0 - shrinkage) * cov + shrinkage * scale[..., None, None] * np.eye(d)


def precision_cholesky(covariances: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """U_k = L_k^{-T} with Sigma_k = L_k L_k^T, so that D_M^2 = ||(z - mu_k) U_k||^2 (no matrix inverse)."""
    covs = np.asarray(covariances, dtype=np.float64)
    factors = np.empty_like(covs)
    eye = np.eye(covs.shape[-1])
    for k, cov in enumerate(covs):
        try:
            lower = cholesky(cov, lower=True)
        except np.linalg.LinAlgError as exc:
            raise ValueError(f"covariance of component {k} is not positive definite") from exc
        factors[k] = solve_triangular(lower, eye, lower=True).T
    return factors


def mahalanobis(z: npt.ArrayLike, mean: npt.ArrayLike, covariance: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Eq. 1 by the textbook formula sqrt((z - mu)^T Sigma^-1 (z - mu)), row-wise; a reference for tests."""
    diff = np.asarray(z, dtype=np.float64) - np.asarray(mean, dtype=np.float64)
    solved = np.linalg.solve(np.asarray(covariance, dtype=np.float64), diff.T).T
    return np.sqrt(np.maximum(np.einsum("ij,ij->i", diff, solved), 0.0))


class FeatureProjector(TransformerMixin, BaseEstimator):
    """Per-feature standardisation followed by PCA to ``n_components`` dimensions.

    The two steps are folded into one affine map ``z' = x @ weight_ + bias_`` after fitting, so projecting a
    batch is a single GEMM. ``n_components_`` is min(n_components, n_samples, n_features).
    """

    def __init__(
        self, n_components: int = 64, with_std: bool = True, random_state: int | None = None
    ) -> None:
        self.n_components = n_components
        self.with_std = with_std
        self.random_state = random_state

    def fit(self, X: npt.ArrayLike, y: object = None) -> FeatureProjector:
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32])
        _need_two_samples(type(self).__name__, data.shape[0])
        if int(self.n_components) < 1:
            raise ValueError(f"n_components must be >= 1, got {self.n_components}")
        scaler = StandardScaler(with_std=self.with_std).fit(data)
        n_components = min(int(self.n_components), data.shape[0], data.shape[1])
        pca = PCA(n_components=n_components, svd_solver="full", random_state=self.random_state)
        pca.fit(scaler.transform(data))
        scale = np.asarray(scaler.scale_ if self.with_std else np.ones(data.shape[1]), dtype=np.float64)
        components = pca.components_.astype(np.float64)
        self.mean_ = scaler.mean_.astype(np.float64)
        self.scale_ = scale
        self.components_ = components
        self.explained_variance_ratio_ = pca.explained_variance_ratio_
        self.n_components_ = n_components
        self.set_affine(
            weight=(components / scale).T,
            bias=-(self.mean_ / scale + pca.mean_) @ components.T,
        )
        return self

    def set_affine(self, weight: npt.ArrayLike, bias: npt.ArrayLike) -> None:
        """Install the folded affine map (used by ``fit`` and when loading a bundle)."""
        self.weight_ = np.ascontiguousarray(weight, dtype=np.float64)
        self.bias_ = np.ascontiguousarray(bias, dtype=np.float64)
        self.n_components_ = int(self.weight_.shape[1])
        self.n_features_in_ = int(self.weight_.shape[0])
        self._weight32 = self.weight_.astype(np.float32)
        self._bias32 = self.bias_.astype(np.float32)

    @classmethod
    def from_affine(cls, weight: npt.ArrayLike, bias: npt.ArrayLike) -> FeatureProjector:
        projector = cls(n_components=int(np.shape(weight)[1]))
        projector.set_affine(weight, bias)
        return projector

    def transform(self, X: npt.ArrayLike) -> Array:
        check_is_fitted(self, "weight_")
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return self.project(data)

    def project(self, X: Array) -> Array:
        """``transform`` without input validation: the hot path for already-checked arrays."""
        if X.dtype == np.float32:
            return X @ self._weight32 + self._bias32
        return X @ self.weight_ + self.bias_

    def __sklearn_tags__(self):  # type: ignore[no-untyped-def]
        tags = super().__sklearn_tags__()
        tags.transformer_tags.preserves_dtype = ["float64", "float32"]
        return tags


class ShrunkGaussianMixture(BaseEstimator):
    """GMM with ``n_components`` full covariances (EM, ``n_init`` random starts) shrunk toward (tr/d) I.

    ``gmm_score(X)`` is S_GMM (Eq. 2): min_k of the Mahalanobis distance to component k. ``score_samples`` is its
    negation. With fewer samples than components, the number of components drops to n_samples.
    """

    def __init__(
        self,
        n_components: int = 3,
        n_init: int = 5,
        shrinkage: float = 0.01,
        reg_covar: float = 1e-6,
        max_iter: int = 200,
        tol: float = 1e-3,
        random_state: int | None = None,
    ) -> None:
        self.n_components = n_components
        self.n_init = n_init
        self.shrinkage = shrinkage
        self.reg_covar = reg_covar
        self.max_iter = max_iter
        self.tol = tol
        self.random_state = random_state

    def fit(self, X: npt.ArrayLike, y: object = None) -> ShrunkGaussianMixture:
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32])
        _need_two_samples(type(self).__name__, data.shape[0])
        if not 0.0 <= float(self.shrinkage) <= 1.0:
            raise ValueError(f"shrinkage must be in [0, 1], got {self.shrinkage}")
        n_components = max(1, min(int(self.n_components), data.shape[0]))
        mixture = GaussianMixture(
            n_components=n_components,
            covariance_type="full",
            n_init=self.n_init,
            reg_covar=self.reg_covar,
            max_iter=self.max_iter,
            tol=self.tol,
            random_state=self.random_state,
        ).fit(data.astype(np.float64))
        self.converged_ = bool(mixture.converged_)
        self.n_iter_ = int(mixture.n_iter_)
        self.set_params_from_arrays(
            means=mixture.means_,
            covariances=shrink_covariance(mixture.covariances_, float(self.shrinkage)),
            weights=mixture.weights_,
        )
        return self

    def set_params_from_arrays(
        self, means: npt.ArrayLike, covariances: npt.ArrayLike, weights: npt.ArrayLike
    ) -> None:
        """Install fitted parameters (covariances already shrunk) and precompute the Cholesky factors."""
        self.means_ = np.ascontiguousarray(means, dtype=np.float64)
        self.covariances_ = np.ascontiguousarray(covariances, dtype=np.float64)
        self.weights_ = np.ascontiguousarray(weights, dtype=np.float64)
        self.precisions_cholesky_ = precision_cholesky(self.covariances_)
        n_components, dim = self.means_.shape
        self.n_components_ = int(n_components)
        self.n_features_in_ = int(dim)
        # Stack the K factors so one GEMM gives every (z - mu_k) U_k: z @ [U_1 .. U_K] - [mu_1 U_1 .. mu_K U_K].
        self._stacked_factors = np.ascontiguousarray(np.concatenate(list(self.precisions_cholesky_), axis=1))
        self._stacked_offsets = np.einsum("kd,kde->ke", self.means_, self.precisions_cholesky_).reshape(-1)
        # float32 copies for float32 batches (the serving path): PCA-space inputs are centred, so the
        # z U_k - mu_k U_k difference loses nothing that matters at float32 precision.
        self._stacked_factors32 = self._stacked_factors.astype(np.float32)
        self._stacked_offsets32 = self._stacked_offsets.astype(np.float32)

    @classmethod
    def from_arrays(
        cls, means: npt.ArrayLike, covariances: npt.ArrayLike, weights: npt.ArrayLike
    ) -> ShrunkGaussianMixture:
        mixture = cls(n_components=int(np.shape(means)[0]))
        mixture.set_params_from_arrays(means, covariances, weights)
        return mixture

    def _squared_distances(self, X: Array) -> Array:
        """D_M^2 of every row to every component, (B, K): one GEMM gives every (z - mu_k) U_k.

        float32 input is scored in float32 (the serving hot path), anything else in float64.
        """
        if X.dtype == np.float32:
            projected = X @ self._stacked_factors32
            projected -= self._stacked_offsets32
        else:
            projected = np.asarray(X, dtype=np.float64) @ self._stacked_factors
            projected -= self._stacked_offsets
        blocks = projected.reshape(projected.shape[0], self.n_components_, -1)
        return np.vecdot(blocks, blocks)

    def component_distances(self, X: Array) -> Array:
        """D_M (Eq. 1) of every row to every component, (B, K); no input validation."""
        return np.sqrt(self._squared_distances(X))

    def distances(self, X: Array) -> Array:
        """S_GMM (Eq. 2) without input validation: the hot path."""
        return np.sqrt(self._squared_distances(X).min(axis=1))

    def gmm_score(self, X: npt.ArrayLike) -> Array:
        """S_GMM (Eq. 2): Mahalanobis distance to the closest component (higher = more novel)."""
        check_is_fitted(self, "means_")
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return self.distances(data)

    def score_samples(self, X: npt.ArrayLike) -> Array:
        """scikit-learn convention (higher = more typical): -S_GMM."""
        return -self.gmm_score(X)


class NearestNeighborDetector(BaseEstimator):
    """1-NN detector: ``knn_score(X)`` is S_kNN (Eq. 3), the Euclidean distance to the nearest reference row.

    ``algorithm`` chooses how the nearest row is found; all three are exact and return the same distance,
    recomputed from the chosen row's coordinates:

    - ``"ivf"`` (default): a k-means partition of the reference rows (scikit-learn ``KMeans``, ``n_clusters``
      cells; None chooses the count, see ``_choose_cells``). A query scans its nearest cell first, which gives
      an upper bound U on its 1-NN distance. By the triangle inequality a row x of cell j is at least
      ||q - c_j|| - ||x - c_j|| away, so only the rows with ||x - c_j|| > ||q - c_j|| - U can beat U; each
      cell keeps its rows sorted by ||x - c_j||, descending, so those rows are a prefix of the cell, scanned
      with one GEMM per cell for all the queries that need it. Queries whose bound admits more than half of
      the cells are scanned in full instead. Reference sets of first frames cluster by scene, and then few
      cells are read; on unstructured data it costs a full scan.
    - ``"brute"``: every row, ranked by chunked float32 GEMMs against cached squared norms (||r||^2 - 2 r.x).
    - ``"sklearn"``: scikit-learn's ``NearestNeighbors(algorithm="brute")``, the reference implementation.
    """

    def __init__(
        self,
        n_neighbors: int = 1,
        algorithm: str = "ivf",
        n_clusters: int | None = None,
        chunk_size: int = 256,
        random_state: int | None = 0,
    ) -> None:
        self.n_neighbors = n_neighbors
        self.algorithm = algorithm
        self.n_clusters = n_clusters
        self.chunk_size = chunk_size
        self.random_state = random_state

    def fit(self, X: npt.ArrayLike, y: object = None) -> NearestNeighborDetector:
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32])
        if int(self.n_neighbors) != 1:
            raise ValueError(f"only 1-NN is implemented (paper Eq. 3), got n_neighbors={self.n_neighbors}")
        if self.algorithm not in KNN_ALGORITHMS:
            raise ValueError(f"algorithm must be one of {KNN_ALGORITHMS}, got {self.algorithm!r}")
        if int(self.chunk_size) < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        if self.n_clusters is not None and int(self.n_clusters) < 1:
            raise ValueError(f"n_clusters must be >= 1 or None (automatic), got {self.n_clusters}")
        self.set_reference(data)
        return self

    def set_reference(self, reference: npt.ArrayLike) -> None:
        """Install the reference rows (used by ``fit`` and when loading a bundle) and build the index."""
        self.reference_ = np.ascontiguousarray(reference, dtype=np.float32)
        n_rows, self.n_features_in_ = (int(n) for n in self.reference_.shape)
        self.n_samples_fit_ = n_rows
        if self.algorithm == "sklearn":
            self.index_ = NearestNeighbors(n_neighbors=1, algorithm="brute").fit(self.reference_)
        self.cell_costs_: dict[int, float] = {}
        if self.algorithm != "ivf":
            wanted = 1
        elif self.n_clusters is not None:
            wanted = int(self.n_clusters)
        else:
            wanted = self._choose_cells(self.reference_)
        n_cells = int(min(max(1, wanted), _MAX_CELLS, n_rows))
        if n_cells > 1:
            with warnings.catch_warnings():  # duplicate rows may leave fewer distinct cells: harmless here
                warnings.simplefilter("ignore", ConvergenceWarning)
                kmeans = KMeans(
                    n_cells, n_init=1, max_iter=_KMEANS_ITERATIONS, random_state=self.random_state
                )
                labels = kmeans.fit_predict(self.reference_)
        else:
            labels = np.zeros(n_rows, dtype=np.int64)
        # Cells left empty (duplicate rows) are dropped, so every cell has a row to scan.
        labels = np.unique(labels, return_inverse=True)[1].reshape(-1)
        n_cells = int(labels.max(initial=0)) + 1
        # The index works on rows centred at their mean: float32 ranking (||r||^2 - 2 r.q) loses precision in
        # proportion to the norms, and a translation changes no distance.
        self._origin = self.reference_.mean(axis=0, dtype=np.float64)
        rows64 = self.reference_.astype(np.float64) - self._origin
        counts = np.bincount(labels, minlength=n_cells)
        centers = np.zeros((n_cells, self.n_features_in_))
        np.add.at(centers, labels, rows64)
        centers /= np.maximum(counts, 1)[:, None]
        row_radius = np.linalg.norm(rows64 - centers[labels], axis=1)
        # Sorted by cell, then by distance to the cell's centre, descending: the rows a bound admits are a prefix.
        order = np.lexsort((-row_radius, labels))
        self.cluster_centers_ = centers
        self.cluster_radius_ = np.zeros(n_cells)
        np.maximum.at(self.cluster_radius_, labels, row_radius)
        self._order = order
        self._cell_starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._sorted_rows = np.ascontiguousarray(rows64[order], dtype=np.float32)
        sqnorm = np.einsum("ij,ij->i", self._sorted_rows, self._sorted_rows)
        # [q, 1] @ [-2 R^T ; ||r||^2] = ||r||^2 - 2 r.q in one GEMM; ||q||^2 is constant per query, so this
        # ranks the rows and the argmin needs a single pass over the GEMM's output.
        self._ranking_matrix = np.ascontiguousarray(
            np.concatenate([-2.0 * self._sorted_rows.T, sqnorm[None, :]], axis=0), dtype=np.float32
        )
        # float32 bounds, rounded outward: radii up; the distance slack in _thresholds covers the rest.
        self._sorted_radius = (row_radius[order] * (1.0 + 1e-6)).astype(np.float32)
        self._cluster_radius = (self.cluster_radius_ * (1.0 + 1e-6)).astype(np.float32)
        centers_sqnorm = np.einsum("ij,ij->i", centers, centers)
        self._max_center_sqnorm = float(centers_sqnorm.max(initial=0.0))
        self._center_matrix = np.ascontiguousarray(
            np.concatenate([-2.0 * centers.T, centers_sqnorm[None, :]], axis=0), dtype=np.float32
        )

    def _choose_cells(self, rows: npt.NDArray[np.float32]) -> int:
        """The cell count of ``n_clusters=None``: the candidate whose index compares the fewest rows.

        Too few cells and each spans several scenes, so the triangle-inequality bound admits many of them; too
        many and the query-to-centre distances dominate. Rows held out of a trial index built with each
        candidate count stand for queries like the reference rows (new initial states of seen scenes, what a
        serving detector mostly sees); a candidate's cost is its centre distances plus the rows it scanned, per
        query, and lands in ``cell_costs_``. The choice is deterministic for a given ``random_state``.
        """
        n_rows = rows.shape[0]
        if n_rows < _CELL_SEARCH_MIN_ROWS:
            return round(np.sqrt(n_rows) / 2)
        candidates = sorted({min(_MAX_CELLS, max(2, round(np.sqrt(n_rows) * f))) for f in _CELL_FACTORS})
        # An int (or None) as scikit-learn takes it; a RandomState instance is advanced, as KMeans would.
        held = check_random_state(self.random_state).choice(
            n_rows, size=min(_CELL_TRIAL_QUERIES, n_rows // 8), replace=False
        )
        kept = np.ones(n_rows, dtype=bool)
        kept[held] = False
        for cells in candidates:
            trial = _CountingIndex(
                n_clusters=cells, chunk_size=self.chunk_size, random_state=self.random_state
            )
            trial.set_reference(rows[kept])
            trial.nearest(rows[held])
            self.cell_costs_[cells] = trial.compared / held.size + len(trial.cluster_radius_)
        return min(self.cell_costs_, key=self.cell_costs_.__getitem__)  # ties: the fewer cells

    @classmethod
    def from_reference(cls, reference: npt.ArrayLike) -> NearestNeighborDetector:
        detector = cls()
        detector.set_reference(reference)
        return detector

    def nearest(self, X: Array) -> npt.NDArray[np.int64]:
        """Index of the nearest reference row for each query row; no input validation."""
        if self.algorithm == "sklearn":
            found = self.index_.kneighbors(np.asarray(X), n_neighbors=1, return_distance=False)[:, 0]
            return np.asarray(found, dtype=np.int64)
        queries = np.asarray(np.asarray(X, dtype=np.float64) - self._origin, dtype=np.float32)
        n_queries = queries.shape[0]
        best = np.full(n_queries, np.inf, dtype=np.float32)  # ||r||^2 - 2 r.q of the best row so far
        arg = np.zeros(n_queries, dtype=np.int64)  # its position in the sorted rows
        augmented = np.empty((n_queries, queries.shape[1] + 1), dtype=np.float32)
        augmented[:, :-1] = queries
        augmented[:, -1] = 1.0
        if len(self._cell_starts) == 2 or n_queries == 0:
            self._scan(augmented, np.arange(n_queries), 0, self.n_samples_fit_, best, arg)
            return self._order[arg]
        if n_queries <= _FEW_QUERIES:
            return self._order[[self._nearest_one(row) for row in augmented]]
        q_sqnorm = np.vecdot(queries, queries)
        to_center = self._to_centers(augmented, q_sqnorm)
        own = np.argmin(to_center, axis=1)
        # Pass 1: each query's own cell gives the upper bound U.
        by_cell = np.argsort(own, kind="stable")
        bounds = np.searchsorted(own[by_cell], np.arange(len(self._cell_starts)))
        for cell in np.flatnonzero(bounds[1:] > bounds[:-1]):
            self._scan_cell(augmented, by_cell[bounds[cell] : bounds[cell + 1]], int(cell), None, best, arg)
        diff = queries - self._sorted_rows[arg]
        threshold = self._thresholds(to_center, np.sqrt(np.vecdot(diff, diff)), q_sqnorm)
        needed = self._cluster_radius > threshold
        needed[np.arange(n_queries), own] = False
        full = needed.sum(axis=1) * 2 > needed.shape[1]
        if full.any():
            self._scan(augmented, np.flatnonzero(full), 0, self.n_samples_fit_, best, arg)
            needed[full] = False
        # Pass 2: the admitted prefix of every other cell, one GEMM per cell for all queries that need it.
        for cell in np.flatnonzero(needed.any(axis=0)):
            rows = np.flatnonzero(needed[:, cell])
            self._scan_cell(augmented, rows, int(cell), float(threshold[rows, cell].min()), best, arg)
        return self._order[arg]

    def _to_centers(
        self, augmented: npt.NDArray[np.float32], q_sqnorm: Array | float
    ) -> npt.NDArray[np.float32]:
        """||q - c_j|| for every query and cell, float32 (B, C); _thresholds allows for its rounding."""
        squared = augmented @ self._center_matrix
        squared += np.asarray(q_sqnorm, dtype=np.float32)[..., None]
        np.maximum(squared, 0.0, out=squared)
        return np.sqrt(squared, out=squared)

    def _thresholds(
        self, to_center: Array, upper: Array | float, q_sqnorm: Array | float
    ) -> npt.NDArray[np.float32]:
        """||q - c_j|| - U - slack: rows of cell j farther than this from c_j may beat U (the rest cannot).

        The slack makes the float32 bound conservative: ||q||^2 - 2 q.c + ||c||^2 loses up to ~1e-6 of
        ||q||^2 + ||c||^2 to rounding, which moves ||q - c|| by at most the square root of that.
        """
        slack = (
            1e-5 * np.asarray(upper) + np.sqrt(1e-5 * (np.asarray(q_sqnorm) + self._max_center_sqnorm)) + 1e-6
        )
        limit = np.asarray(upper + slack, dtype=np.float32)[..., None]
        return np.asarray(to_center - limit, dtype=np.float32)

    def _nearest_one(self, augmented: npt.NDArray[np.float32]) -> int:
        """The search of ``nearest`` for one [q, 1] row, without the batch path's per-cell grouping."""
        query = augmented[:-1]
        q_sqnorm = float(query @ query)
        to_center = self._to_centers(augmented, q_sqnorm)
        own = int(np.argmin(to_center))
        starts, ranking = self._cell_starts, self._ranking_matrix
        start = int(starts[own])
        ranked = augmented @ ranking[:, start : starts[own + 1]]
        arg = start + int(np.argmin(ranked))
        best = ranked[arg - start]
        diff = query - self._sorted_rows[arg]
        threshold = self._thresholds(to_center, float(np.sqrt(diff @ diff)), q_sqnorm)
        needed = self._cluster_radius > threshold
        needed[own] = False
        cells = np.flatnonzero(needed)
        if cells.size * 2 > needed.size:
            return int(np.argmin(augmented @ ranking))
        for cell in cells:
            start, stop = self._cell_rows(int(cell), float(threshold[cell]))
            ranked = augmented @ ranking[:, start:stop]
            local = int(np.argmin(ranked))
            if ranked[local] < best:
                best, arg = ranked[local], start + local
        return arg

    def _scan_cell(
        self,
        queries: npt.NDArray[np.float32],
        rows: npt.NDArray[np.int64],
        cell: int,
        threshold: float | None,
        best: npt.NDArray[np.float32],
        arg: npt.NDArray[np.int64],
    ) -> None:
        self._scan(queries, rows, *self._cell_rows(cell, threshold), best, arg)

    def _cell_rows(self, cell: int, threshold: float | None) -> tuple[int, int]:
        """Sorted-row range of a cell, cut to the rows farther than ``threshold`` from its centre (a prefix)."""
        start, stop = int(self._cell_starts[cell]), int(self._cell_starts[cell + 1])
        if threshold is not None:  # radii descend within a cell
            stop = start + int(np.count_nonzero(self._sorted_radius[start:stop] > threshold))
        return start, stop

    def _scan(
        self,
        queries: npt.NDArray[np.float32],
        rows: npt.NDArray[np.int64],
        start: int,
        stop: int,
        best: npt.NDArray[np.float32],
        arg: npt.NDArray[np.int64],
    ) -> None:
        """Update best/arg of the query ``rows`` (of [q, 1] rows) with sorted reference rows start..stop."""
        if stop <= start or rows.size == 0:
            return
        ranking = self._ranking_matrix[:, start:stop]
        step = int(self.chunk_size)
        for offset in range(0, rows.size, step):
            chunk = rows[offset : offset + step]
            ranked = queries[chunk] @ ranking
            local = np.argmin(ranked, axis=1)
            value = ranked[np.arange(chunk.size), local]
            better = value < best[chunk]
            best[chunk[better]] = value[better]
            arg[chunk[better]] = local[better] + start

    def distances(self, X: Array) -> npt.NDArray[np.float64]:
        """S_kNN (Eq. 3) without input validation: the hot path."""
        diff = np.asarray(X, dtype=np.float64) - self.reference_[self.nearest(X)]
        return np.sqrt(np.vecdot(diff, diff))

    def knn_score(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """S_kNN (Eq. 3): Euclidean distance to the nearest reference row (higher = more novel)."""
        check_is_fitted(self, "reference_")
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return self.distances(data)

    def score_samples(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """scikit-learn convention (higher = more typical): -S_kNN."""
        return -self.knn_score(X)


class _CountingIndex(NearestNeighborDetector):
    """A trial index of ``NearestNeighborDetector._choose_cells``: counts the (query, row) pairs it compares."""

    compared = 0

    def _scan(
        self,
        queries: npt.NDArray[np.float32],
        rows: npt.NDArray[np.int64],
        start: int,
        stop: int,
        best: npt.NDArray[np.float32],
        arg: npt.NDArray[np.int64],
    ) -> None:
        self.compared += rows.size * max(stop - start, 0)
        super()._scan(queries, rows, start, stop, best, arg)
