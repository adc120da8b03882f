"""Table II's failure-detection baselines (paper Sec. IV-C) as detector configurations.

- ``logpzo`` (FAIL-Detect, Xu et al., RSS 2025): :class:`FlowMatchingDetector`, a small flow-matching model
  fitted on the successful rollouts' fused PCA features (the z' the fused GMM sees); the score is the norm of
  the noise its probability-flow ODE maps a sample to, ``||Phi(z')||`` (logpZO up to the square and constants).
- ``safe_mlp`` (SAFE, Gu et al., NeurIPS 2025, its MLP variant): :class:`SafeMLPDetector`, Linear -> ReLU ->
  Linear -> sigmoid on the raw fused embedding z_fused, trained with success / failure labels and SAFE's loss.

Both are binary detectors. :func:`conformal_threshold` puts the threshold where both papers put it: split
conformal on successful calibration rollouts (Abstain at or above the ``ceil((n + 1)(1 - alpha))``-th smallest
score; detector.conformal.conformal_quantile). :func:`binary_probabilities` turns a score into the router's
(Act, Think, Abstain) columns: Think is always 0, Abstain is a logistic of the score that crosses 1/2 at the
threshold (a monotone map, so ROC-AUC is the score's own), and a score at the threshold Abstains.

Training runs in torch on the CPU, seeded; scoring is numpy only (a loaded bundle needs no torch). Both follow
scikit-learn's estimator contract: hyper-parameters in ``__init__``, ``fit`` returns self, fitted attributes end
in ``_``, validated entry points (``logpzo_score``, ``failure_score``) beside unvalidated hot paths (``scores``).
Both store their numpy network and standardisation in a bundle the same way (:class:`BaselineDetector`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self

import numpy as np
import numpy.typing as npt
from scipy.special import expit
from sklearn.base import BaseEstimator
from sklearn.utils import ClassifierTags
from sklearn.utils.validation import check_is_fitted, validate_data

from detector.conformal import conformal_quantile
from detector.constants import DETECTOR_BASELINES

F32 = npt.NDArray[np.float32]
Array = npt.NDArray[np.floating]

BASELINES = DETECTOR_BASELINES
# What each baseline reads: the fused PCA projection z' (as the fused GMM) or the raw fused embedding.
BASELINE_INPUTS: dict[str, str] = {"logpzo": "pca_fused", "safe_mlp": "z_fused"}
# The router "architecture" of a baseline bundle: a threshold on one score, no MLP.
BINARY_RULE = "binary"
BINARY_RULE_SHAPES: dict[str, tuple[int, ...]] = {"threshold": (1,), "scale": (1,)}
_TIME_FREQUENCIES = 4  # time features of the velocity field: t, sin(k pi t), cos(k pi t) for k = 1..4


@dataclass(frozen=True)
class BaselineSettings:
    """Hyper-parameters of the two baselines and of their conformal threshold."""

    alpha: float = field(
        default=0.2,
        metadata={
            "help": "conformal miscoverage of the baselines' threshold: Abstain at or above the (1 - alpha) "
            "quantile of the successful calibration rollouts' scores (SAFE's default evaluation alpha)"
        },
    )
    flow_hidden: int = field(default=128, metadata={"help": "logpzo: width of the velocity MLP"})
    flow_train_steps: int = field(default=500, metadata={"help": "logpzo: flow-matching Adam steps"})
    flow_ode_steps: int = field(default=8, metadata={"help": "logpzo: RK4 steps of the probability-flow ODE"})
    mlp_hidden: int = field(default=256, metadata={"help": "safe_mlp: hidden width (SAFE: 256)"})
    mlp_epochs: int = field(default=500, metadata={"help": "safe_mlp: training epochs"})
    mlp_l2: float = field(default=1e-2, metadata={"help": "safe_mlp: L2 weight penalty (SAFE's lambda_reg)"})

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha: must be in (0, 1), got {self.alpha}")
        for name in ("flow_hidden", "flow_train_steps", "flow_ode_steps", "mlp_hidden", "mlp_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.mlp_l2 < 0:
            raise ValueError(f"mlp_l2: must be >= 0, got {self.mlp_l2}")


# ----------------------------------------------------------------------------- numpy layers


def _silu(x: F32) -> F32:
    return x * expit(x)


def _time_features(t: float, n_rows: int) -> F32:
    k = np.arange(1, _TIME_FREQUENCIES + 1, dtype=np.float64) * math.pi * t
    row = np.concatenate([[t], np.sin(k), np.cos(k)]).astype(np.float32)
    return np.broadcast_to(row, (n_rows, row.size))


def _standardizer(rows: npt.NDArray[np.float64], enabled: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and scale (std, floored at 1e-6 of the largest), or the identity when not ``enabled``."""
    if not enabled:
        return np.zeros(rows.shape[1]), np.ones(rows.shape[1])
    std = rows.std(axis=0)
    return rows.mean(axis=0), np.maximum(std, 1e-6 * max(float(std.max(initial=0.0)), 1e-12))


def _check_arrays(
    where: str, arrays: Mapping[str, np.ndarray], shapes: Mapping[str, tuple[int, ...]]
) -> None:
    for key, shape in shapes.items():
        if key not in arrays:
            raise ValueError(f"{where}: lacks the tensor {key!r}")
        if tuple(arrays[key].shape) != shape:
            raise ValueError(
                f"{where}: tensor {key!r} has shape {tuple(arrays[key].shape)}, expected {shape}"
            )
        if not np.isfinite(arrays[key]).all():
            raise ValueError(f"{where}: tensor {key!r} contains NaN or Inf")


# ----------------------------------------------------------------------------- what both baselines share


class BaselineDetector(BaseEstimator):
    """A baseline's numpy network (``weights_``) behind a per-feature standardisation (``mean_``, ``scale_``),
    stored in a bundle as flat tensors: ``weights.<layer>``, ``mean`` and ``scale`` (:meth:`arrays`,
    :meth:`from_arrays`). Subclasses give their tensors' shapes, validate their parameters and install weights.
    """

    config: ClassVar[str]  # the baseline's configuration name, which bundle errors name

    def _check_params(self) -> None:
        raise NotImplementedError

    def _install(self, weights: Mapping[str, np.ndarray]) -> None:
        """Set ``weights_`` (and what scoring precomputes from them); ``mean_`` and ``scale_`` are set already."""
        raise NotImplementedError

    @classmethod
    def expected_shapes(cls, params: Mapping[str, Any], dim: int) -> dict[str, tuple[int, ...]]:
        """Every tensor of :meth:`arrays` with its shape, for hyper-parameters ``params`` and ``dim`` features."""
        raise NotImplementedError

    def scores(self, X: Array) -> npt.NDArray[np.float64]:
        """The baseline's score (higher = more likely to fail) without input validation: the hot path."""
        raise NotImplementedError

    def arrays(self) -> dict[str, np.ndarray]:
        check_is_fitted(self, "weights_")
        out = {f"weights.{key}": value for key, value in self.weights_.items()}
        out["mean"] = np.asarray(self.mean_, dtype=np.float64)
        out["scale"] = np.asarray(self.scale_, dtype=np.float64)
        return out

    @classmethod
    def from_arrays(cls, params: Mapping[str, Any], arrays: Mapping[str, np.ndarray], dim: int) -> Self:
        """The fitted detector from :meth:`arrays`' tensors; ValueError naming the tensor that does not fit."""
        detector = cls(**params)
        detector._check_params()
        _check_arrays(cls.config, arrays, cls.expected_shapes(params, dim))
        if not (arrays["scale"] > 0).all():
            raise ValueError(f"{cls.config}: tensor 'scale' must be positive")
        detector.mean_ = np.asarray(arrays["mean"], dtype=np.float64)
        detector.scale_ = np.asarray(arrays["scale"], dtype=np.float64)
        detector._install(
            {key.removeprefix("weights."): arrays[key] for key in arrays if key.startswith("weights.")}
        )
        return detector


# ----------------------------------------------------------------------------- logpZO


class FlowMatchingDetector(BaselineDetector):
    """logpZO (FAIL-Detect): a flow from the reference rows to N(0, I); the score is ||Phi(x)||.

    Training is conditional flow matching on the straight path x_t = (1 - t) x + t eps, eps ~ N(0, I), with the
    velocity target eps - x (FAIL-Detect's objective). A sample is mapped to noise by integrating the learned
    probability-flow ODE dx/dt = v(x, t) from t = 0 to 1 with ``ode_steps`` RK4 steps. FAIL-Detect's code takes
    one Euler step from t = 0 instead; for the exact velocity of a Gaussian that step lands on 0 for every x, so
    here the ODE is integrated, as the method defines the score. With ``standardize`` the rows are first centred
    and scaled per feature (the flow then only has to learn what is not Gaussian); ``mean_`` / ``scale_`` hold it.

    The velocity field is an MLP on [x, t, sin(k pi t), cos(k pi t)] with two SiLU hidden layers of
    ``hidden_dim``.
    """

    config = "logpzo"

    def __init__(
        self,
        hidden_dim: int = 128,
        train_steps: int = 500,
        batch_size: int = 256,
        learning_rate: float = 3e-3,
        ode_steps: int = 8,
        standardize: bool = True,
        random_state: int = 0,
    ) -> None:
        self.hidden_dim = hidden_dim
        self.train_steps = train_steps
        self.batch_size = batch_size
        self.learning_rate = learning_rate
        self.ode_steps = ode_steps
        self.standardize = standardize
        self.random_state = random_state

    def _check_params(self) -> None:
        for name in ("hidden_dim", "train_steps", "batch_size", "ode_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not float(self.learning_rate) > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")

    def fit(self, X: npt.ArrayLike, y: object = None) -> FlowMatchingDetector:
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32])
        self._check_params()
        if data.shape[0] < 2:
            raise ValueError(
                f"{type(self).__name__} needs at least 2 samples to fit, got n_samples = {data.shape[0]}"
            )
        import torch
        from torch import nn

        rows = data.astype(np.float64)
        mean, scale = _standardizer(rows, bool(self.standardize))
        x0_all = torch.from_numpy(((rows - mean) / scale).astype(np.float32))
        dim, width = rows.shape[1], int(self.hidden_dim)
        generator = torch.Generator().manual_seed(int(self.random_state))
        torch.manual_seed(int(self.random_state))
        network = nn.Sequential(
            nn.Linear(dim + 1 + 2 * _TIME_FREQUENCIES, width),
            nn.SiLU(),
            nn.Linear(width, width),
            nn.SiLU(),
            nn.Linear(width, dim),
        )
        steps = int(self.train_steps)
        optimiser = torch.optim.Adam(network.parameters(), lr=float(self.learning_rate))
        k = torch.arange(1, _TIME_FREQUENCIES + 1, dtype=torch.float32) * math.pi
        losses = []
        for step in range(steps):
            # Cosine decay to 0: the last steps average out the noise of the flow-matching targets. (By hand:
            # torch.optim.lr_scheduler's import pulls in torch._dynamo, seconds of CPU.)
            optimiser.param_groups[0]["lr"] = (
                0.5 * float(self.learning_rate) * (1 + math.cos(math.pi * step / steps))
            )
            pick = torch.randint(0, x0_all.shape[0], (int(self.batch_size),), generator=generator)
            x0 = x0_all[pick]
            eps = torch.randn(x0.shape, generator=generator)
            t = torch.rand((x0.shape[0], 1), generator=generator)
            xt = (1.0 - t) * x0 + t * eps
            features = torch.cat([xt, t, torch.sin(k * t), torch.cos(k * t)], dim=1)
            loss = (network(features) - (eps - x0)).pow(2).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
        self.mean_ = mean
        self.scale_ = scale
        self.final_loss_ = float(np.mean(losses[-max(1, steps // 10) :]))
        self._install(
            {
                name.replace(".", "_"): tensor.detach().numpy().astype(np.float32)
                for name, tensor in network.state_dict().items()
            }
        )
        return self

    def _install(self, weights: Mapping[str, np.ndarray]) -> None:
        self.weights_ = {key: np.ascontiguousarray(value, dtype=np.float32) for key, value in weights.items()}
        self.n_features_in_ = int(self.weights_["4_weight"].shape[0])
        w0 = self.weights_["0_weight"]
        # [x, time] @ W0^T = x @ W0x^T + time @ W0t^T: the time part is one row per ODE stage, not per sample.
        self._w0x = np.ascontiguousarray(w0[:, : self.n_features_in_].T)
        self._w0t = np.ascontiguousarray(w0[:, self.n_features_in_ :].T)
        self._w2 = np.ascontiguousarray(self.weights_["2_weight"].T)
        self._w4 = np.ascontiguousarray(self.weights_["4_weight"].T)
        self._inv_scale = (1.0 / np.asarray(self.scale_, dtype=np.float64)).astype(np.float32)
        self._mean32 = np.asarray(self.mean_, dtype=np.float32)
        self._stage_bias: dict[float, F32] = {}

    def _velocity(self, x: F32, t: float) -> F32:
        w = self.weights_
        bias0 = self._stage_bias.get(t)
        if bias0 is None:  # the RK4 stage times repeat on every call: their first-layer biases are cached
            bias0 = self._stage_bias[t] = _time_features(t, 1)[0] @ self._w0t + w["0_bias"]
        h = _silu(x @ self._w0x + bias0)
        h = _silu(h @ self._w2 + w["2_bias"])
        return np.asarray(h @ self._w4 + w["4_bias"], dtype=np.float32)

    def transport(self, X: Array) -> F32:
        """Phi(x): the noise the ODE maps each (already validated) row to, by RK4 from t = 0 to 1."""
        x = (np.asarray(X, dtype=np.float32) - self._mean32) * self._inv_scale
        n = int(self.ode_steps)
        h = np.float32(1.0 / n)
        for step in range(n):
            t = step / n
            k1 = self._velocity(x, t)
            k2 = self._velocity(x + (h / 2) * k1, t + 0.5 / n)
            k3 = self._velocity(x + (h / 2) * k2, t + 0.5 / n)
            k4 = self._velocity(x + h * k3, t + 1.0 / n)
            x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    def scores(self, X: Array) -> npt.NDArray[np.float64]:
        """||Phi(x)|| without input validation: the hot path."""
        z = self.transport(X).astype(np.float64)
        return np.sqrt(np.einsum("ij,ij->i", z, z))

    def logpzo_score(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The noise norm ||Phi(x)|| (higher = less typical of the reference rows)."""
        check_is_fitted(self, "weights_")
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return self.scores(data)

    def score_samples(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """scikit-learn convention (higher = more typical): -||Phi(x)||."""
        return -self.logpzo_score(X)

    @classmethod
    def expected_shapes(cls, params: Mapping[str, Any], dim: int) -> dict[str, tuple[int, ...]]:
        width, time_dim = int(params["hidden_dim"]), 1 + 2 * _TIME_FREQUENCIES
        return {
            "weights.0_weight": (width, dim + time_dim),
            "weights.0_bias": (width,),
            "weights.2_weight": (width, width),
            "weights.2_bias": (width,),
            "weights.4_weight": (dim, width),
            "weights.4_bias": (dim,),
            "mean": (dim,),
            "scale": (dim,),
        }


# ----------------------------------------------------------------------------- SAFE-MLP


class SafeMLPDetector(BaselineDetector):
    """SAFE's MLP variant: s(x) = sigmoid(W2 relu(W1 x + b1) + b2), the failure score in (0, 1).

    SAFE's loss on one time step (its per-step scores accumulate over a rollout; here the decision is taken on
    the first frame, so there is one step): ``w_f * sum_failures(-s) + w_s * sum_successes(s)``, over the batch
    size, with the class weights ``1 / ((count + 1) / n)`` of SAFE's dataset, plus ``l2`` times the sum of the
    squared weights (biases excluded). Adam, ``epochs`` passes in batches of ``batch_size``. ``y`` is 1 for a
    failed rollout (the positive class, Abstain) and 0 for a success (any two labels: the larger is "failed",
    ``classes_`` holds both). With ``standardize`` (SAFE's
    ``normalize_hidden_states``) each feature is centred and scaled first (``mean_``, ``scale_``): the fused
    embedding's halves are unit vectors whose entries vary by hundredths, and without it the L2 penalty wins
    and the MLP learns nothing (ROC-AUC 0.52 against 0.73 on the tests' synthetic D).
    """

    config = "safe_mlp"

    def __init__(
        self,
        hidden_dim: int = 256,
        epochs: int = 500,
        batch_size: int = 512,
        learning_rate: float = 1e-3,
        l2: float = 1e-2,
        standardize: bool = True,
        random_state: int = 0,
    ) -> None:
        self.hidden_dim = hidden_dim
        self.epochs = epochs
        self.batch_size = batch_size
        self.learning_rate = learning_rate
        self.l2 = l2
        self.standardize = standardize
        self.random_state = random_state

    def _check_params(self) -> None:
        for name in ("hidden_dim", "epochs", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not float(self.learning_rate) > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if float(self.l2) < 0:
            raise ValueError(f"l2 must be >= 0, got {self.l2}")

    def fit(self, X: npt.ArrayLike, y: npt.ArrayLike) -> SafeMLPDetector:
        data, labels = validate_data(self, X, y, dtype=[np.float64, np.float32])
        self._check_params()
        if data.shape[0] < 2:
            raise ValueError(f"{type(self).__name__} needs at least 2 samples to fit, got n_samples = 1")
        # Two labels, as scikit-learn classifiers take them: the larger one is "failed" (1 with 0 / 1 labels).
        self.classes_ = np.unique(labels)
        if self.classes_.size != 2:
            raise ValueError(
                f"y: SafeMLPDetector needs exactly 2 classes (1 = failed rollout, 0 = success), got {self.classes_.size}"
            )
        failed = (np.asarray(labels) == self.classes_[1]).astype(np.int64)
        import torch
        from torch import nn

        torch.manual_seed(int(self.random_state))
        generator = torch.Generator().manual_seed(int(self.random_state))
        self.mean_, self.scale_ = _standardizer(np.asarray(data, dtype=np.float64), bool(self.standardize))
        x_all = torch.from_numpy(((data - self.mean_) / self.scale_).astype(np.float32))
        y_all = torch.from_numpy(failed.astype(np.float32))
        n = x_all.shape[0]
        weight_fail = n / (float((failed == 1).sum()) + 1.0)
        weight_success = n / (float((failed == 0).sum()) + 1.0)
        network = nn.Sequential(nn.Linear(x_all.shape[1], int(self.hidden_dim)), nn.ReLU())
        network.append(nn.Linear(int(self.hidden_dim), 1))
        optimiser = torch.optim.Adam(network.parameters(), lr=float(self.learning_rate))
        for _ in range(int(self.epochs)):
            order = torch.randperm(n, generator=generator)
            for start in range(0, n, int(self.batch_size)):
                batch = order[start : start + int(self.batch_size)]
                score = torch.sigmoid(network(x_all[batch])[:, 0])
                fail = y_all[batch]
                task = (
                    weight_fail * (fail * -score).sum() + weight_success * ((1 - fail) * score).sum()
                ) / len(batch)
                penalty = sum(p.pow(2).sum() for name, p in network.named_parameters() if "bias" not in name)
                loss = task + float(self.l2) * penalty
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
        self._install(
            {
                name.replace(".", "_"): tensor.detach().numpy().astype(np.float32)
                for name, tensor in network.state_dict().items()
            }
        )
        return self

    def __sklearn_tags__(self):  # type: ignore[no-untyped-def]
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True  # fit needs the outcomes
        tags.classifier_tags = ClassifierTags(multi_class=False)  # two classes: failed and success
        return tags

    def _install(self, weights: Mapping[str, np.ndarray]) -> None:
        self.weights_ = {key: np.ascontiguousarray(value, dtype=np.float32) for key, value in weights.items()}
        self.n_features_in_ = int(self.weights_["0_weight"].shape[1])
        # The standardisation folds into the first layer: ((x - m) / s) W^T + b = x (W / s)^T + (b - (m / s) W^T).
        w0 = self.weights_["0_weight"].astype(np.float64) / np.asarray(self.scale_)[None, :]
        self._w0 = np.ascontiguousarray(w0.T, dtype=np.float32)
        self._b0 = (self.weights_["0_bias"] - w0 @ np.asarray(self.mean_)).astype(np.float32)
        self._w2 = np.ascontiguousarray(self.weights_["2_weight"].T)

    def logits(self, X: Array) -> npt.NDArray[np.float64]:
        """W2 relu(W1 (x - mean) / scale + b1) + b2 without input validation."""
        h = np.maximum(np.asarray(X, dtype=np.float32) @ self._w0 + self._b0, np.float32(0.0))
        return (h @ self._w2 + self.weights_["2_bias"])[:, 0].astype(np.float64)

    def scores(self, X: Array) -> npt.NDArray[np.float64]:
        """The failure score s(x) in (0, 1) without input validation: the hot path."""
        return 1.0 / (1.0 + np.exp(-np.clip(self.logits(X), -700.0, 700.0)))

    def failure_score(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """s(x): higher = more likely to fail."""
        check_is_fitted(self, "weights_")
        data: Array = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return self.scores(data)

    def score_samples(self, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """scikit-learn convention (higher = more typical): -s(x)."""
        return -self.failure_score(X)

    @classmethod
    def expected_shapes(cls, params: Mapping[str, Any], dim: int) -> dict[str, tuple[int, ...]]:
        width = int(params["hidden_dim"])
        return {
            "weights.0_weight": (width, dim),
            "weights.0_bias": (width,),
            "weights.2_weight": (1, width),
            "weights.2_bias": (1,),
            "mean": (dim,),
            "scale": (dim,),
        }


BASELINE_ESTIMATORS: dict[str, type[BaselineDetector]] = {
    "logpzo": FlowMatchingDetector,
    "safe_mlp": SafeMLPDetector,
}


def make_baseline(name: str, settings: BaselineSettings, seed: int) -> BaselineDetector:
    """The unfitted estimator of a baseline configuration."""
    if name == "logpzo":
        return FlowMatchingDetector(
            hidden_dim=settings.flow_hidden,
            train_steps=settings.flow_train_steps,
            ode_steps=settings.flow_ode_steps,
            random_state=seed,
        )
    if name == "safe_mlp":
        return SafeMLPDetector(
            hidden_dim=settings.mlp_hidden, epochs=settings.mlp_epochs, l2=settings.mlp_l2, random_state=seed
        )
    raise ValueError(f"config: unknown baseline {name!r}; choose from {', '.join(BASELINES)}")


# ----------------------------------------------------------------------------- the binary decision rule


def conformal_threshold(scores: npt.ArrayLike, alpha: float) -> float:
    """Split conformal: the ``ceil((n + 1)(1 - alpha))``-th smallest calibration score, or the largest when that
    rank exceeds n (detector.conformal.conformal_quantile with ``clip_to_largest``, as both papers do).

    With exchangeable successful rollouts, a new success scores at or above it with probability <= alpha
    (when (n + 1)(1 - alpha) <= n; with fewer rows it is the largest score, and the bound is weaker).
    """
    return conformal_quantile(scores, alpha, clip_to_largest=True)


def binary_rule(calibration_scores: npt.ArrayLike, alpha: float) -> dict[str, F32]:
    """The rule's arrays: the conformal threshold and the logistic's scale (the scores' spread, floored)."""
    values = np.asarray(calibration_scores, dtype=np.float64)
    threshold = conformal_threshold(values, alpha)
    scale = max(float(values.std()), 1e-6 * abs(threshold), 1e-12)
    return {"threshold": np.array([threshold], np.float32), "scale": np.array([scale], np.float32)}


def binary_probabilities(arrays: Mapping[str, np.ndarray], score: npt.ArrayLike) -> F32:
    """(Act, Think, Abstain) columns for scores (B, 1): Think 0; Abstain wins at and above the threshold."""
    s = np.asarray(score, dtype=np.float64)[:, 0]
    threshold, scale = float(arrays["threshold"][0]), float(arrays["scale"][0])
    with np.errstate(over="ignore"):
        p = 1.0 / (1.0 + np.exp(-(s - threshold) / scale))
    out = np.zeros((s.shape[0], 3), dtype=np.float32)
    abstain = p.astype(np.float32)
    # At or above the threshold Abstain must win the argmax even where float32 rounds p to 1/2.
    abstain = np.where(
        s >= threshold, np.maximum(abstain, np.nextafter(np.float32(0.5), np.float32(1))), abstain
    )
    out[:, 2] = abstain
    out[:, 0] = np.float32(1.0) - abstain
    out[~np.isfinite(s)] = np.nan  # no evidence: the router Abstains on non-finite probabilities
    return out
