"""The first-timestep decision of an episode (paper Sec. III-C), with no gRPC here.

``route``: score (scoring peer) -> MLP probabilities (Eq. 5) and the bundle's decision rule (the MLP's argmax,
Eq. 6, or conformal thresholds on the fused score: ``bundle.decide``) -> on Think, run Think once (thinking
peer: the Fig. 2 prompt, the enriched instruction and its text embedding) -> ``detector.resolve_think``
re-scores and re-classifies with the same rule: Act only if that says Act, anything else Abstain. Every
failure on the way, and anything that is not clear evidence for Act, resolves to Abstain with the reason.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from detector.constants import Decision
from services.common.peers import Deadline, PeerError, PeerFailure
from services.common.think import ThinkTrace
from services.common.verdict import RouteVerdict, StageTimings
from services.scoring.core import BundleHolder, Scorer, ScoreResult

logger = logging.getLogger(__name__)

# Episodes remembered as routed (Think runs at most once per episode), and Think continuations kept waiting for
# their observation: at most this many, for at most this long.
REMEMBERED_EPISODES = 100_000
MAX_PENDING_THINKS = 10_000
PENDING_THINK_TTL_S = 600.0
# Time kept back from the caller's deadline so that a failing peer still leaves time to answer Abstain.
ANSWER_MARGIN_S = 0.05


class AlreadyRouted(RuntimeError):
    """Route was called twice for one episode: Think runs at most once per episode."""


class ScoringPeer(Protocol):
    def score(self, z_vis: np.ndarray, z_text: np.ndarray, timeout_s: float) -> ScoreResult: ...


class InProcessScoring:
    """A ScoringPeer that scores with the router's own bundle: the StartEpisode path loses the router->scoring
    hop. The router holds that bundle anyway (it re-scores locally after Think) and reloads it with
    ReloadBundle. ``observe`` sees every result (the servicer exports the score metrics through it)."""

    def __init__(self, holder: BundleHolder, observe: Callable[[ScoreResult], None] | None = None):
        self.scorer = Scorer(holder)
        self.observe = observe

    def score(self, z_vis: np.ndarray, z_text: np.ndarray, timeout_s: float) -> ScoreResult:
        try:
            result = self.scorer.score(z_vis, z_text)
        except Exception as exc:  # noqa: BLE001 - like a remote scoring failure: no evidence, so Abstain
            logger.exception("in-process scoring failed")
            raise PeerError("scoring", "failed", f"in-process scoring: {type(exc).__name__}: {exc}") from None
        if self.observe is not None:
            self.observe(result)
        return result


@dataclass(frozen=True)
class ThinkOutput:
    """What the thinking peer answered (att.v1.ThinkResponse, decoded)."""

    parsed: bool
    raw_text: str
    enriched_instruction: str
    z_text: np.ndarray | None  # float32 (1, Dt) when parsed
    parse_error: str = ""


class ThinkingPeer(Protocol):
    def think(self, observation: Any, timeout_s: float) -> ThinkOutput: ...


@dataclass(frozen=True)
class RouterSettings:
    score_timeout_s: float = field(default=2.0, metadata={"help": "deadline of a Score call, seconds"})
    think_timeout_s: float = field(default=120.0, metadata={"help": "deadline of a Think call, seconds"})
    think_max_new_tokens: int = field(
        default=0, metadata={"help": "Think generation cap; 0 = the server's default"}
    )
    on_scoring_failure: str = field(
        default="abstain",
        metadata={"help": "'abstain' (answer Abstain with the reason) or 'error' (fail the RPC)"},
    )

    def __post_init__(self) -> None:
        if self.on_scoring_failure not in ("abstain", "error"):
            raise ValueError(
                f"on_scoring_failure: must be 'abstain' or 'error', got {self.on_scoring_failure!r}"
            )
        for name in ("score_timeout_s", "think_timeout_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.think_max_new_tokens < 0:
            raise ValueError(f"think_max_new_tokens: must be >= 0, got {self.think_max_new_tokens}")

    @property
    def fail_with_error(self) -> bool:
        """Raise the PeerError instead of abstaining when scoring is unreachable."""
        return self.on_scoring_failure == "error"


def classify(bundle: Any, score_vector: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MLP probabilities (B, 3) and the bundle's decisions (B,) for score vectors (B, k)."""
    k = len(bundle.score_vector_names)
    if score_vector.ndim != 2 or score_vector.shape[1] != k:
        raise ValueError(
            f"score_vector: expected shape [*, {k}] ({', '.join(bundle.score_vector_names)}), got {list(score_vector.shape)}"
        )
    if score_vector.shape[0] == 0:
        raise ValueError("score_vector: empty batch")
    probabilities = np.asarray(bundle.classify(score_vector), dtype=np.float32)
    decisions = np.asarray(bundle.decide(score_vector, probabilities), dtype=np.int64)
    # Evidence only: a row whose probabilities are not finite can never Act.
    decisions[~np.isfinite(probabilities).all(axis=1)] = int(Decision.ABSTAIN)
    return probabilities, decisions


def _evidence(
    bundle: Any, decision: Decision, p: np.ndarray, u: np.ndarray, names: tuple[str, ...] | None = None
) -> str:
    """What the decision rests on, for the reason: the MLP's probability or the conformal threshold."""
    rule = bundle.conformal
    if bundle.decision_rule == "conformal" and rule is not None:
        score = float(u[list(names or bundle.score_vector_names).index(rule.score)])
        if decision == Decision.ACT:
            return f"{rule.score}={score:.3f} <= {rule.act_threshold:.3f}, conformal alpha={rule.alpha:g}"
        edge = rule.act_threshold if decision == Decision.THINK else rule.abstain_threshold
        return f"{rule.score}={score:.3f} > {edge:.3f}, conformal alpha={rule.alpha:g}"
    return f"p_{decision.label}={p[decision]:.3f}"


class NoThinkPending(RuntimeError):
    """A Think continuation for an episode that has no Think waiting for its observation."""


@dataclass
class PendingThink:
    """What phase 1 of a two-phase Route keeps until the observation for Think arrives."""

    bundle: Any
    z_vis: np.ndarray
    z_text: np.ndarray
    base: dict[str, Any]
    probabilities: np.ndarray
    created: float


class Router:
    """``route`` decides; when Think is needed and the caller sent no observation (it is large, and most
    episodes never Think), the answer is THINK with ``observation_needed`` and ``continue_think`` finishes
    the same episode once the observation arrives. Either way Think runs at most once per episode."""

    def __init__(
        self,
        holder: BundleHolder,
        scoring: ScoringPeer,
        thinking: ThinkingPeer,
        settings: RouterSettings,
        clock: Any = time.monotonic,
    ):
        self.holder = holder
        self.scoring = scoring
        self.thinking = thinking
        self.settings = settings
        self.clock = clock
        self._routed: OrderedDict[str, None] = OrderedDict()
        self._pending: OrderedDict[str, PendingThink] = OrderedDict()
        self._lock = threading.Lock()

    def _claim(self, episode_id: str) -> None:
        with self._lock:
            if episode_id in self._routed:
                raise AlreadyRouted(
                    f"episode_id: {episode_id!r} was already routed (Think runs at most once per episode)"
                )
            self._routed[episode_id] = None
            while len(self._routed) > REMEMBERED_EPISODES:
                self._routed.popitem(last=False)

    def _park(self, episode_id: str, pending: PendingThink) -> None:
        with self._lock:
            now = self.clock()
            while self._pending:  # drop continuations nobody came back for
                oldest = next(iter(self._pending.values()))
                if now - oldest.created <= PENDING_THINK_TTL_S and len(self._pending) < MAX_PENDING_THINKS:
                    break
                self._pending.popitem(last=False)
            self._pending[episode_id] = pending

    def _log(self, episode_id: str, result: RouteVerdict) -> RouteVerdict:
        decision = "unspecified" if result.decision is None else result.decision.label
        what = "think (observation needed)" if result.observation_needed else decision
        logger.info("episode %s: %s (%s)", episode_id, what, result.reason)
        return result

    def route(
        self,
        episode_id: str,
        observation: Any | None,
        z_vis: np.ndarray,
        z_text: np.ndarray,
        deadline: Deadline,
    ) -> RouteVerdict:
        if not episode_id:
            raise ValueError("episode_id: must not be empty")
        if z_vis.shape[0] != 1 or z_text.shape[0] != 1:
            raise ValueError(
                f"z_vis: Route takes one episode (1 row), got {z_vis.shape[0]} and {z_text.shape[0]}"
            )
        exp = self.holder.expectation
        if exp.vision_dim is not None and z_vis.shape[1] != exp.vision_dim:
            raise ValueError(f"z_vis: expected {exp.vision_dim} columns, got {z_vis.shape[1]}")
        if exp.text_dim is not None and z_text.shape[1] != exp.text_dim:
            raise ValueError(f"z_text: expected {exp.text_dim} columns, got {z_text.shape[1]}")
        # One bundle for the whole decision, even if a reload lands meanwhile; taken before the episode is
        # claimed, so that a refusal in collection mode (NoBundle) leaves nothing behind.
        loaded = self.holder.current
        self._claim(episode_id)
        start = time.perf_counter()
        bundle = loaded.bundle
        bundle_id = str(bundle.bundle_id)
        timings = StageTimings()

        def done(result: RouteVerdict) -> RouteVerdict:
            timings.total = time.perf_counter() - start
            return self._log(episode_id, replace(result, timings=timings))

        t = time.perf_counter()
        try:
            scored = self.scoring.score(
                z_vis, z_text, deadline.timeout(self.settings.score_timeout_s, ANSWER_MARGIN_S)
            )
        except PeerError as exc:
            if self.settings.fail_with_error:
                raise
            timings.score = time.perf_counter() - t
            return done(
                RouteVerdict(Decision.ABSTAIN, None, f"no evidence: {exc}", bundle_id, failure=exc.failure)
            )
        timings.score = time.perf_counter() - t
        base = {
            "bundle_id": bundle_id,
            "score_vector": scored.score_vector[0],
            "score_vector_names": scored.score_vector_names,
            "detector_scores": scored.detector_scores[0],
            "detector_names": scored.detector_names,
        }
        if scored.bundle_id != bundle_id:
            reason = f"no evidence: scoring uses bundle {scored.bundle_id!r} but the router has {bundle_id!r}"
            return done(
                RouteVerdict(
                    Decision.ABSTAIN, None, reason, failure=PeerFailure("bundle", "mismatch"), **base
                )
            )

        t = time.perf_counter()
        probabilities, decisions = classify(bundle, scored.score_vector)
        timings.route += time.perf_counter() - t
        initial = Decision(int(decisions[0]))
        p = probabilities[0]
        base["probabilities"] = p
        if initial == Decision.ACT:
            why = _evidence(bundle, initial, p, scored.score_vector[0])
            return done(RouteVerdict(Decision.ACT, Decision.ACT, f"in distribution: Act ({why})", **base))
        if initial == Decision.ABSTAIN:
            return done(
                RouteVerdict(
                    Decision.ABSTAIN,
                    Decision.ABSTAIN,
                    f"out of distribution: Abstain ({_evidence(bundle, initial, p, scored.score_vector[0])})",
                    **base,
                )
            )
        if observation is None:
            self._park(episode_id, PendingThink(bundle, z_vis, z_text, base, p, self.clock()))
            why = _evidence(bundle, initial, p, scored.score_vector[0])
            reason = f"partially out of distribution: Think ({why}); send the observation"
            return done(RouteVerdict(Decision.THINK, Decision.THINK, reason, observation_needed=True, **base))
        return done(self._think(episode_id, observation, bundle, z_vis, z_text, base, p, deadline, timings))

    def continue_think(self, episode_id: str, observation: Any, deadline: Deadline) -> RouteVerdict:
        """Phase 2: Think on ``observation`` for an episode that ``route`` left waiting, then resolve."""
        if not episode_id:
            raise ValueError("episode_id: must not be empty")
        with self._lock:
            pending = self._pending.pop(episode_id, None)
        if pending is None:
            raise NoThinkPending(f"episode_id: no Think is waiting for episode {episode_id!r}")
        start = time.perf_counter()
        timings = StageTimings()
        result = self._think(
            episode_id,
            observation,
            pending.bundle,
            pending.z_vis,
            pending.z_text,
            dict(pending.base),
            pending.probabilities,
            deadline,
            timings,
        )
        timings.total = time.perf_counter() - start
        return self._log(episode_id, replace(result, timings=timings))

    def _think(
        self,
        episode_id: str,
        observation: Any,
        bundle: Any,
        z_vis: np.ndarray,
        z_text: np.ndarray,
        base: dict[str, Any],
        p: np.ndarray,
        deadline: Deadline,
        timings: StageTimings,
    ) -> RouteVerdict:
        """Think (paper Sec. III-C): a transitional state, resolved here, once."""
        trace = ThinkTrace(ran=True, score_vector_before=base["score_vector"], probabilities_before=p)
        t = time.perf_counter()
        try:
            thought = self.thinking.think(
                observation, deadline.timeout(self.settings.think_timeout_s, ANSWER_MARGIN_S)
            )
        except PeerError as exc:
            timings.think = time.perf_counter() - t
            return RouteVerdict(
                Decision.ABSTAIN,
                Decision.THINK,
                f"Think failed, abstaining: {exc}",
                think=trace,
                failure=exc.failure,
                **base,
            )
        timings.think = time.perf_counter() - t
        trace.parsed = thought.parsed
        trace.raw_text = thought.raw_text
        trace.enriched_instruction = thought.enriched_instruction
        trace.parse_error = thought.parse_error
        if not thought.parsed or thought.z_text is None:
            why = thought.parse_error or "the output did not follow the Objects/Target/Steps format"
            return RouteVerdict(
                Decision.ABSTAIN,
                Decision.THINK,
                f"Think output not usable, abstaining: {why}",
                think=trace,
                **base,
            )
        z_think = np.asarray(thought.z_text, dtype=np.float32)
        if z_think.shape != z_text.shape or not np.isfinite(z_think).all():
            why = f"Think embedding has shape {list(z_think.shape)} (want {list(z_text.shape)}) or non-finite values"
            return RouteVerdict(
                Decision.ABSTAIN,
                Decision.THINK,
                f"Think output not usable, abstaining: {why}",
                think=trace,
                **base,
            )
        trace.z_text_think = z_think

        from detector import resolve_think

        t = time.perf_counter()
        resolution = resolve_think(bundle, z_vis, z_think)
        timings.route += time.perf_counter() - t
        after = np.asarray(resolution.probabilities, dtype=np.float32).reshape(-1)
        trace.probabilities_after = after
        trace.score_vector_after = np.asarray(resolution.score_vector, dtype=np.float32).reshape(-1)
        trace.score_vector_after_names = tuple(getattr(bundle, "think_score_vector_names", ()) or ())
        # The bundle's rule re-applied to the re-scored input (the same rule as the first decision).
        post = Decision(int(bundle.decide_think(trace.score_vector_after[None, :], after[None, :])[0]))
        resolved = Decision(int(resolution.decision))
        # resolve_think already says Act only on a post-Think Act; re-check, so nothing else can ever Act here.
        final = Decision.ACT if (resolved == Decision.ACT and post == Decision.ACT) else Decision.ABSTAIN
        trace.decision_after = final
        if final == Decision.ACT:
            why = _evidence(bundle, final, after, trace.score_vector_after, bundle.think_score_vector_names)
            reason = f"Think resolved to Act (post-Think {why})"
        else:
            reason = f"Think resolved to Abstain (post-Think classification {post.label})"
        return RouteVerdict(final, Decision.THINK, reason, think=trace, **base)
