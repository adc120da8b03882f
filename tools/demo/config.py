"""What `att demo` runs: DemoConfig, whose fields are the command's options (att_wire.options)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from att_wire.frames import FrameEncoding
from att_wire.options import comma_list, to_argv

# Steps an episode may run past the longest demonstration (max_steps=-1): objects settle, then nothing moves.
HOLD_MARGIN_STEPS = 30
DEFAULT_MAX_STEPS = 0


def csv_items(value: str | Sequence[str]) -> tuple[str, ...]:
    items = value.split(",") if isinstance(value, str) else list(value)
    return tuple(s.strip() for s in items if s.strip())


_LIST = comma_list()


def default_out() -> Path:
    from services.common.config import cache_dir

    return cache_dir() / "demo"


@dataclass
class DemoConfig:
    """What the demo runs. Lists are comma-separated on the command line."""

    suites: tuple[str, ...] = field(
        default=("libero_object",),
        metadata={
            "help": "seen suites: demonstrations recorded, base + LIBERO-PRO variants evaluated",
            **_LIST,
        },
    )
    tasks_per_suite: int = field(
        default=3, metadata={"help": "first N tasks of every seen suite: demonstrated and evaluated"}
    )
    unseen_tasks: int = field(
        default=4,
        metadata={"help": "the next K tasks of every seen suite go into D without demonstrations (failures)"},
    )
    unseen_suites: tuple[str, ...] = field(
        default=(),
        metadata={
            "help": "whole suites without demonstrations whose first N+K base tasks also go into D",
            "default_text": "none",
            **_LIST,
        },
    )
    init_states: int = field(default=2, metadata={"help": "episodes (initial states) per task and seed"})
    seeds: int = field(default=3, metadata={"help": "seeds S; seed s visits init states s*N .. s*N+N-1"})
    variants: tuple[str, ...] = field(
        default=("base", "swap"),
        metadata={"help": "evaluated variants: base and LIBERO-PRO lan, object, swap, task", **_LIST},
    )
    workers: int = field(default=2, metadata={"help": "parallel environment processes of att sim"})
    image_size: int = field(default=0, metadata={"help": "camera pixels (square); 0: the backbone's size"})
    max_steps: int = field(
        default=DEFAULT_MAX_STEPS,
        metadata={
            "help": "cap on env steps per episode; 0: the suite limit (LIBERO's protocol; some expert "
            "demonstrations of libero_object take 250 steps, so a lower cap fails seen scenes); -1: the longest "
            f"demonstration + {HOLD_MARGIN_STEPS} (past its demonstration the retrieval policy holds still)"
        },
    )
    frames: FrameEncoding = field(
        default_factory=FrameEncoding,
        metadata={
            "help": "how att sim sends camera frames (collection and routed runs alike)",
            "flatten": True,
        },
    )
    detector_config: str = field(default="gmm_fused", metadata={"help": "att calibrate --config"})
    calibration_seed: int = field(default=0, metadata={"help": "att calibrate --seed"})
    decision: str = field(
        default="auto",
        metadata={
            "help": "att calibrate --decision: mlp (the paper's argmax), conformal, or auto (the rule D's "
            "validation split prefers; the bundle's manifest says why)"
        },
    )
    alpha: float = field(
        # The default size's D holds 5 held-out successes in its MLP split: 0.1 would need 9 (att calibrate's
        # default), so the demo could not compare the two rules at all.
        default=0.2,
        metadata={
            "help": "att calibrate --alpha: the conformal rule's false-abstain rate (needs at least 1/alpha - 1 "
            "held-out successes; a small D needs a large alpha)"
        },
    )
    compare_rules: bool = field(
        default=True,
        metadata={
            "help": "also run Table III's routed episodes with the bundle's other decision rule (sim/<rule>/), "
            "when it has one"
        },
    )
    baselines: tuple[str, ...] = field(
        default=("logpzo", "safe_mlp"),
        metadata={
            "help": "Table II baselines calibrated on D's split and evaluated on both test sets beside ours "
            "(evaluate/NAME/); 'none': no baselines",
            **comma_list(none="none"),
        },
    )
    monitor: bool = field(
        default=True,
        metadata={
            "help": "the run-time monitor: fit it into bundle-monitor/ (att calibrate --monitor), compare "
            "start-only routing, monitor-only and both on LIBERO, LIBERO-PRO and the perturbed episodes "
            "(monitor/), and run the routed episodes through the gateway's monitor (sim_monitor/)"
        },
    )
    monitor_alpha: float = field(
        # The band calibrates on half of the MLP split's successes (the other half fits its shape): the default
        # size's 5 give 2, and 2 calibration successes allow alpha >= 1/3 only.
        default=0.34,
        metadata={
            "help": "att calibrate --monitor-alpha: the monitor's false-alarm rate on successes (its band "
            "calibrates on half of the held-out successes: at least 1/alpha - 1 of them)"
        },
    )
    perturb: str = field(
        default="move:basket_1:0.0,0.2@60",
        metadata={
            "help": "the scene change of the perturbed test set (att sim --perturb, on the evaluated base tasks; "
            "it must name an object of each of their scenes): what a first-frame decision cannot see; "
            "'none': no perturbed set"
        },
    )
    ablate_seeds: int = field(default=3, metadata={"help": "att ablate --seeds"})
    ablate_fractions: tuple[float, ...] = field(
        default=(0.25, 0.5, 0.75),
        metadata={
            "help": "att ablate --fractions (of D; D is small here, the paper's 0.1%% would be 0 rows)",
            **comma_list(float),
        },
    )
    timeout_s: float = field(
        default=120.0,
        metadata={"help": "deadline of each policy / gateway call, seconds (att sim --timeout-s)"},
    )
    out: str = field(default="", metadata={"help": "output folder", "default_text": "$ATT_CACHE_DIR/demo"})

    def __post_init__(self) -> None:
        from clients.sim.libero_env import SUITES, VARIANTS

        self.suites = csv_items(self.suites)
        self.unseen_suites = csv_items(self.unseen_suites)
        self.variants = csv_items(self.variants)
        self.ablate_fractions = tuple(float(f) for f in self.ablate_fractions)
        self.baselines = tuple(b for b in csv_items(self.baselines) if b != "none")
        if not self.suites:
            raise ValueError("suites: at least one seen suite is required")
        for name in ("suites", "unseen_suites"):
            bad = [s for s in getattr(self, name) if s not in SUITES]
            if bad:
                raise ValueError(f"{name}: unknown suite(s) {bad}; expected some of {', '.join(SUITES)}")
        overlap = set(self.suites) & set(self.unseen_suites)
        if overlap:
            raise ValueError(
                f"unseen_suites: {sorted(overlap)} also seen; a suite is either demonstrated or not"
            )
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad or not self.variants:
            raise ValueError(f"variants: {bad or 'none'}; expected some of {', '.join(VARIANTS)}")
        if self.unseen_tasks < 0:
            raise ValueError(f"unseen_tasks: must be >= 0, got {self.unseen_tasks}")
        for name in ("tasks_per_suite", "init_states", "seeds", "ablate_seeds"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.workers < 0:
            raise ValueError(f"workers: must be >= 0, got {self.workers}")
        if self.image_size != 0 and not 16 <= self.image_size <= 512:
            raise ValueError(f"image_size: {self.image_size} outside [16, 512] (0: the backbone's)")
        if self.max_steps < -1:
            raise ValueError(f"max_steps: must be >= -1 (-1: auto, 0: suite limit), got {self.max_steps}")
        if not self.ablate_fractions or any(not 0.0 < f <= 1.0 for f in self.ablate_fractions):
            raise ValueError(f"ablate_fractions: each in (0, 1], got {self.ablate_fractions}")
        from detector.constants import DECISION_CHOICES, DETECTOR_BASELINES

        if self.decision not in DECISION_CHOICES:
            raise ValueError(f"decision: one of {', '.join(DECISION_CHOICES)}, got {self.decision!r}")
        bad = [b for b in self.baselines if b not in DETECTOR_BASELINES]
        if bad or len(set(self.baselines)) != len(self.baselines):
            raise ValueError(
                f"baselines: some of {', '.join(DETECTOR_BASELINES)} (or 'none'), each once; got {self.baselines}"
            )
        for name in ("alpha", "monitor_alpha"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ValueError(f"{name}: must be in (0, 1), got {getattr(self, name)}")
        if self.perturb.strip().lower() in ("", "none"):
            self.perturb = ""
        else:
            from clients.sim.libero_env import LiberoEnvError, parse_perturbations

            try:
                self.perturb = ";".join(p.spec for p in parse_perturbations(self.perturb))
            except LiberoEnvError as exc:
                raise ValueError(str(exc)) from None
        if self.timeout_s <= 0:
            raise ValueError(f"timeout_s: must be > 0, got {self.timeout_s}")

    @property
    def out_path(self) -> Path:
        return Path(self.out) if self.out else default_out()

    @property
    def task_ids(self) -> str:
        return ",".join(str(t) for t in range(self.tasks_per_suite))

    @property
    def collect_task_ids(self) -> str:
        return ",".join(str(t) for t in range(self.tasks_per_suite + self.unseen_tasks))

    @property
    def demo_init_states(self) -> str:
        """Every init state the simulation visits (att sim: seed s runs s*N .. s*N+N-1)."""
        return ",".join(str(i) for i in range(self.init_states * self.seeds))

    def argv(self) -> list[str]:
        """The `att demo` options that rerun this configuration (the output folder resolved)."""
        return to_argv(dataclasses.replace(self, out=str(self.out_path)))
