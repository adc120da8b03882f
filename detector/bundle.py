"""Fitted detectors (:class:`DetectorBank`) and the calibration bundle on disk (:class:`CalibrationBundle`).

A bundle is a directory::

    manifest.json            configuration, dims, backbone id, dataset hash, validation ids, metrics, checksums
    detectors.safetensors    PCA maps, GMM parameters (shrunk covariances), kNN reference rows
    router.safetensors       router MLP weights (and the post-Think router for vision-only configurations)
    monitor.safetensors      optional (``att calibrate --monitor``): the run-time monitor's projections, per-progress
                             GMMs / kNN references, probe and conformal band (detector/monitor.py); the manifest's
                             ``monitor`` entry says what it holds

Loading reads JSON and safetensors only (never pickle), verifies sha256 checksums and every tensor's shape, and
refuses a bundle whose backbone id or feature dims differ from what the caller expects.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
import platform
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from att_wire.frames import UNKNOWN
from detector.baselines import (
    BASELINE_ESTIMATORS,
    BASELINE_INPUTS,
    BINARY_RULE,
    BINARY_RULE_SHAPES,
    BaselineDetector,
    binary_probabilities,
)
from detector.conformal import CONFORMAL_SCORE, ConformalRule
from detector.constants import (
    BASELINE_FEATURES,
    DEFAULT_RULE,
    DETECTOR_BASELINES,
    DETECTOR_NAMES,
    NORMALISATIONS,
    RULES,
    Decision,
    canonical_config,
    config_scores,
    is_vision_only,
)
from detector.dataset import fuse
from detector.estimators import FeatureProjector, NearestNeighborDetector, ShrunkGaussianMixture
from detector.monitor import StepMonitor
from detector.router import expected_shapes, forward_numpy

logger = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]
BUNDLE_FORMAT = "att-calibration-bundle"
BUNDLE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
DETECTORS_FILE = "detectors.safetensors"
ROUTER_FILE = "router.safetensors"
MONITOR_FILE = "monitor.safetensors"
GMM_NAMES = ("gmm_vision", "gmm_text", "gmm_fused")
BASELINE_PREFIX = "baseline."


def frames_record(meta: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest's ``frame_encoding`` (att_wire.frames.FrameEncoding.label(), e.g. ``jpeg90``) and
    ``frame_sizes`` (per camera the size the client resized to, ``none`` where it did not) of the frames the
    dataset was embedded from, as its meta says (``unknown`` where it says nothing: a dataset from before)."""
    sizes = meta.get("frame_sizes")
    return {
        "frame_encoding": str(meta.get("frame_encoding") or UNKNOWN),
        "frame_sizes": {str(k): str(v) for k, v in sizes.items()} if isinstance(sizes, Mapping) else UNKNOWN,
    }


def manifest_frames(manifest: Mapping[str, Any]) -> tuple[str, dict[str, str]]:
    """(frame_encoding, frame_sizes) a bundle was calibrated on; ("", {}) for an older bundle without them."""
    encoding = manifest.get("frame_encoding")
    sizes = manifest.get("frame_sizes")
    return (
        "" if not isinstance(encoding, str) or encoding == UNKNOWN else encoding,
        {str(k): str(v) for k, v in sizes.items()} if isinstance(sizes, Mapping) else {},
    )


class BundleError(ValueError):
    """A calibration bundle is missing, corrupt, or does not fit the caller's backbone / feature dims."""


def embedding_rows(name: str, array: npt.ArrayLike, dim: int) -> F32:
    """(B, dim) float32 view of an embedding batch, or ValueError naming the argument (no finite check)."""
    values = np.asarray(array)
    if values.dtype.kind not in "fiu":
        raise ValueError(f"{name}: must be numeric, got dtype {values.dtype}")
    values = np.asarray(values, dtype=np.float32)
    if values.ndim == 1:
        values = values[None, :]
    if values.ndim != 2 or values.shape[1] != dim:
        raise ValueError(f"{name}: expected shape (B, {dim}), got {np.shape(array)}")
    return values


def finite_squared_norms(name: str, values: F32) -> F32:
    """Squared row norms of a float32 batch, or ValueError naming it when an entry is NaN or Inf.

    A row's squared norm is finite exactly when its entries are, unless squaring overflows (|x| > 1e19):
    one pass over the rows instead of an elementwise mask, with the exact check only where it is not
    finite. The fused projection needs these norms too, so the check costs no extra pass over the batch.
    """
    with np.errstate(over="ignore"):  # an overflow is re-checked exactly below
        squared = np.vecdot(values, values)
    if not np.isfinite(squared).all() and not np.isfinite(values).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    return squared


@dataclass
class DetectorBank:
    """The four detectors of u (Eq. 4): PCA + shrunk GMM per modality, and 1-NN in the vision PCA space."""

    projectors: dict[str, FeatureProjector]  # keyed by GMM name; knn_vision uses gmm_vision's projector
    mixtures: dict[str, ShrunkGaussianMixture]
    knn: NearestNeighborDetector
    vision_dim: int
    text_dim: int
    # detector.constants.NORMALISATIONS: "l2" projects the L2-normalised vision / text rows (the fused input is
    # normalised per part either way); "standardise" projects the raw rows (the standardisation is in the map).
    normalisation: str = "standardise"

    def project(self, name: str, features: F32) -> F32:
        return np.asarray(self.projectors[name].project(features), dtype=np.float32)

    def _stacked_weights(self) -> tuple[F32, F32]:
        """[W_v | W_fv] and [W_t | W_ft]: each modality's PCA map beside its rows of the fused map (cached)."""
        cached = self.__dict__.get("_stacked")
        if cached is None:
            fused = self.projectors["gmm_fused"]._weight32
            cached = (
                np.ascontiguousarray(
                    np.concatenate(
                        [self.projectors["gmm_vision"]._weight32, fused[: self.vision_dim]], axis=1
                    )
                ),
                np.ascontiguousarray(
                    np.concatenate([self.projectors["gmm_text"]._weight32, fused[self.vision_dim :]], axis=1)
                ),
            )
            self.__dict__["_stacked"] = cached
        return cached

    def projections(
        self, z_vis: F32, z_text: F32, squared_norms: tuple[F32, F32] | None = None
    ) -> dict[str, F32]:
        """PCA-space inputs of the three GMMs (the kNN uses the vision one) for pre-validated float32 batches.

        Two GEMMs give all three without materialising z_fused: with the fused map's rows split by modality,
        W_f = [W_fv ; W_ft], fuse(v, t) @ W_f = (v @ W_fv) / |v| + (t @ W_ft) / |t|, so v @ [W_v | W_fv] and
        t @ [W_t | W_ft] hold every projection. All three are always computed the same way, so a detector's
        score does not depend on which other detectors were requested. ``squared_norms`` are the rows'
        ||v||^2 and ||t||^2 when the caller has them already (from the finite check). With the "l2"
        normalisation the unimodal projections are scaled by the same inverse norms: (v / |v|) @ W_v.
        """
        vis_weight, text_weight = self._stacked_weights()
        vis_dim = self.projectors["gmm_vision"].n_components_
        text_dim = self.projectors["gmm_text"].n_components_
        by_vis, by_text = z_vis @ vis_weight, z_text @ text_weight
        vis_sq, text_sq = squared_norms or (np.vecdot(z_vis, z_vis), np.vecdot(z_text, z_text))
        # Same zero-norm guard as fuse().
        inv_vis = 1.0 / np.maximum(np.sqrt(vis_sq), np.float32(1e-12))
        inv_text = 1.0 / np.maximum(np.sqrt(text_sq), np.float32(1e-12))
        fused = by_vis[:, vis_dim:] * inv_vis[:, None]
        fused += by_text[:, text_dim:] * inv_text[:, None]
        fused += self.projectors["gmm_fused"]._bias32
        vis, text = by_vis[:, :vis_dim], by_text[:, :text_dim]
        if self.normalisation == "l2":
            vis, text = vis * inv_vis[:, None], text * inv_text[:, None]
        return {
            "gmm_vision": vis + self.projectors["gmm_vision"]._bias32,
            "gmm_text": text + self.projectors["gmm_text"]._bias32,
            "gmm_fused": fused,
        }

    def scores(
        self,
        z_vis: F32,
        z_text: F32,
        names: tuple[str, ...] = DETECTOR_NAMES,
        squared_norms: tuple[F32, F32] | None = None,
    ) -> F32:
        """Requested columns of u for pre-validated float32 (B, Dv) / (B, Dt) batches."""
        unknown = [name for name in names if name not in DETECTOR_NAMES]
        if unknown:
            raise ValueError(f"unknown detector {unknown[0]!r}; choose from {DETECTOR_NAMES}")
        projected = self.projections(z_vis, z_text, squared_norms)
        out = np.empty((z_vis.shape[0], len(names)), dtype=np.float32)
        for column, name in enumerate(names):
            if name == "knn_vision":
                out[:, column] = self.knn.distances(projected["gmm_vision"])
            else:
                out[:, column] = self.mixtures[name].distances(projected[name])
        return out

    def features(self, kind: str, z_vis: F32, z_text: F32) -> F32:
        """Baseline inputs: raw fused features or their fused-PCA projection."""
        fused = fuse(z_vis, z_text)
        if kind == "z_fused":
            return fused
        if kind == "pca_fused":
            return self.project("gmm_fused", fused)
        raise ValueError(f"unknown feature kind {kind!r}")

    def arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for name in GMM_NAMES:
            projector, mixture = self.projectors[name], self.mixtures[name]
            out[f"{name}.projection_weight"] = projector.weight_
            out[f"{name}.projection_bias"] = projector.bias_
            out[f"{name}.means"] = mixture.means_
            out[f"{name}.covariances"] = mixture.covariances_
            out[f"{name}.weights"] = mixture.weights_
        out["knn_vision.reference"] = self.knn.reference_
        return {key: np.ascontiguousarray(value) for key, value in out.items()}

    def shapes(self) -> dict[str, list[int]]:
        return {key: list(value.shape) for key, value in self.arrays().items()}

    @classmethod
    def from_arrays(
        cls, arrays: dict[str, np.ndarray], vision_dim: int, text_dim: int, normalisation: str = "standardise"
    ) -> DetectorBank:
        projectors = {
            name: FeatureProjector.from_affine(
                arrays[f"{name}.projection_weight"], arrays[f"{name}.projection_bias"]
            )
            for name in GMM_NAMES
        }
        mixtures = {
            name: ShrunkGaussianMixture.from_arrays(
                arrays[f"{name}.means"], arrays[f"{name}.covariances"], arrays[f"{name}.weights"]
            )
            for name in GMM_NAMES
        }
        knn = NearestNeighborDetector.from_reference(arrays["knn_vision.reference"])
        return cls(projectors, mixtures, knn, vision_dim, text_dim, normalisation)


def _load_checked(where: str, root: Path, manifest: dict[str, Any], name: str) -> dict[str, np.ndarray]:
    """A bundle file's tensors, after checking its sha256 against the manifest's."""
    file_path = root / name
    entry = manifest["files"].get(name) if isinstance(manifest.get("files"), dict) else None
    if not isinstance(entry, dict) or "sha256" not in entry:
        raise BundleError(f"{where}: {MANIFEST} has no checksum for {name}")
    if not file_path.is_file():
        raise BundleError(f"{where}: {name} is missing")
    actual = _sha256(file_path)
    if actual != entry["sha256"]:
        raise BundleError(
            f"{where}: {name} sha256 {actual[:16]}... does not match the manifest's {str(entry['sha256'])[:16]}... "
            "(file changed or truncated)"
        )
    try:
        return load_file(str(file_path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise BundleError(f"{where}: {name} is not a readable safetensors file: {exc}") from exc


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def library_versions() -> dict[str, str]:
    import safetensors
    import scipy
    import sklearn

    versions = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__}
    versions.update({"scikit-learn": sklearn.__version__, "safetensors": safetensors.__version__})
    try:
        import torch

        versions["torch"] = torch.__version__
    except ImportError:  # scoring-only installs may lack torch
        pass
    return versions


@dataclass(frozen=True)
class RouterSpec:
    """One trained MLP: its architecture, the names of its inputs and its float32 weights."""

    architecture: str
    input_names: tuple[str, ...]
    arrays: dict[str, np.ndarray]

    @property
    def input_dim(self) -> int:
        return len(self.input_names)

    def classify(self, u: F32) -> F32:
        if self.architecture == BINARY_RULE:  # a detector baseline's conformal threshold (no MLP)
            return binary_probabilities(self.arrays, u)
        return forward_numpy(self.architecture, self.arrays, u)


def input_names(config: str, vision_dim: int, text_dim: int, pca_dim: int) -> tuple[str, ...]:
    """Names of the MLP inputs of a configuration (score names, or feature names for the baselines)."""
    scores = config_scores(config)
    if scores is not None:
        return scores
    if config == "mlp_raw":
        return tuple(f"z_fused[{i}]" for i in range(vision_dim + text_dim))
    if config == "mlp_pca":
        return tuple(f"pca_fused[{i}]" for i in range(pca_dim))
    if config in DETECTOR_BASELINES:
        return (config,)  # the baseline's own score, thresholded by the binary rule
    raise ValueError(f"config: unknown {config!r}")


class CalibrationBundle:
    """Detectors + router MLP(s) for one configuration, with the manifest describing how they were made."""

    def __init__(
        self,
        *,
        config: str,
        detectors: DetectorBank,
        router: RouterSpec,
        think_router: RouterSpec | None,
        backbone_id: str,
        manifest: dict[str, Any] | None = None,
        baseline: BaselineDetector | None = None,
        monitor: StepMonitor | None = None,
    ) -> None:
        self.config = canonical_config(config)
        if (self.config in DETECTOR_BASELINES) != (baseline is not None):
            raise ValueError(
                f"config {self.config!r}: a baseline estimator is needed exactly for {DETECTOR_BASELINES}"
            )
        self.baseline = baseline
        self.monitor = monitor
        if monitor is not None and (monitor.vision_dim_, monitor.text_dim_) != (
            detectors.vision_dim,
            detectors.text_dim,
        ):
            raise ValueError(
                f"monitor: fitted on dims ({monitor.vision_dim_}, {monitor.text_dim_}), the detectors have "
                f"({detectors.vision_dim}, {detectors.text_dim})"
            )
        self.detectors = detectors
        self.router = router
        self.think_router = think_router
        self.backbone_id = backbone_id
        self.vision_dim = detectors.vision_dim
        self.text_dim = detectors.text_dim
        self.manifest: dict[str, Any] = dict(manifest or {})
        self.bundle_id: str = str(self.manifest.get("bundle_id", f"{config}-unsaved"))
        self.decision_rule, self.conformal, self.conformal_unavailable = self._decision_from_manifest()

    # ----------------------------------------------------------------- decisions
    def _decision_from_manifest(self) -> tuple[str, ConformalRule | None, str]:
        """The manifest's ``decision`` entry (absent: the MLP rule); ValueError naming the field if malformed."""
        entry = self.manifest.get("decision")
        if entry is None:
            return DEFAULT_RULE, None, "the bundle has no conformal thresholds"
        if not isinstance(entry, dict) or entry.get("rule") not in RULES:
            raise ValueError(f"decision.rule: must be one of {', '.join(RULES)}, got {entry!r}")
        conformal = None
        if entry.get("conformal") is not None:
            conformal = ConformalRule.from_manifest(entry["conformal"])
            missing = [
                names
                for names in (self.score_vector_names, self.think_score_vector_names)
                if CONFORMAL_SCORE not in names
            ]
            if missing:
                raise ValueError(
                    f"decision.conformal: thresholds {CONFORMAL_SCORE}, which config {self.config!r} does not score"
                )
        if entry["rule"] == "conformal" and conformal is None:
            raise ValueError("decision.conformal: the conformal rule needs its thresholds")
        return str(entry["rule"]), conformal, str(entry.get("conformal_unavailable") or "")

    @property
    def available_rules(self) -> tuple[str, ...]:
        """The decision rules this bundle can apply: always the MLP's, the conformal one where fitted."""
        return RULES if self.conformal is not None else (DEFAULT_RULE,)

    def _rule(self, rule: str | None) -> str:
        rule = self.decision_rule if rule is None else rule
        if rule not in self.available_rules:
            raise ValueError(
                f"rule: {rule!r} is not available in bundle {self.bundle_id} ({self.available_rules})"
            )
        return rule

    def decide(
        self, u: npt.ArrayLike, probabilities: npt.ArrayLike, rule: str | None = None
    ) -> npt.NDArray[np.int64]:
        """Act / Think / Abstain per row of u (B, k), by the bundle's rule (or ``rule``).

        ``probabilities`` are the MLP's for the same rows (``classify(u)``): the MLP rule takes their argmax;
        the conformal rule thresholds u's fused GMM column. A row with a non-finite entry never Acts.
        """
        return self._decide(self.score_vector_names, u, probabilities, rule)

    def decide_think(
        self, u_think: npt.ArrayLike, probabilities: npt.ArrayLike, rule: str | None = None
    ) -> npt.NDArray[np.int64]:
        """``decide`` for post-Think vectors (``think_score_vector``) and their ``classify_think`` probabilities."""
        return self._decide(self.think_score_vector_names, u_think, probabilities, rule)

    def _decide(
        self, names: tuple[str, ...], u: npt.ArrayLike, probabilities: npt.ArrayLike, rule: str | None
    ) -> npt.NDArray[np.int64]:
        p = np.asarray(probabilities, dtype=np.float32).reshape(-1, 3)
        if self._rule(rule) == "conformal":
            if self.conformal is None:  # _rule admits conformal only with its thresholds
                raise ValueError("rule: conformal needs the bundle's conformal thresholds")
            values = np.asarray(u, dtype=np.float32).reshape(p.shape[0], len(names))
            decisions = self.conformal.decide(values[:, names.index(CONFORMAL_SCORE)])
        else:
            decisions = np.argmax(p, axis=1).astype(np.int64)
        decisions[~np.isfinite(p).all(axis=1)] = int(Decision.ABSTAIN)
        return decisions

    # ----------------------------------------------------------------- scoring
    @property
    def score_vector_names(self) -> tuple[str, ...]:
        return self.router.input_names

    @property
    def think_score_vector_names(self) -> tuple[str, ...]:
        return (self.think_router or self.router).input_names

    def _inputs(
        self, z_vis: npt.ArrayLike, z_text: npt.ArrayLike, text_field: str, check_finite: bool
    ) -> tuple[F32, F32, tuple[F32, F32] | None]:
        """Validated float32 batches, with their squared row norms when the finite check computed them."""
        vis = embedding_rows("z_vis", z_vis, self.vision_dim)
        text = embedding_rows(text_field, z_text, self.text_dim)
        if vis.shape[0] != text.shape[0]:
            raise ValueError(f"{text_field}: has {text.shape[0]} rows but z_vis has {vis.shape[0]}")
        if not check_finite:
            return vis, text, None
        return vis, text, (finite_squared_norms("z_vis", vis), finite_squared_norms(text_field, text))

    def detector_scores(
        self, z_vis: npt.ArrayLike, z_text: npt.ArrayLike, *, check_finite: bool = True
    ) -> F32:
        """u (Eq. 4) for every row: float32 (B, 4) in DETECTOR_NAMES order."""
        vis, text, norms = self._inputs(z_vis, z_text, "z_text", check_finite)
        return self.detectors.scores(vis, text, squared_norms=norms)

    def baseline_scores(self, vis: F32, text: F32) -> F32:
        """A detector baseline's score (B, 1) for pre-validated float32 batches (logpZO's noise norm or SAFE's s)."""
        if self.baseline is None:
            raise BundleError(f"config {self.config!r} has no baseline detector")
        features = self.detectors.features(BASELINE_INPUTS[self.config], vis, text)
        return self.baseline.scores(features).astype(np.float32)[:, None]

    def _vector(self, spec: RouterSpec, vis: F32, text: F32, norms: tuple[F32, F32] | None) -> F32:
        if self.baseline is not None:
            return self.baseline_scores(vis, text)
        if self.config in BASELINE_FEATURES and spec is self.router:
            return self.detectors.features(BASELINE_FEATURES[self.config], vis, text)
        return self.detectors.scores(vis, text, spec.input_names, norms)

    def score_vector(self, z_vis: npt.ArrayLike, z_text: npt.ArrayLike, *, check_finite: bool = True) -> F32:
        """The router MLP's input for this configuration: float32 (B, k)."""
        return self._vector(self.router, *self._inputs(z_vis, z_text, "z_text", check_finite))

    def _classify(self, spec: RouterSpec, u: npt.ArrayLike, name: str) -> F32:
        values = np.asarray(u, dtype=np.float32)
        if values.ndim == 1:
            values = values[None, :]
        if values.ndim != 2 or values.shape[1] != spec.input_dim:
            raise ValueError(f"{name}: expected shape (B, {spec.input_dim}), got {np.shape(u)}")
        if not np.isfinite(values).all():
            raise ValueError(f"{name}: contains NaN or Inf")
        return spec.classify(values)

    def classify(self, u: npt.ArrayLike) -> F32:
        """Router probabilities (B, 3) over (Act, Think, Abstain) for score vectors u (B, k)."""
        return self._classify(self.router, u, "u")

    def think_score_vector(
        self, z_vis: npt.ArrayLike, z_text_think: npt.ArrayLike, *, check_finite: bool = True
    ) -> F32:
        """Post-Think input: the fused GMM score for vision-only configs, else the config's own vector."""
        inputs = self._inputs(z_vis, z_text_think, "z_text_think", check_finite)
        return self._vector(self.think_router or self.router, *inputs)

    def classify_think(self, u: npt.ArrayLike) -> F32:
        return self._classify(self.think_router or self.router, u, "u_think")

    # ----------------------------------------------------------------- disk
    def _detector_arrays(self) -> dict[str, np.ndarray]:
        """The detectors file's tensors: the bank's, and a detector baseline's under ``baseline.``."""
        arrays = self.detectors.arrays()
        if self.baseline is not None:
            arrays.update(
                {f"{BASELINE_PREFIX}{k}": np.ascontiguousarray(v) for k, v in self.baseline.arrays().items()}
            )
        return arrays

    def save(self, path: str | Path) -> Path:
        """Write the bundle directory (files are written first, the manifest with their checksums last)."""
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        save_file(self._detector_arrays(), str(out / DETECTORS_FILE), metadata={"format": BUNDLE_FORMAT})
        router_arrays = {f"router.{key}": np.ascontiguousarray(v) for key, v in self.router.arrays.items()}
        if self.think_router is not None:
            router_arrays.update(
                {
                    f"think_router.{key}": np.ascontiguousarray(v)
                    for key, v in self.think_router.arrays.items()
                }
            )
        save_file(router_arrays, str(out / ROUTER_FILE), metadata={"format": BUNDLE_FORMAT})
        names = [DETECTORS_FILE, ROUTER_FILE]
        if self.monitor is not None:
            save_file(self.monitor.arrays(), str(out / MONITOR_FILE), metadata={"format": BUNDLE_FORMAT})
            names.append(MONITOR_FILE)
        elif (out / MONITOR_FILE).exists():
            (
                out / MONITOR_FILE
            ).unlink()  # a monitor of an earlier save in this directory is not this bundle's
        files = {
            name: {"sha256": _sha256(out / name), "bytes": (out / name).stat().st_size} for name in names
        }
        # The decision rule is part of what a bundle is (two rules on the same files decide differently).
        rule = [] if self.decision_rule == DEFAULT_RULE else [self.manifest.get("decision")]
        identity = hashlib.sha256(
            json.dumps([self.config, self.backbone_id, files, *rule], sort_keys=True).encode()
        ).hexdigest()
        self.bundle_id = f"{self.config}-{identity[:12]}"
        manifest = dict(self.manifest)
        manifest.update(
            {
                "format": BUNDLE_FORMAT,
                "format_version": BUNDLE_FORMAT_VERSION,
                "bundle_id": self.bundle_id,
                "config": self.config,
                "backbone_id": self.backbone_id,
                "vision_dim": self.vision_dim,
                "text_dim": self.text_dim,
                "detector_names": list(DETECTOR_NAMES),
                "score_vector_names": list(self.score_vector_names),
                "think_score_vector_names": list(self.think_score_vector_names),
                "router": {
                    "architecture": self.router.architecture,
                    "input_names": list(self.router.input_names),
                },
                "think_router": None
                if self.think_router is None
                else {
                    "architecture": self.think_router.architecture,
                    "input_names": list(self.think_router.input_names),
                },
                "tensor_shapes": {key: list(v.shape) for key, v in self._detector_arrays().items()},
                "files": files,
                "normalisation": self.detectors.normalisation,
            }
        )
        manifest.pop("monitor", None)
        if self.monitor is not None:
            # Calibration adds where the monitor's rows came from; the monitor's own entry says what it holds.
            manifest["monitor"] = {
                **dict(self.manifest.get("monitor") or {}),
                **self.monitor.manifest_entry(),
            }
        if self.baseline is not None:
            manifest["baseline"] = {
                **dict(manifest.get("baseline") or {}),
                "name": self.config,
                "input": BASELINE_INPUTS[self.config],
                "estimator": type(self.baseline).__name__,
                "params": self.baseline.get_params(),
            }
        manifest.setdefault("created_at", _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
        manifest.setdefault("library_versions", library_versions())
        (out / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        self.manifest = manifest
        logger.info("saved bundle %s to %s", self.bundle_id, out)
        return out

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        backbone_id: str | None = None,
        vision_dim: int | None = None,
        text_dim: int | None = None,
    ) -> CalibrationBundle:
        """Read a bundle directory; BundleError on anything missing, corrupt or not matching the expectations."""
        root = Path(path)
        where = f"bundle {root}"
        if not root.is_dir():
            raise BundleError(f"{where}: not a directory")
        manifest_path = root / MANIFEST
        if not manifest_path.is_file():
            raise BundleError(f"{where}: {MANIFEST} is missing")
        try:
            manifest = json.loads(manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise BundleError(f"{where}: {MANIFEST} is not valid JSON: {exc}") from exc
        if not isinstance(manifest, dict):
            raise BundleError(f"{where}: {MANIFEST} must hold a JSON object")
        if manifest.get("format") != BUNDLE_FORMAT or manifest.get("format_version") != BUNDLE_FORMAT_VERSION:
            raise BundleError(
                f"{where}: {MANIFEST} format is {manifest.get('format')!r} v{manifest.get('format_version')!r}, "
                f"expected {BUNDLE_FORMAT!r} v{BUNDLE_FORMAT_VERSION}"
            )
        for key in ("config", "backbone_id", "vision_dim", "text_dim", "router", "files", "tensor_shapes"):
            if key not in manifest:
                raise BundleError(f"{where}: {MANIFEST} lacks the key {key!r}")
        config = manifest["config"]
        try:
            config = canonical_config(str(config))
        except ValueError as exc:
            raise BundleError(f"{where}: manifest {exc}") from exc
        bundle_dims = {"vision_dim": manifest["vision_dim"], "text_dim": manifest["text_dim"]}
        if backbone_id is not None and manifest["backbone_id"] != backbone_id:
            raise BundleError(
                f"{where}: backbone_id {manifest['backbone_id']!r} does not match the expected {backbone_id!r} "
                "(re-calibrate on embeddings of this backbone)"
            )
        for key, expected in (("vision_dim", vision_dim), ("text_dim", text_dim)):
            if expected is not None and bundle_dims[key] != expected:
                raise BundleError(f"{where}: {key} {bundle_dims[key]} does not match the expected {expected}")
        arrays: dict[str, dict[str, np.ndarray]] = {}
        for name in (DETECTORS_FILE, ROUTER_FILE):
            arrays[name] = _load_checked(where, root, manifest, name)
        detector_arrays = arrays[DETECTORS_FILE]
        expected_detector = {key: tuple(shape) for key, shape in manifest["tensor_shapes"].items()}
        cls._check_detector_shapes(where, detector_arrays, expected_detector, bundle_dims)
        normalisation = manifest.get("normalisation", "standardise")  # bundles before the field: standardised
        if normalisation not in NORMALISATIONS:
            raise BundleError(
                f"{where}: manifest normalisation must be one of {', '.join(NORMALISATIONS)}, got {normalisation!r}"
            )
        detectors = DetectorBank.from_arrays(
            detector_arrays, int(bundle_dims["vision_dim"]), int(bundle_dims["text_dim"]), normalisation
        )
        router = cls._router_from(where, "router", manifest["router"], arrays[ROUTER_FILE])
        think_router = None
        if manifest.get("think_router") is not None:
            think_router = cls._router_from(
                where, "think_router", manifest["think_router"], arrays[ROUTER_FILE]
            )
        baseline = cls._baseline_from(where, config, manifest, detector_arrays, expected_detector, detectors)
        monitor = cls._monitor_from(where, root, manifest)
        pca_dim = detectors.projectors["gmm_fused"].n_components_
        expected_inputs = input_names(
            config, int(bundle_dims["vision_dim"]), int(bundle_dims["text_dim"]), pca_dim
        )
        if router.input_names != expected_inputs:
            raise BundleError(
                f"{where}: router inputs {list(router.input_names)[:6]} do not fit config {config!r}"
            )
        try:
            bundle = cls(
                config=config,
                detectors=detectors,
                router=router,
                think_router=think_router,
                backbone_id=str(manifest["backbone_id"]),
                manifest=manifest,
                baseline=baseline,
                monitor=monitor,
            )
        except ValueError as exc:
            raise BundleError(f"{where}: manifest {exc}") from exc
        logger.info("loaded bundle %s from %s", bundle.bundle_id, root)
        return bundle

    @staticmethod
    def _monitor_from(where: str, root: Path, manifest: dict[str, Any]) -> StepMonitor | None:
        """The run-time monitor when the manifest has one (checksummed like the other files), else None."""
        entry = manifest.get("monitor")
        if entry is None:
            return None
        if not isinstance(entry, dict):
            raise BundleError(f"{where}: manifest monitor must be a JSON object")
        arrays = _load_checked(where, root, manifest, MONITOR_FILE)
        try:
            return StepMonitor.from_arrays(entry, arrays)
        except ValueError as exc:
            raise BundleError(f"{where}: {MONITOR_FILE}: {exc}") from exc

    @staticmethod
    def _check_detector_shapes(
        where: str, arrays: dict[str, np.ndarray], expected: dict[str, tuple[int, ...]], dims: dict[str, Any]
    ) -> None:
        feature_dims = {
            "gmm_vision": int(dims["vision_dim"]),
            "gmm_text": int(dims["text_dim"]),
            "gmm_fused": int(dims["vision_dim"]) + int(dims["text_dim"]),
        }
        required = [
            f"{n}.{p}"
            for n in GMM_NAMES
            for p in ("projection_weight", "projection_bias", "means", "covariances", "weights")
        ]
        required.append("knn_vision.reference")
        for key in required:
            if key not in arrays:
                raise BundleError(f"{where}: {DETECTORS_FILE} lacks the tensor {key!r}")
            if key not in expected:
                raise BundleError(f"{where}: manifest tensor_shapes lacks {key!r}")
            if tuple(arrays[key].shape) != expected[key]:
                raise BundleError(
                    f"{where}: tensor {key!r} has shape {tuple(arrays[key].shape)}, the manifest says {expected[key]}"
                )
            if not np.isfinite(arrays[key]).all():
                raise BundleError(f"{where}: tensor {key!r} contains NaN or Inf")
        # Shapes must also agree with one another and with the declared feature dims.
        for name in GMM_NAMES:
            weight = arrays[f"{name}.projection_weight"]
            d_in, d_out = weight.shape
            if d_in != feature_dims[name]:
                raise BundleError(
                    f"{where}: {name}.projection_weight maps {d_in} features, expected {feature_dims[name]}"
                )
            k = arrays[f"{name}.weights"].shape[0]
            consistent = {
                f"{name}.projection_bias": (d_out,),
                f"{name}.means": (k, d_out),
                f"{name}.covariances": (k, d_out, d_out),
            }
            for key, shape in consistent.items():
                if tuple(arrays[key].shape) != shape:
                    raise BundleError(
                        f"{where}: tensor {key!r} has shape {tuple(arrays[key].shape)}, expected {shape}"
                    )
        vision_pca = arrays["gmm_vision.projection_weight"].shape[1]
        reference = arrays["knn_vision.reference"]
        if reference.ndim != 2 or reference.shape[1] != vision_pca or reference.shape[0] < 1:
            raise BundleError(
                f"{where}: knn_vision.reference has shape {reference.shape}, expected (M, {vision_pca})"
            )

    @staticmethod
    def _baseline_from(
        where: str,
        config: str,
        manifest: dict[str, Any],
        arrays: dict[str, np.ndarray],
        expected: dict[str, tuple[int, ...]],
        detectors: DetectorBank,
    ) -> BaselineDetector | None:
        """A detector baseline's estimator from the ``baseline.`` tensors and the manifest's params (or None)."""
        if config not in DETECTOR_BASELINES:
            return None
        spec = manifest.get("baseline")
        if (
            not isinstance(spec, dict)
            or spec.get("name") != config
            or not isinstance(spec.get("params"), dict)
        ):
            raise BundleError(f"{where}: manifest baseline must name {config!r} and give its params")
        own = {k.removeprefix(BASELINE_PREFIX): v for k, v in arrays.items() if k.startswith(BASELINE_PREFIX)}
        for key, value in own.items():
            if tuple(value.shape) != expected.get(BASELINE_PREFIX + key):
                raise BundleError(
                    f"{where}: tensor {BASELINE_PREFIX + key!r} has shape {tuple(value.shape)}, "
                    f"the manifest says {expected.get(BASELINE_PREFIX + key)}"
                )
        estimator = BASELINE_ESTIMATORS[config]
        if BASELINE_INPUTS[config] == "pca_fused":
            dim = detectors.projectors["gmm_fused"].n_components_
        else:
            dim = detectors.vision_dim + detectors.text_dim
        try:
            unknown = set(spec["params"]) - set(estimator().get_params())
            if unknown:
                raise ValueError(f"unknown params {sorted(unknown)}")
            return estimator.from_arrays(spec["params"], own, dim)
        except (TypeError, ValueError, KeyError) as exc:
            raise BundleError(f"{where}: baseline {config!r}: {exc}") from exc

    @staticmethod
    def _router_from(where: str, prefix: str, spec: Any, arrays: dict[str, np.ndarray]) -> RouterSpec:
        if not isinstance(spec, dict) or "architecture" not in spec or "input_names" not in spec:
            raise BundleError(f"{where}: manifest {prefix} must give architecture and input_names")
        names = tuple(str(n) for n in spec["input_names"])
        try:
            if spec["architecture"] == BINARY_RULE:
                if len(names) != 1:
                    raise ValueError(f"the {BINARY_RULE} rule thresholds one score, got inputs {list(names)}")
                shapes = dict(BINARY_RULE_SHAPES)
            else:
                shapes = expected_shapes(str(spec["architecture"]), len(names))
        except ValueError as exc:
            raise BundleError(f"{where}: manifest {prefix}: {exc}") from exc
        weights: dict[str, np.ndarray] = {}
        for key, shape in shapes.items():
            full = f"{prefix}.{key}"
            if full not in arrays:
                raise BundleError(f"{where}: {ROUTER_FILE} lacks the tensor {full!r}")
            if tuple(arrays[full].shape) != shape:
                raise BundleError(
                    f"{where}: tensor {full!r} has shape {tuple(arrays[full].shape)}, expected {shape}"
                )
            if not np.isfinite(arrays[full]).all():
                raise BundleError(f"{where}: tensor {full!r} contains NaN or Inf")
            weights[key] = arrays[full].astype(np.float32)
        if spec["architecture"] == BINARY_RULE and not float(weights["scale"][0]) > 0:
            raise BundleError(f"{where}: tensor '{prefix}.scale' of the {BINARY_RULE} rule must be positive")
        return RouterSpec(architecture=str(spec["architecture"]), input_names=names, arrays=weights)


def needs_think_router(config: str) -> bool:
    return is_vision_only(config)
