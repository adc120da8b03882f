"""The router MLP of paper Eq. 5 (BN -> 64 -> ReLU -> 32 -> ReLU -> 3 -> softmax), the raw/PCA-feature baseline
MLP (512, 128, BatchNorm, dropout), their training with early stopping, and the mixup synthesis of Think samples.

Training runs in torch on the CPU; inference (:func:`forward_numpy`) is a numpy re-implementation of the eval-mode
network so that loading a bundle for scoring needs no torch.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from detector.constants import Decision
from detector.dataset import Dataset

if TYPE_CHECKING:  # torch is imported lazily: scoring a loaded bundle needs numpy only
    from torch import nn

logger = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]

ARCHITECTURES = ("router", "baseline")


def build_network(architecture: str, input_dim: int, dropout: float = 0.3) -> nn.Sequential:
    """``router``: BN(u) -> 64 -> ReLU -> 32 -> ReLU -> 3 (Eq. 5). ``baseline``: BN -> 512 -> 128 -> 3 with BN+dropout."""
    from torch import nn

    if input_dim < 1:
        raise ValueError(f"input_dim must be >= 1, got {input_dim}")
    if architecture == "router":
        return nn.Sequential(
            nn.BatchNorm1d(input_dim),
            nn.Linear(input_dim, 64),
            nn.ReLU(),
            nn.Linear(64, 32),
            nn.ReLU(),
            nn.Linear(32, 3),
        )
    if architecture == "baseline":
        return nn.Sequential(
            nn.BatchNorm1d(input_dim),
            nn.Linear(input_dim, 512),
            nn.BatchNorm1d(512),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(512, 128),
            nn.BatchNorm1d(128),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(128, 3),
        )
    raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")


def mixup_pairs(
    n_success: int, n_failure: int, n_think: int, rng: np.random.Generator, alpha: float = 0.5
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.float64]]:
    """Pairs (success row, failure row) and lambda ~ Beta(alpha, alpha) for z = lambda z_s + (1 - lambda) z_f (Eq. 8)."""
    if n_think > 0 and (n_success == 0 or n_failure == 0):
        raise ValueError("mixup needs at least one successful and one failed rollout")
    success = rng.integers(0, max(n_success, 1), size=n_think)
    failure = rng.integers(0, max(n_failure, 1), size=n_think)
    lam = rng.beta(alpha, alpha, size=n_think)
    return success.astype(np.int64), failure.astype(np.int64), lam


def mix(
    a: npt.NDArray[np.float32], b: npt.NDArray[np.float32], lam: npt.NDArray[np.float64]
) -> npt.NDArray[np.float32]:
    """Row-wise lambda * a + (1 - lambda) * b."""
    weights = lam.astype(np.float32)[:, None]
    return (weights * a + (1.0 - weights) * b).astype(np.float32)


@dataclass(frozen=True)
class LabelledSamples:
    """Embeddings with router labels: real rollouts (Act / Abstain) and mixup Think samples."""

    z_vis: F32
    z_text: F32
    labels: npt.NDArray[np.int64]


def labelled_samples(
    dataset: Dataset, rows: npt.ArrayLike, rng: np.random.Generator, think_ratio: float = 0.5
) -> LabelledSamples:
    """Successes -> Act, failures -> Abstain, plus ``think_ratio * len(rows)`` mixup Think samples (Eq. 8).

    The Think samples mix the raw vision and text embeddings of a random (success, failure) pair with the same
    lambda ~ Beta(0.5, 0.5); with no success or no failure among ``rows`` none are made.
    """
    idx = np.asarray(rows, dtype=np.int64)
    success, failure = idx[dataset.outcome[idx] == 1], idx[dataset.outcome[idx] == 0]
    n_think = int(round(think_ratio * idx.size)) if success.size and failure.size else 0
    pick_s, pick_f, lam = mixup_pairs(success.size, failure.size, n_think, rng)
    vis_think = mix(dataset.z_vis[success[pick_s]], dataset.z_vis[failure[pick_f]], lam)
    text_think = mix(dataset.z_text[success[pick_s]], dataset.z_text[failure[pick_f]], lam)
    labels = np.where(dataset.outcome[idx] == 1, int(Decision.ACT), int(Decision.ABSTAIN)).astype(np.int64)
    return LabelledSamples(
        z_vis=np.concatenate([dataset.z_vis[idx], vis_think]).astype(np.float32),
        z_text=np.concatenate([dataset.z_text[idx], text_think]).astype(np.float32),
        labels=np.concatenate([labels, np.full(n_think, int(Decision.THINK), dtype=np.int64)]),
    )


@dataclass(frozen=True)
class TrainSettings:
    """Hyper-parameters of MLP training (paper Sec. III-D)."""

    learning_rate: float = 1e-3
    batch_size: int = 64
    max_epochs: int = 200
    patience: int = 15
    holdout_fraction: float = 0.15
    weight_decay: float = 0.0
    dropout: float = 0.3


def _stratified_holdout(
    labels: npt.NDArray[np.int64], fraction: float, rng: np.random.Generator
) -> npt.NDArray[np.bool_]:
    holdout = np.zeros(labels.shape[0], dtype=bool)
    for value in np.unique(labels):
        rows = np.flatnonzero(labels == value)
        n_hold = int(round(fraction * rows.size))
        if rows.size >= 2:
            n_hold = min(max(n_hold, 1), rows.size - 1)
        else:
            n_hold = 0
        holdout[rng.permutation(rows)[:n_hold]] = True
    return holdout


def train_network(
    architecture: str,
    features: npt.NDArray[np.float32],
    labels: npt.NDArray[np.int64],
    seed: int,
    settings: TrainSettings = TrainSettings(),
) -> nn.Sequential:
    """Cross-entropy training with Adam, early stopping on a stratified hold-out of ``holdout_fraction``.

    Returns the network (eval mode) with the weights of the epoch with the lowest hold-out loss.
    """
    if features.ndim != 2 or features.shape[0] != labels.shape[0]:
        raise ValueError(f"features {features.shape} and labels {labels.shape} do not match")
    import torch
    from torch import nn

    if features.shape[0] < 4:
        raise ValueError(f"need at least 4 training samples for the MLP, got {features.shape[0]}")
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    holdout = _stratified_holdout(labels, settings.holdout_fraction, rng)
    x_train = torch.from_numpy(np.ascontiguousarray(features[~holdout], dtype=np.float32))
    y_train = torch.from_numpy(labels[~holdout].astype(np.int64))
    x_hold = torch.from_numpy(np.ascontiguousarray(features[holdout], dtype=np.float32))
    y_hold = torch.from_numpy(labels[holdout].astype(np.int64))
    network = build_network(architecture, features.shape[1], dropout=settings.dropout)
    optimiser = torch.optim.Adam(
        network.parameters(), lr=settings.learning_rate, weight_decay=settings.weight_decay
    )
    loss_fn = nn.CrossEntropyLoss()
    generator = torch.Generator().manual_seed(seed)
    best_loss, best_state, stale = float("inf"), copy.deepcopy(network.state_dict()), 0
    n_train = x_train.shape[0]
    for epoch in range(settings.max_epochs):
        network.train()
        order = torch.randperm(n_train, generator=generator)
        for start in range(0, n_train, settings.batch_size):
            batch = order[start : start + settings.batch_size]
            if batch.numel() < 2:  # BatchNorm needs two rows in training mode
                continue
            optimiser.zero_grad()
            loss = loss_fn(network(x_train[batch]), y_train[batch])
            loss.backward()
            optimiser.step()
        network.eval()
        with torch.no_grad():
            hold_loss = float(loss_fn(network(x_hold), y_hold)) if x_hold.shape[0] else float(loss)
        if hold_loss < best_loss - 1e-5:
            best_loss, best_state, stale = hold_loss, copy.deepcopy(network.state_dict()), 0
        else:
            stale += 1
            if stale >= settings.patience:
                logger.debug("early stop at epoch %d (best hold-out loss %.4f)", epoch, best_loss)
                break
    network.load_state_dict(best_state)
    network.eval()
    return network


def network_arrays(network: nn.Sequential) -> dict[str, npt.NDArray[np.float32]]:
    """The state dict as float32 numpy arrays (BatchNorm's num_batches_tracked is dropped: unused at inference)."""
    return {
        name: tensor.detach().cpu().numpy().astype(np.float32)
        for name, tensor in network.state_dict().items()
        if not name.endswith("num_batches_tracked")
    }


_WIDTHS = {"router": (64, 32, 3), "baseline": (512, 128, 3)}


def expected_shapes(architecture: str, input_dim: int) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the inference weights (the torch state dict minus num_batches_tracked), torch-free."""
    kinds = _layer_kinds(architecture)
    widths = iter(_WIDTHS[architecture])
    shapes: dict[str, tuple[int, ...]] = {}
    dim = input_dim
    for index, kind in enumerate(kinds):
        if kind == "bn":
            for leaf in ("weight", "bias", "running_mean", "running_var"):
                shapes[f"{index}.{leaf}"] = (dim,)
        elif kind == "linear":
            width = next(widths)
            shapes[f"{index}.weight"] = (width, dim)
            shapes[f"{index}.bias"] = (width,)
            dim = width
    return shapes


def forward_numpy(
    architecture: str, arrays: Mapping[str, np.ndarray], inputs: npt.NDArray[np.float32]
) -> npt.NDArray[np.float32]:
    """Eval-mode forward pass in numpy -> softmax probabilities (B, 3); ``inputs`` (B, k) are the network's:
    score vectors u for the router, features for the feature baselines."""
    x = np.asarray(inputs, dtype=np.float32)
    for index, module in enumerate(_layer_kinds(architecture)):
        prefix = f"{index}."
        if module == "bn":
            mean, var = arrays[prefix + "running_mean"], arrays[prefix + "running_var"]
            x = (x - mean) / np.sqrt(var + np.float32(1e-5)) * arrays[prefix + "weight"] + arrays[
                prefix + "bias"
            ]
        elif module == "linear":
            x = x @ arrays[prefix + "weight"].T + arrays[prefix + "bias"]
        elif module == "relu":
            x = np.maximum(x, np.float32(0.0))
    x = x - x.max(axis=1, keepdims=True)
    expx = np.exp(x)
    return (expx / expx.sum(axis=1, keepdims=True)).astype(np.float32)


def _layer_kinds(architecture: str) -> tuple[str, ...]:
    if architecture == "router":
        return ("bn", "linear", "relu", "linear", "relu", "linear")
    if architecture == "baseline":
        return ("bn", "linear", "bn", "relu", "dropout", "linear", "bn", "relu", "dropout", "linear")
    raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")
