"""What a run is: its configuration (:class:`RunConfig`), the episodes it plans (:func:`plan_episodes`), and
the check of what the services expect against it (:func:`preflight`)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from att_wire.frames import FrameEncoding
from att_wire.options import comma_list
from clients.connection import Connection
from clients.pipelining import check_pipelining, check_rtc
from clients.sim.libero_env import ACTION_DIM, CAMERAS, STATE_DIM, list_tasks
from clients.sim.records import MODES, EpisodeSpec, RunnerError, describe_error

logger = logging.getLogger(__name__)


def _csv(value: str | Sequence[str]) -> tuple[str, ...]:
    items = value.split(",") if isinstance(value, str) else list(value)
    return tuple(s.strip() for s in items if s.strip())


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise ValueError(f"must be >= 1, got {value}")
    return value


def _perturbation(text: str) -> str:
    """--perturb, checked when parsed (the object names are checked against each task's scene)."""
    from clients.sim.libero_env import LiberoEnvError, parse_perturbations

    try:
        return ";".join(p.spec for p in parse_perturbations(text))
    except LiberoEnvError as exc:
        raise ValueError(str(exc)) from None


def _tasks(text: str) -> tuple[int, ...] | None:
    return comma_list(int)["parse"](text) or None


# The command line's own word for what the run derives itself (att sim: the cache in --report, --collect PATH).
_DERIVED = {"option": False}


@dataclass
class RunConfig:
    """One `att sim` run: the plan, the services, the env and the control loop (its fields are the options)."""

    suites: tuple[str, ...] = field(
        default=("libero_object",),
        metadata={
            "help": "LIBERO suites, comma-separated, e.g. libero_object,libero_goal",
            "required": True,
            "aliases": ("suite",),
            **comma_list(),
        },
    )
    variants: tuple[str, ...] = field(
        default=("base",),
        metadata={"help": "LIBERO-PRO variants, comma-separated: base,lan,object,swap,task", **comma_list()},
    )
    episodes: int = field(
        default=1, metadata={"help": "episodes (init states) per task and seed", "parse": _positive}
    )
    seeds: int = field(
        default=1,
        metadata={"help": "number of seeds S (seeds 0..S-1); init states shift by seed", "parse": _positive},
    )
    tasks: tuple[int, ...] | None = field(
        default=None,
        metadata={
            "help": "task ids, comma-separated",
            "parse": _tasks,
            "format": comma_list(int)["format"],
            "default_text": "every task of the suite",
        },
    )
    modes: tuple[str, ...] = field(
        default=("routed",),
        metadata={"help": "baseline | routed | baseline,routed", "flag": "mode", **comma_list()},
    )
    gateway: str = field(
        default="127.0.0.1:50051",
        metadata={"help": "gateway HOST:PORT (routed)", "default_text": "the stack's, else 127.0.0.1:50051"},
    )
    policy: str = field(
        default="127.0.0.1:50055",
        metadata={
            "help": "policy service HOST:PORT (baseline)",
            "default_text": "the stack's, else 127.0.0.1:50055",
        },
    )
    embedding: str = field(
        default="127.0.0.1:50052",
        metadata={
            "help": "embedding service HOST:PORT (--collect)",
            "default_text": "the stack's, else 127.0.0.1:50052",
        },
    )
    workers: int = field(default=1, metadata={"help": "parallel env processes; 0 runs in this process"})
    image_size: int = field(
        default=256,
        metadata={
            "help": "camera height = width in pixels",
            "default_text": "what the services expect, else 256",
        },
    )
    max_steps: int | None = field(
        default=None,
        metadata={"help": "cap on env steps below the suite limit", "default_text": "the suite limit"},
    )
    settle_steps: int = field(default=10, metadata={"help": "no-op steps after loading the init state"})
    actions_per_chunk: int | None = field(
        default=None,
        metadata={
            "help": "actions executed of each chunk before the next is asked (the gateway's --actions-per-chunk)",
            "default_text": "the whole chunk",
        },
    )
    timeout_s: float = field(
        default=60.0,
        metadata={"help": "deadline of each policy / gateway call, seconds", "aliases": ("timeout",)},
    )
    frames: FrameEncoding = field(
        default_factory=FrameEncoding,
        metadata={
            "help": "how camera frames travel, to the gateway and (--collect) to Embed",
            "flatten": True,
        },
    )
    cache_path: str = field(
        default="sim_cache/episodes.jsonl", metadata={"help": "resumable JSONL cache", **_DERIVED}
    )
    perturb: str = field(
        default="",
        metadata={
            "help": "change the scene mid-episode through the simulator's state: move:NAME:DX,DY@STEP or "
            "remove:NAME@STEP, several separated by ';' (e.g. move:akita_black_bowl_1:0.1,0.0@60); use a fresh "
            "--report directory (its cache does not tell perturbed episodes apart)",
            "parse": _perturbation,
            "default_text": None,
        },
    )
    collect: bool = field(
        default=False, metadata={"help": "store first-timestep embeddings per episode", **_DERIVED}
    )
    think_offline: bool = field(
        default=False,
        metadata={
            "help": "with --collect: Think (Embedding.Think, the Fig. 2 prompt) on each episode's first frame "
            "before it runs; its enriched instruction's embedding is D's z_text_think where the answer parses (the "
            "CoT-augmented fused reference set)"
        },
    )
    retry_errored: bool = field(default=False, metadata={"help": "rerun episodes the cache holds as errored"})
    progress: bool = field(default=True, metadata={"help": "tqdm progress bars"})
    render_every_step: bool = field(
        default=False,
        metadata={"help": "render the cameras on every env step, not only for the frames sent to a service"},
    )
    video_dir: str | None = field(
        default=None,
        metadata={
            "help": "write mp4 clips of the first episode (seed 0, first init state) of each task and mode",
            "default_text": None,
        },
    )
    sync: bool = field(
        default=True,
        metadata={
            "help": "routed: ask for the next chunk in the background at --chunk-threshold and go on executing "
            "(--no-pipelined: ask when the current one is used up, and wait)",
            "flag": "pipelined",
            "invert": True,
            "negative_aliases": ("sync",),
        },
    )
    chunk_threshold: float = field(
        default=0.5,
        metadata={
            "help": "pipelined: ask when the queue falls to this fraction of a chunk (lerobot's "
            "chunk_size_threshold)"
        },
    )
    aggregate: str = field(
        default="latest",
        metadata={
            "help": "pipelined: how the overlap of a new chunk with the queue is merged (lerobot's aggregate "
            "functions)",
            "choices": ("latest", "average", "weighted"),
        },
    )
    rtc: bool = field(
        default=False,
        metadata={
            "help": "pipelined: real-time chunking, each chunk conditioned on the actions committed before it "
            "(lerobot's RTC; needs --pipelined, and is refused by a policy whose backbone has none)"
        },
    )
    control_fps: float = field(
        default=0.0,
        metadata={
            "help": "pace the routed control loop at this rate, holding on ticks with no action ready (as a "
            "robot would); 0 = unpaced (a dry queue waits for its chunk)"
        },
    )
    # The connection of every client of the run (clients.connection.Connection: the command's --tls-* / --token).
    tls_ca: str | None = field(
        default=None, metadata={"help": "CA certificate (PEM): speak TLS to the services", **_DERIVED}
    )
    tls_cert: str | None = field(
        default=None, metadata={"help": "client certificate (PEM) for mutual TLS", **_DERIVED}
    )
    tls_key: str | None = field(
        default=None, metadata={"help": "the client certificate's key (PEM)", **_DERIVED}
    )
    token: str | None = field(
        default=None,
        repr=False,
        metadata={
            "help": "bearer token for the services; never written to the report, the cache or a log",
            **_DERIVED,
        },
    )

    def __post_init__(self) -> None:
        if isinstance(self.frames, dict):  # to_dict's form, in the worker processes
            self.frames = FrameEncoding(**self.frames)
        self.suites = _csv(self.suites)
        self.variants = _csv(self.variants)
        self.modes = _csv(self.modes)
        if not self.suites:
            raise RunnerError("suites: at least one suite is required")
        if not self.variants:
            raise RunnerError("variants: at least one variant is required")
        bad = [m for m in self.modes if m not in MODES]
        if bad or not self.modes:
            raise RunnerError(f"modes: {bad or 'none'} not in {', '.join(MODES)}")
        for name in ("episodes", "seeds"):
            if int(getattr(self, name)) < 1:
                raise RunnerError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if self.workers < 0:
            raise RunnerError(f"workers: must be >= 0, got {self.workers}")
        if not 16 <= self.image_size <= 1024:
            raise RunnerError(f"image_size: {self.image_size} outside [16, 1024]")
        if self.max_steps is not None and self.max_steps < 1:
            raise RunnerError(f"max_steps: must be >= 1, got {self.max_steps}")
        if self.actions_per_chunk is not None and self.actions_per_chunk < 1:
            raise RunnerError(f"actions_per_chunk: must be >= 1, got {self.actions_per_chunk}")
        if self.settle_steps < 0:
            raise RunnerError(f"settle_steps: must be >= 0, got {self.settle_steps}")
        if self.timeout_s <= 0:
            raise RunnerError(f"timeout_s: must be > 0, got {self.timeout_s}")
        try:
            self.connection  # noqa: B018 - validates the TLS files and the token
        except ValueError as exc:
            raise RunnerError(str(exc)) from None
        try:
            check_pipelining(self.chunk_threshold, self.aggregate)
            check_rtc(self.rtc, self.sync, self.aggregate)
        except ValueError as exc:
            raise RunnerError(str(exc)) from None
        if self.control_fps < 0:
            raise RunnerError(f"control_fps: must be >= 0, got {self.control_fps}")
        if self.think_offline and not self.collect:
            raise RunnerError(
                "think_offline: needs collect (z_text_think is stored with the collected embeddings)"
            )
        if self.tasks is not None:
            self.tasks = tuple(int(t) for t in self.tasks)
            if any(t < 0 for t in self.tasks):
                raise RunnerError(f"tasks: ids must be >= 0, got {self.tasks}")

    @property
    def embedding_dir(self) -> Path:
        return Path(self.cache_path).parent / "embeddings"

    @property
    def connection(self) -> Connection:
        """The TLS files and token every client of the run uses."""
        return Connection(self.tls_ca, self.tls_cert, self.tls_key, self.token)

    def to_dict(self) -> dict[str, Any]:
        """Everything but the token (this goes into the report and to the worker processes' arguments)."""
        data = asdict(self)
        del data["token"]
        return data


def plan_episodes(
    config: RunConfig,
    n_tasks: Callable[[str, str], int] | None = None,
    n_init_states: Callable[[str, str, int], int] | None = None,
) -> list[EpisodeSpec]:
    """Every episode of the run, grouped by task so that a worker reuses its env.

    Seed s runs init states (s * episodes + e) mod n_init for e < episodes: seeds differ in their scenes.
    """
    if n_tasks is None or n_init_states is None:
        cache: dict[tuple[str, str], list[Any]] = {}

        def _tasks(suite: str, variant: str) -> list[Any]:
            if (suite, variant) not in cache:
                cache[(suite, variant)] = list_tasks(suite, variant)
            return cache[(suite, variant)]

        n_tasks = n_tasks or (lambda s, v: len(_tasks(s, v)))
        n_init_states = n_init_states or (lambda s, v, t: _tasks(s, v)[t].n_init_states)
    specs: list[EpisodeSpec] = []
    for suite in config.suites:
        for variant in config.variants:
            total = n_tasks(suite, variant)
            task_ids = config.tasks if config.tasks is not None else tuple(range(total))
            for t in task_ids:
                if t >= total:
                    raise RunnerError(f"tasks: task {t} out of range [0, {total}) for {suite}/{variant}")
                n_init = n_init_states(suite, variant, t)
                for seed in range(config.seeds):
                    for e in range(config.episodes):
                        init = (seed * config.episodes + e) % n_init
                        for mode in config.modes:
                            specs.append(EpisodeSpec(suite, variant, t, init, seed, mode))
    return specs


def preflight(
    config: RunConfig, cameras: Sequence[str] = tuple(CAMERAS), check_image_size: bool = True
) -> dict[str, Any]:
    """What the services expect (BackboneInfo of the gateway for routed runs, of the policy for baseline ones),
    checked against the run: image size, cameras, state and action sizes. RunnerError names the mismatch.

    A service that cannot answer (down, or without GetBackboneInfo) is only logged: its episodes will be
    marked errored and the run goes on.
    """
    from att_wire.client import GatewayClient, PolicyClient

    infos: dict[str, Any] = {}
    for mode, target, cls in (
        ("routed", config.gateway, GatewayClient),
        ("baseline", config.policy, PolicyClient),
    ):
        if mode not in config.modes:
            continue
        client = cls(target, timeout_s=min(config.timeout_s, 10.0), **config.connection.security)
        try:
            info = client.backbone_info()
        except Exception as exc:
            logger.warning(
                "%s at %s: GetBackboneInfo failed (%s); not checked", mode, target, describe_error(exc)
            )
            continue
        finally:
            client.close()
        infos[mode] = info
        h, w = int(info.get("image_height", 0)), int(info.get("image_width", 0))
        if check_image_size and (h or w) and (h, w) != (config.image_size, config.image_size):
            raise RunnerError(
                f"image_size: the {mode} service at {target} expects {h}x{w} camera frames, the run renders "
                f"{config.image_size}x{config.image_size}"
            )
        want = tuple(info.get("cameras", ()) or ())
        if want and set(want) != set(cameras):
            raise RunnerError(
                f"cameras: the {mode} service expects {sorted(want)}, LIBERO gives {sorted(cameras)}"
            )
        for key, ours in (("state_dim", STATE_DIM), ("action_dim", ACTION_DIM)):
            theirs = int(info.get(key, 0) or 0)
            if theirs and theirs != ours:
                raise RunnerError(f"{key}: the {mode} service expects {theirs}, LIBERO has {ours}")
    return infos
