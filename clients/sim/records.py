"""Episodes by name and by outcome, and the resumable cache of outcomes.

:class:`EpisodeSpec` names one episode (suite, variant, task, init state, seed, mode); :class:`EpisodeRecord` is
how it ended, one JSON line in the cache (:func:`append_cache`, :func:`read_cache`).

Time accounting (per episode, wall clock, ``time.perf_counter``):

- ``inference_s``: from the first request of the episode (Reset / StartEpisode) to its end, env steps
  included: the paper's T_inf. An Abstain ends the episode right after StartEpisode.
- ``ttfa_s``: from that first request until the first action is in hand (None when no action came).
- ``policy_s``: time inside policy / gateway calls only.
- ``saved_steps``: on Abstain, the suite's step limit (nothing was executed). The report turns it into time
  saved against the baseline run of the same episode when both were run.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

MODES = ("baseline", "routed")
STATUS_OK = "ok"
STATUS_ERRORED = "errored"


class RunnerError(ValueError):
    """Bad runner configuration or a malformed cache line, naming the field."""


@dataclass(frozen=True)
class EpisodeSpec:
    suite: str
    variant: str
    task_id: int
    init_index: int
    seed: int
    mode: str

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise RunnerError(f"mode: {self.mode!r} is not one of {', '.join(MODES)}")
        if self.task_id < 0 or self.init_index < 0 or self.seed < 0:
            raise RunnerError(
                f"task_id/init_index/seed: must be >= 0, got {self.task_id}/{self.init_index}/{self.seed}"
            )

    @property
    def key(self) -> str:
        return episode_key(self.suite, self.variant, self.task_id, self.init_index, self.seed, self.mode)

    @property
    def pair_key(self) -> str:
        """The key without the mode: the same episode under the other mode shares it."""
        return episode_pair_key(self.suite, self.variant, self.task_id, self.init_index, self.seed)


def episode_pair_key(suite: str, variant: str, task_id: int, init_index: int, seed: int) -> str:
    return f"{suite}/{variant}/{task_id}/{init_index}/{seed}"


def episode_key(suite: str, variant: str, task_id: int, init_index: int, seed: int, mode: str) -> str:
    return f"{episode_pair_key(suite, variant, task_id, init_index, seed)}/{mode}"


@dataclass
class EpisodeRecord:
    """One finished (or errored) episode; one JSON line in the cache."""

    suite: str
    variant: str
    task_id: int
    init_index: int
    seed: int
    mode: str
    status: str = STATUS_OK  # "ok" | "errored"
    success: bool = False
    steps: int = 0
    max_steps: int = 0
    # Routed only: the final decision ("act" | "abstain") and the MLP's first one ("act" | "think" | "abstain").
    decision: str | None = None
    initial_decision: str | None = None
    think_ran: bool = False
    think_parsed: bool | None = None
    reason: str = ""
    inference_s: float | None = None
    ttfa_s: float | None = None
    policy_s: float = 0.0
    n_chunks: int = 0
    saved_steps: int = 0
    episode_id: str = ""
    instruction: str = ""
    bundle_id: str = ""
    gateway_timings: dict[str, float] = field(default_factory=dict)
    error: str = ""
    error_stage: str = ""  # "policy" | "gateway" | "embedding" | "think" | "env" | "chunk"
    embedding_file: str = ""  # relative to the cache's directory; "" when not collected
    # Think run offline on the first frame (--think-offline): parsed, parse_error, seconds; {} when not run.
    think_offline: dict[str, Any] = field(default_factory=dict)
    video_file: str = ""
    backbone_id: str = ""  # of the Embedding service that gave the collected embeddings
    # The frames the collected embeddings were computed on (FrameEncoding.label(), and per camera the size
    # the client resized to, "none" where it sent the camera's size); "" / {}: not collected, or an older cache.
    frame_encoding: str = ""
    frame_sizes: dict[str, str] = field(default_factory=dict)
    finished_at: float = 0.0
    worker_pid: int = 0
    # Pipelined routed episodes (sync False or control_fps): clients.pipelining's stats, seam jerk and
    # wall time of the control loop; {} for the synchronous loop.
    pipeline: dict[str, Any] = field(default_factory=dict)
    # Routed with the gateway's run-time monitor: the Step it stopped the episode at (0: it did not), the env
    # steps run by then, and why.
    monitor_stop_step: int = 0
    monitor_stop_env_step: int = 0
    monitor_reason: str = ""

    @property
    def key(self) -> str:
        return episode_key(self.suite, self.variant, self.task_id, self.init_index, self.seed, self.mode)

    @property
    def pair_key(self) -> str:
        """The key without the mode: the same episode under the other mode shares it."""
        return episode_pair_key(self.suite, self.variant, self.task_id, self.init_index, self.seed)

    @property
    def errored(self) -> bool:
        return self.status == STATUS_ERRORED

    @property
    def through_think(self) -> bool:
        return self.initial_decision == "think"

    def to_json(self) -> str:
        return json.dumps({"key": self.key, **asdict(self)}, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EpisodeRecord:
        names = {f.name for f in fields(cls)}
        missing = [n for n in ("suite", "variant", "task_id", "init_index", "seed", "mode") if n not in data]
        if missing:
            raise RunnerError(f"record: missing field(s) {', '.join(missing)}")
        rec = cls(**{k: v for k, v in data.items() if k in names})
        if rec.status not in (STATUS_OK, STATUS_ERRORED):
            raise RunnerError(f"record.status: {rec.status!r} is not 'ok' or 'errored'")
        if rec.mode not in MODES:
            raise RunnerError(f"record.mode: {rec.mode!r} is not one of {', '.join(MODES)}")
        return rec


def record_for(spec: EpisodeSpec, **values: Any) -> EpisodeRecord:
    return EpisodeRecord(
        suite=spec.suite,
        variant=spec.variant,
        task_id=spec.task_id,
        init_index=spec.init_index,
        seed=spec.seed,
        mode=spec.mode,
        **values,
    )


def describe_error(exc: BaseException) -> str:
    """grpc.RpcError as 'CODE: details'; anything else as 'Type: message'."""
    code = getattr(exc, "code", None)
    details = getattr(exc, "details", None)
    if callable(code) and callable(details):
        try:
            return f"{code().name}: {details()}"
        except Exception:  # noqa: S110  not a real RpcError after all
            pass
    return f"{type(exc).__name__}: {exc}"


def read_cache(path: str | Path) -> dict[str, EpisodeRecord]:
    """Records by key; a torn last line (an interrupted write) is skipped with a warning, later lines win."""
    path = Path(path)
    records: dict[str, EpisodeRecord] = {}
    if not path.exists():
        return records
    with path.open("r", encoding="utf-8") as handle:
        for lineno, line in enumerate(handle, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rec = EpisodeRecord.from_dict(json.loads(line))
            except (json.JSONDecodeError, TypeError, RunnerError) as exc:
                logger.warning("%s:%d: skipping unreadable cache line (%s)", path, lineno, exc)
                continue
            records[rec.key] = rec
    return records


def append_cache(path: str | Path, record: EpisodeRecord) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", encoding="utf-8") as handle:
        handle.write(record.to_json() + "\n")
        handle.flush()
        os.fsync(handle.fileno())
