"""Whether an episode's camera frames are the kind its bundle was calibrated on (no gRPC here).

A bundle's detectors were fitted on embeddings of frames encoded one way (its manifest's ``frame_encoding``);
frames sent another way shift the embeddings a little (JPEG's blocks, a resize at the client), so the gateway
counts such episodes and says so once per episode, without refusing them.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from att_wire.frames import UNKNOWN, encoding_kind

logger = logging.getLogger(__name__)


def encoding_mismatch(bundle_encoding: str, episode_encoding: str) -> tuple[str, str] | None:
    """(the bundle's kind, the episode's) when they differ; None when they agree or the bundle does not say.

    Kinds only (raw, jpeg, png; "mixed" for an episode whose cameras differ): the gateway reads frame headers,
    and a JPEG's quality is not in its header (only hinted at by its quantisation tables), so a jpeg90 bundle
    and jpeg75 frames are not told apart here."""
    bundle_kind = encoding_kind(bundle_encoding)
    if bundle_kind == UNKNOWN or bundle_kind == episode_encoding:
        return None
    return bundle_kind, episode_encoding


class BundleFrames:
    """The frame encoding of each bundle the gateway has routed on, by bundle id.

    ``current`` answers (bundle id, frame_encoding) of the bundle the router serves now (its GetBundleInfo);
    it is asked once per new bundle id, so only the first episode after a promotion waits for it. A failed or
    outdated answer (the bundle changed again meanwhile) leaves that episode uncompared and is asked again
    for the next one."""

    def __init__(self, current: Callable[[], tuple[str, str]]) -> None:
        self._current = current
        self._known: dict[str, str] = {}
        self._lock = threading.Lock()

    def encoding_of(self, bundle_id: str) -> str:
        """The bundle's frame_encoding label (e.g. ``jpeg90``), "" when unknown."""
        if not bundle_id:
            return ""
        with self._lock:
            if bundle_id in self._known:
                return self._known[bundle_id]
        try:
            served, encoding = self._current()
        except Exception as exc:  # noqa: BLE001 - observability only: the episode goes on uncompared
            logger.warning("GetBundleInfo for bundle %s failed: %s", bundle_id, exc)
            return ""
        with self._lock:
            self._known[served] = encoding
        return encoding if served == bundle_id else ""
