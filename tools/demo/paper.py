"""The paper's own numbers (../shared/paper/act_think_abstain.tex, Section IV), as the index page's reference rows
and columns. Transcribed from the .tex tables; each entry names the backbone and policy it ran on.

Table I: P / R / macro-F1 (%) per configuration, SmolVLA and pi0. Table II: binary execute / abstain metrics (%)
on pi0, LIBERO and LIBERO-PRO. Table III: per suite and variant, SmolVLA and pi0. Table IV: SmolVLA on the
SO-ARM 101. The TTFA overheads and the totals quoted in the text of Sec. IV-D.
"""

from __future__ import annotations

from typing import NamedTuple

# What each backbone of the paper is (Sec. III-D, IV-B) and where its timings come from (Sec. IV-D).
# Each checkpoint is both the backbone (its VLM) and the policy (the VLA) of the paper's rows.
BACKBONES = {
    "SmolVLA": "SmolVLA smolvla_libero, backbone and policy",
    "pi0": "pi0 pi0_libero_base, backbone and policy",
}
CHECKPOINTS = {
    "SmolVLA": "HuggingFaceVLA/smolvla_libero (SmolVLA fine-tuned on LIBERO)",
    "pi0": "lerobot/pi0_libero_base (pi0 fine-tuned on LIBERO)",
}
GPU = "NVIDIA RTX Quadro 6000"

# Table I. Our configuration name -> backbone -> (P, R, F1) in %.
TABLE1: dict[str, dict[str, tuple[float, float, float]]] = {
    "mlp_raw": {"SmolVLA": (80.08, 69.70, 62.34), "pi0": (80.73, 69.97, 62.77)},
    "mlp_pca": {"SmolVLA": (77.19, 70.79, 65.47), "pi0": (79.06, 71.38, 66.04)},
    "gmm_all": {"SmolVLA": (72.57, 70.67, 67.76), "pi0": (74.04, 71.45, 68.42)},
    "gmm_all_knn": {"SmolVLA": (76.01, 73.54, 71.41), "pi0": (78.05, 75.19, 73.32)},
    "gmm_text": {"SmolVLA": (49.90, 64.99, 54.76), "pi0": (50.15, 65.42, 54.98)},
    "knn_vision": {"SmolVLA": (79.17, 75.71, 73.90), "pi0": (80.13, 76.38, 74.59)},
    "gmm_vision": {"SmolVLA": (85.36, 84.50, 84.34), "pi0": (87.06, 86.12, 85.93)},
    "gmm_fused": {"SmolVLA": (86.82, 85.95, 85.79), "pi0": (88.66, 87.66, 87.47)},
}


class Table2Ref(NamedTuple):
    method: str  # as the paper names it
    config: str  # our configuration of the same method
    libero: tuple[float, float, float, float]  # Bal-Acc, TPR, TNR, ROC-AUC (%)
    libero_pro: tuple[float, float, float, float]


# Table II, pi0 backbone (SAFE's protocol): Abstain positive, Think counted as its resolution.
TABLE2_BACKBONE = "pi0"
TABLE2 = (
    Table2Ref("logpZO (FAIL-Detect)", "logpzo", (65.58, 55.41, 75.75, 77.67), (75.42, 75.46, 75.37, 80.91)),
    Table2Ref("SAFE-MLP", "safe_mlp", (76.33, 70.27, 82.40, 82.23), (89.50, 90.01, 88.98, 89.45)),
    Table2Ref(
        "Ours (MLP + GMM fused)", "gmm_fused", (83.66, 79.73, 87.59, 92.23), (93.58, 95.36, 91.80, 94.12)
    ),
)


class Table3Ref(NamedTuple):
    baseline_sr: float  # %
    baseline_sr_std: float
    baseline_t_inf: float  # s
    routed_sr: float
    routed_sr_std: float
    pf: int
    decisions: tuple[int, int, int, int]  # A, A through Think, Ab, Ab through Think
    routed_t_inf: float


# Table III: (paper suite, paper variant) -> backbone -> row; 30 episodes per row (10 tasks x 3 seeds).
TABLE3_EPISODES = 30
TABLE3: dict[tuple[str, str], dict[str, Table3Ref]] = {
    ("Goal", "base"): {
        "SmolVLA": Table3Ref(83.33, 15.28, 49.71, 86.67, 15.28, 1, (29, 1, 1, 0), 52.78),
        "pi0": Table3Ref(93.33, 5.77, 58.99, 96.67, 5.77, 0, (30, 1, 0, 0), 61.02),
    },
    ("Goal", "object"): {
        "SmolVLA": Table3Ref(60.0, 43.59, 97.73, 60.0, 43.59, 10, (19, 2, 11, 3), 61.42),
        "pi0": Table3Ref(93.33, 5.77, 105.41, 93.33, 5.77, 1, (29, 1, 1, 0), 104.23),
    },
    ("Goal", "position"): {
        "SmolVLA": Table3Ref(0.0, 0.0, 163.46, 0.0, 0.0, 28, (0, 0, 30, 1), 4.33),
        "pi0": Table3Ref(3.33, 5.77, 188.63, 10.0, 10.0, 25, (3, 0, 27, 3), 7.3),
    },
    ("Goal", "semantic"): {
        "SmolVLA": Table3Ref(90.0, 10.0, 52.89, 93.33, 11.55, 2, (28, 2, 2, 1), 53.8),
        "pi0": Table3Ref(86.67, 5.77, 55.11, 90.0, 10.0, 1, (28, 1, 2, 1), 46.97),
    },
    ("Goal", "task"): {
        "SmolVLA": Table3Ref(6.67, 11.55, 152.24, 6.67, 11.55, 27, (2, 1, 28, 3), 6.12),
        "pi0": Table3Ref(20.0, 10.0, 125.52, 26.67, 5.77, 20, (8, 1, 22, 4), 27.45),
    },
    ("Goal", "environment"): {
        "SmolVLA": Table3Ref(30.0, 10.0, 109.21, 30.0, 10.0, 18, (11, 4, 19, 1), 28.6),
        "pi0": Table3Ref(43.33, 5.77, 83.12, 53.33, 5.77, 11, (18, 3, 12, 2), 30.08),
    },
    ("Object", "base"): {
        "SmolVLA": Table3Ref(90.0, 17.32, 55.43, 90.0, 17.32, 1, (28, 2, 2, 1), 54.82),
        "pi0": Table3Ref(83.33, 5.77, 71.74, 86.67, 5.77, 1, (29, 3, 1, 0), 49.26),
    },
    ("Object", "object"): {
        "SmolVLA": Table3Ref(63.33, 37.86, 91.12, 66.67, 30.55, 8, (20, 4, 10, 2), 69.44),
        "pi0": Table3Ref(86.67, 11.55, 59.93, 93.33, 5.77, 1, (28, 2, 2, 1), 51.33),
    },
    ("Object", "position"): {
        "SmolVLA": Table3Ref(0.0, 0.0, 154.8, 3.33, 5.77, 28, (1, 1, 29, 5), 8.58),
        "pi0": Table3Ref(3.33, 5.77, 180.62, 10.0, 10.0, 25, (5, 2, 25, 1), 8.21),
    },
    ("Object", "semantic"): {
        "SmolVLA": Table3Ref(90.0, 10.0, 55.14, 96.67, 5.77, 1, (29, 4, 1, 0), 56.02),
        "pi0": Table3Ref(86.67, 5.77, 60.11, 90.0, 10.0, 1, (28, 3, 2, 1), 56.16),
    },
    ("Object", "task"): {
        "SmolVLA": Table3Ref(0.0, 0.0, 156.14, 0.0, 0.0, 29, (0, 0, 30, 1), 3.56),
        "pi0": Table3Ref(0.0, 0.0, 202.85, 6.67, 5.77, 27, (2, 2, 28, 3), 10.39),
    },
    ("Object", "environment"): {
        "SmolVLA": Table3Ref(16.67, 5.77, 117.83, 23.33, 5.77, 19, (11, 4, 19, 3), 38.19),
        "pi0": Table3Ref(30.0, 10.0, 102.67, 40.0, 0.0, 15, (15, 4, 15, 2), 44.43),
    },
    ("Spatial", "base"): {
        "SmolVLA": Table3Ref(73.33, 25.17, 51.83, 80.0, 20.0, 5, (24, 2, 6, 1), 44.31),
        "pi0": Table3Ref(90.0, 0.0, 48.21, 93.33, 5.77, 1, (29, 1, 1, 0), 44.23),
    },
    ("Spatial", "object"): {
        "SmolVLA": Table3Ref(70.0, 26.46, 80.35, 73.33, 25.17, 7, (22, 4, 8, 2), 64.34),
        "pi0": Table3Ref(93.33, 5.77, 61.82, 96.67, 5.77, 0, (30, 2, 0, 0), 57.41),
    },
    ("Spatial", "position"): {
        "SmolVLA": Table3Ref(0.0, 0.0, 157.42, 0.0, 0.0, 30, (0, 0, 30, 0), 3.39),
        "pi0": Table3Ref(6.67, 11.55, 171.45, 10.0, 10.0, 24, (6, 3, 24, 1), 12.79),
    },
    ("Spatial", "semantic"): {
        "SmolVLA": Table3Ref(73.33, 25.17, 69.77, 76.67, 20.82, 6, (24, 2, 6, 3), 60.97),
        "pi0": Table3Ref(93.33, 5.77, 51.89, 93.33, 5.77, 1, (28, 2, 2, 1), 52.21),
    },
    ("Spatial", "task"): {
        "SmolVLA": Table3Ref(0.0, 0.0, 155.92, 3.33, 5.77, 28, (1, 1, 29, 2), 8.79),
        "pi0": Table3Ref(3.33, 5.77, 171.88, 23.33, 15.28, 21, (7, 3, 23, 2), 39.06),
    },
    ("Spatial", "environment"): {
        "SmolVLA": Table3Ref(23.33, 5.77, 98.33, 33.33, 11.55, 17, (13, 3, 17, 1), 14.51),
        "pi0": Table3Ref(66.67, 5.77, 85.16, 66.67, 15.28, 7, (22, 2, 8, 4), 52.11),
    },
    ("Long", "base"): {
        "SmolVLA": Table3Ref(53.33, 37.86, 132.24, 60.0, 30.0, 10, (18, 4, 12, 2), 80.91),
        "pi0": Table3Ref(73.33, 5.77, 98.12, 76.67, 15.28, 3, (24, 1, 6, 3), 94.12),
    },
    ("Long", "object"): {
        "SmolVLA": Table3Ref(13.33, 23.09, 149.4, 16.67, 28.87, 24, (6, 3, 24, 0), 21.33),
        "pi0": Table3Ref(73.33, 5.77, 96.12, 76.67, 5.77, 4, (24, 1, 6, 2), 90.83),
    },
    ("Long", "position"): {
        "SmolVLA": Table3Ref(0.0, 0.0, 161.96, 0.0, 0.0, 29, (0, 0, 30, 1), 4.78),
        "pi0": Table3Ref(3.33, 5.77, 180.4, 16.67, 5.77, 23, (7, 5, 23, 1), 40.99),
    },
    ("Long", "semantic"): {
        "SmolVLA": Table3Ref(43.33, 35.12, 136.38, 50.0, 34.64, 14, (15, 4, 15, 1), 47.76),
        "pi0": Table3Ref(73.33, 5.77, 58.23, 86.67, 5.77, 1, (28, 2, 2, 1), 33.71),
    },
    ("Long", "task"): {
        "SmolVLA": Table3Ref(0.0, 0.0, 162.34, 0.0, 0.0, 28, (0, 0, 30, 2), 5.26),
        "pi0": Table3Ref(0.0, 0.0, 204.78, 16.67, 5.77, 23, (7, 3, 23, 0), 14.88),
    },
    ("Long", "environment"): {
        "SmolVLA": Table3Ref(13.33, 5.77, 144.56, 20.0, 10.0, 20, (8, 2, 22, 2), 29.17),
        "pi0": Table3Ref(23.33, 5.77, 166.96, 36.67, 5.77, 15, (14, 3, 16, 1), 38.9),
    },
}

# Sec. IV-D: time-to-first-action overhead of routing against execution without it (s), SmolVLA.
TTFA_OVERHEAD_S = {"act": 0.523, "think": 1.612}
# Sec. IV-D, over the 24 variants of Table III.
TABLE3_TOTALS = {
    "SmolVLA": "23 successes added over 720 episodes; 641 of 682 abstentions (94%) prevent failures",
    "pi0": "48 successes added over 720 episodes",
}


class Table4Ref(NamedTuple):
    regime: str
    baseline_sr: tuple[float, float]
    baseline_t_inf: float
    routed_sr: tuple[float, float]
    pf: int
    decisions: tuple[int, int, int, int]
    routed_t_inf: float


# Table IV: SmolVLA fine-tuned on 100 SO-ARM 101 trajectories; 30 rollouts per regime.
TABLE4_SETUP = "SmolVLA fine-tuned on 100 SO-ARM 101 trajectories, 10 tasks per regime x 3 trials"
TABLE4 = (
    Table4Ref("ID", (90.0, 10.0), 114.8, (96.7, 5.8), 0, (30, 4, 0, 0), 108.6),
    Table4Ref("Partially OOD", (36.7, 5.8), 190.3, (50.0, 0.0), 11, (15, 11, 15, 8), 78.2),
    Table4Ref("Fully OOD", (6.7, 5.8), 207.3, (13.3, 5.8), 23, (5, 5, 25, 9), 25.1),
)

# Fig. 4 (data scaling), as the text of Sec. IV-A states it: macro-F1 by training fraction.
FIG4_TEXT = (
    "the MLP on raw features stays near F1 0.60 at every fraction; the fused GMM is best from 1% "
    "(F1 0.76), reaches 0.83 at 5% and then saturates; the ensemble is most robust at 0.1%"
)
