"""Density estimators of paper Sec. III-B, following scikit-learn's estimator contract.

- :class:`FeatureProjector`: feature normalisation + PCA to D' = 64 (the z' of the paper).
- :class:`ShrunkGaussianMixture`: K-component GMM fitted by EM (5 random starts) whose covariances are shrunk
  toward the scaled identity (Ledoit-Wolf style, rho = 0.01); ``gmm_score`` is Eq. 2, the Mahalanobis distance
  (Eq. 1) to the closest component, computed from precomputed Cholesky factors of the precisions.
- :class:`NearestNeighborDetector`: ``knn_score`` is Eq. 3, the Euclidean distance to the nearest reference row.

Following scikit-learn, ``score_samples`` is "higher = more typical", i.e. the negated distance.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.linalg import cholesky, solve_triangular
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.decomposition import PCA
from sklearn.mixture import GaussianMixture
from sklearn.neighbors import NearestNeighbors
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted, validate_data

Array = npt.NDArray[np.floating]

# Single-query kNN pruning (NearestNeighborDetector._nearest_one): leading PCA coordinates used for the lower
# bound, the most candidate rows searched exactly before falling back to the full scan, the batch size up to
# which queries take that path (larger batches are GEMM-bound and scan everything), and the share of the
# reference variance the leading coordinates must hold for pruning to be switched on.
_PREFIX_DIM = 16
_MAX_CANDIDATES = 256
_FEW_QUERIES = 16
_MIN_PREFIX_SHARE = 0.9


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

    @classmethod
    def from_arrays(
        cls, means: npt.ArrayLike, covariances: npt.ArrayLike, weights: npt.ArrayLike
    ) -> ShrunkGaussianMixture:
        mixture = cls(n_components=int(np.shape(means)[0]))
        mixture.set_params_from_arrays(means, covariances, weights)
        return mixture

    def component_distances(self, X: Array) -> npt.NDArray[np.float64]:
        """D_M (Eq. 1) of every row to every component, (B, K); no input validation."""
        projected = np.asarray(X, dtype=np.float64) @ self._stacked_factors - self._stacked_offsets
        blocks = projected.reshape(projected.shape[0], self.n_components_, -1)
        squared = np.einsum("bkd,bkd->bk", blocks, blocks)
        return np.sqrt(np.maximum(squared, 0.0))

    def distances(self, X: Array) -> npt.NDArray[np.float64]:
        """S_GMM (Eq. 2) without input validation: the hot path."""
        return self.component_distances(X).min(axis=1)

    def gmm_score(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """S_GMM (Eq. 2): Mahalanobis distance to the closest component (higher = more novel)."""
        check_is_fitted(self, "means_")
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return self.distances(data)

    def score_samples(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """scikit-learn convention (higher = more typical): -S_GMM."""
        return -self.gmm_score(X)


class NearestNeighborDetector(BaseEstimator):
    """1-NN detector: ``knn_score(X)`` is S_kNN (Eq. 3), the Euclidean distance to the nearest reference row.

    ``algorithm="gemm"`` (default) ranks the reference rows with chunked float32 GEMMs against cached squared
    norms (||r||^2 - 2 r.x): on one core it is about 2x faster than scikit-learn's brute-force search, which
    ``algorithm="sklearn"`` uses instead (``NearestNeighbors``, always fitted as ``index_``). Either way the
    returned distance is recomputed exactly from the chosen neighbour.
    """

    def __init__(self, n_neighbors: int = 1, algorithm: str = "gemm", chunk_size: int = 512) -> None:
        self.n_neighbors = n_neighbors
        self.algorithm = algorithm
        self.chunk_size = chunk_size

    def fit(self, X: npt.ArrayLike, y: object = None) -> NearestNeighborDetector:
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32])
        if int(self.n_neighbors) != 1:
            raise ValueError(f"only 1-NN is implemented (paper Eq. 3), got n_neighbors={self.n_neighbors}")
        if self.algorithm not in ("gemm", "sklearn"):
            raise ValueError(f"algorithm must be 'gemm' or 'sklearn', got {self.algorithm!r}")
        if int(self.chunk_size) < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")
        self.set_reference(data)
        return self

    def set_reference(self, reference: npt.ArrayLike) -> None:
        self.reference_ = np.ascontiguousarray(reference, dtype=np.float32)
        self.n_features_in_ = int(self.reference_.shape[1])
        self.n_samples_fit_ = int(self.reference_.shape[0])
        self.reference_sqnorm_ = np.einsum("ij,ij->i", self.reference_, self.reference_)
        # [x, 1] @ [-2 R^T ; ||r||^2] = ||r||^2 - 2 r.x in one GEMM, so ranking needs a single pass (argmin).
        self._ranking_matrix = np.ascontiguousarray(
            np.concatenate([-2.0 * self.reference_.T, self.reference_sqnorm_[None, :]], axis=0),
            dtype=np.float32,
        )
        # The same for the leading PCA coordinates only: a lower bound on the squared distance (see _nearest_one).
        self._prefix_dim = min(_PREFIX_DIM, self.n_features_in_)
        prefix = self.reference_[:, : self._prefix_dim]
        self._prefix_max_sqnorm = float(np.max(np.einsum("ij,ij->i", prefix, prefix), initial=0.0))
        self._prefix_matrix = np.ascontiguousarray(
            np.concatenate([-2.0 * prefix.T, np.einsum("ij,ij->i", prefix, prefix)[None, :]], axis=0),
            dtype=np.float32,
        )
        # Pruning pays only when the leading coordinates hold most of the spread (steep PCA spectrum); else the
        # lower bound admits too many rows and the full scan is cheaper.
        variance = self.reference_.var(axis=0, dtype=np.float64)
        share = float(variance[: self._prefix_dim].sum() / max(variance.sum(), 1e-300))
        self.prefix_variance_share_ = share
        self._prune = self._prefix_dim < self.n_features_in_ and share >= _MIN_PREFIX_SHARE
        self.index_ = NearestNeighbors(n_neighbors=1, algorithm="brute").fit(self.reference_)

    @classmethod
    def from_reference(cls, reference: npt.ArrayLike) -> NearestNeighborDetector:
        detector = cls()
        detector.set_reference(reference)
        return detector

    def nearest(self, X: Array) -> npt.NDArray[np.int64]:
        """Index of the nearest reference row for each query row; no input validation."""
        queries = np.ascontiguousarray(X, dtype=np.float32)
        if self.algorithm == "sklearn":
            return self.index_.kneighbors(queries, n_neighbors=1, return_distance=False)[:, 0].astype(
                np.int64
            )
        if queries.shape[0] <= _FEW_QUERIES and self._prune:
            found = [self._nearest_one(query) for query in queries]
            if all(index is not None for index in found):
                return np.array(found, dtype=np.int64)
        out = np.empty(queries.shape[0], dtype=np.int64)
        step = int(self.chunk_size)
        augmented = np.empty((min(step, queries.shape[0]), queries.shape[1] + 1), dtype=np.float32)
        augmented[:, -1] = 1.0
        for start in range(0, queries.shape[0], step):
            rows = min(step, queries.shape[0] - start)
            augmented[:rows, :-1] = queries[start : start + rows]
            # ||x||^2 is constant per query, so ||r||^2 - 2 r.x ranks the reference rows.
            out[start : start + rows] = np.argmin(augmented[:rows] @ self._ranking_matrix, axis=1)
        return out

    def _nearest_one(self, query: npt.NDArray[np.float32]) -> int | None:
        """Exact 1-NN of one query that reads the full reference rows only where it must.

        The first m PCA coordinates give lb_i = ||q_m - r_m||^2 <= ||q - r_i||^2 from a matrix m/D' the size
        (cache-resident). Take i0 = argmin lb and its true distance U; a row with lb_i >= U cannot beat i0, so the
        nearest row is among {lb_i < U}, searched exactly. PCA orders coordinates by variance, so with a decaying
        spectrum that set is small; when it is not (> _MAX_CANDIDATES rows) return None for the full search.
        """
        m = self._prefix_dim
        head = query[:m]
        lower = head @ self._prefix_matrix[:m]
        lower += self._prefix_matrix[m]
        lower += head @ head
        first = int(np.argmin(lower))
        diff = self.reference_[first] - query
        bound = float(diff @ diff)
        # The slack covers float32 rounding of the GEMM-form lower bound, which scales with the squared norms.
        head_sqnorm = float(head @ head)
        inside = lower <= bound + 1e-5 * (head_sqnorm + self._prefix_max_sqnorm) + 1e-6
        if np.count_nonzero(inside) > _MAX_CANDIDATES:
            return None
        candidates = np.flatnonzero(inside)
        if candidates.size == 0:
            return first
        rest = self.reference_[candidates] - query
        squared = np.einsum("ij,ij->i", rest, rest)
        best = int(np.argmin(squared))
        return int(candidates[best]) if squared[best] < bound else first

    def distances(self, X: Array) -> npt.NDArray[np.float64]:
        """S_kNN (Eq. 3) without input validation: the hot path."""
        diff = np.asarray(X, dtype=np.float64) - self.reference_[self.nearest(X)]
        return np.sqrt(np.einsum("ij,ij->i", diff, diff))

    def knn_score(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """S_kNN (Eq. 3): Euclidean distance to the nearest reference row (higher = more novel)."""
        check_is_fitted(self, "reference_")
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return self.distances(data)

    def score_samples(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """scikit-learn convention (higher = more typical): -S_kNN."""
        return -self.knn_score(X)
