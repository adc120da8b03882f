"""Think resolution (paper Sec. III-C): re-score the Think-enriched instruction once and Act only on an Act."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from detector.constants import Decision

if TYPE_CHECKING:  # resolving calls the bundle's methods: only its type is imported
    from detector.bundle import CalibrationBundle


@dataclass(frozen=True)
class ThinkResolution:
    """Outcome of the post-Think check: ``decision`` is ACT or ABSTAIN, never THINK."""

    decision: Decision
    probabilities: npt.NDArray[np.float32]  # (3,) Act, Think, Abstain of the MLP's re-classification
    score_vector: npt.NDArray[np.float32]  # (k_think,) the re-scored input


def resolve_decisions(reclassified: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """ACT where the re-classification is ACT; a second THINK or an ABSTAIN both resolve to ABSTAIN."""
    top = np.asarray(reclassified)
    return np.where(top == int(Decision.ACT), int(Decision.ACT), int(Decision.ABSTAIN)).astype(np.int64)


def resolve_think(
    bundle: CalibrationBundle, z_vis: npt.ArrayLike, z_text_think: npt.ArrayLike
) -> ThinkResolution:
    """Pure function for one episode: z_vis (Dv,) or (1, Dv), z_text_think (Dt,) or (1, Dt).

    Rebuilds the fused vector with the enriched text, re-scores it (fused GMM for vision-only configurations),
    re-classifies with the bundle's decision rule (the MLP's argmax, or the conformal thresholds), and resolves
    to ACT only if the re-classification is ACT.
    """
    for name, value in (("z_vis", z_vis), ("z_text_think", z_text_think)):
        shape = np.shape(value)
        if len(shape) == 2 and shape[0] != 1:
            raise ValueError(f"{name}: resolve_think handles one episode, got {shape[0]} rows")
    think_vector = bundle.think_score_vector(z_vis, z_text_think)
    probabilities = bundle.classify_think(think_vector)
    decision = Decision(int(resolve_decisions(bundle.decide_think(think_vector, probabilities))[0]))
    return ThinkResolution(decision=decision, probabilities=probabilities[0], score_vector=think_vector[0])
