"""What observations cost each service: bytes on the wire per encoding, and the time to decode each frame.

One ``ObservationMetrics`` per registry (the embedding service and a policy served beside it share one); each
servicer takes its service's view with ``of(service)``. Bytes per observation is
``att_observation_bytes_total / att_observations_total``, by service and encoding (deploy/grafana).
"""

from __future__ import annotations

import time

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Histogram

from att_wire.frames import ENCODINGS, decode_frame
from att_wire.observation import DecodedObservation, ObservationSpec, observation_from_proto
from att_wire.pb import tensor_pb2

SERVICES = ("gateway", "embedding", "policy")
# An observation's encoding: its frames', or "mixed" when its cameras differ.
OBSERVATION_ENCODINGS = (*ENCODINGS, "mixed")
# A raw frame's "decode" is a view (microseconds); a 480x640 JPEG takes about 2 ms, a PNG about 8 ms.
DECODE_BUCKETS_S = (1e-5, 1e-4, 5e-4, 1e-3, 2e-3, 4e-3, 8e-3, 0.016, 0.032, 0.064, 0.128, 0.5)


def observation_encoding(msg: tensor_pb2.Observation) -> str:
    kinds = {cam.WhichOneof("payload") or "none" for cam in msg.images.values()}
    return kinds.pop() if len(kinds) == 1 else "mixed"


class ObservationMetrics:
    def __init__(self, registry: CollectorRegistry):
        self.observations = Counter(
            "att_observations_total",
            "Observations accepted, by service and the encoding of their frames.",
            ["service", "encoding"],
            registry=registry,
        )
        self.bytes = Counter(
            "att_observation_bytes_total",
            "Bytes of the camera frames of the accepted observations as serialized on the wire.",
            ["service", "encoding"],
            registry=registry,
        )
        self.decode = Histogram(
            "att_frame_decode_seconds",
            "Time to decode one camera frame into uint8 pixels, by service and the frame's encoding.",
            ["service", "encoding"],
            buckets=DECODE_BUCKETS_S,
            registry=registry,
        )

    def of(self, service: str) -> ServiceObservations:
        return ServiceObservations(self, service)


class ServiceObservations:
    """One service's series, at zero from startup (rate() works before the first observation)."""

    def __init__(self, metrics: ObservationMetrics, service: str):
        if service not in SERVICES:
            raise ValueError(f"service: one of {SERVICES}, got {service!r}")
        self._observations = {e: metrics.observations.labels(service, e) for e in OBSERVATION_ENCODINGS}
        self._bytes = {e: metrics.bytes.labels(service, e) for e in OBSERVATION_ENCODINGS}
        self._decode = {e: metrics.decode.labels(service, e) for e in ENCODINGS}

    def received(self, msg: tensor_pb2.Observation) -> None:
        """Counts an accepted observation and its frames' bytes (ByteSize: no copy of the payloads)."""
        encoding = observation_encoding(msg)
        if encoding not in self._observations:
            return  # a camera without a payload: refused by the check, never accepted
        self._observations[encoding].inc()
        self._bytes[encoding].inc(sum(cam.ByteSize() for cam in msg.images.values()))

    def decoded(
        self, msg: tensor_pb2.Observation, spec: ObservationSpec, field: str = "observation"
    ) -> DecodedObservation:
        """``observation_from_proto``, the observation counted and each frame's decode timed."""
        observation = observation_from_proto(msg, spec, field, decode=self._timed_decode)
        self.received(msg)
        return observation

    def _timed_decode(self, cam: tensor_pb2.CameraImage, field: str, max_pixels: int) -> np.ndarray:
        started = time.perf_counter()
        image = decode_frame(cam, field, max_pixels)
        self._decode[cam.WhichOneof("payload")].observe(time.perf_counter() - started)
        return image
