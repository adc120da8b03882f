"""The Think trace: how the one Think of an episode went (paper Sec. III-C). The router fills it as Think runs;
the gateway reads it (the enriched instruction for the policy, z_text_think for the episode store)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from detector.constants import Decision


@dataclass
class ThinkTrace:
    """``ran`` is False when the episode did not Think; the vectors are float32, 1-D."""

    ran: bool = False
    parsed: bool = False
    raw_text: str = ""
    enriched_instruction: str = ""
    parse_error: str = ""
    score_vector_before: np.ndarray | None = None
    score_vector_after: np.ndarray | None = None
    score_vector_after_names: tuple[str, ...] = ()
    probabilities_before: np.ndarray | None = None
    probabilities_after: np.ndarray | None = None
    decision_after: Decision | None = None
    z_text_think: np.ndarray | None = None  # float32 (1, Dt): the enriched instruction's text embedding
