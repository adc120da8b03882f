"""Short mp4 clips of rollouts (agentview camera, upright), with the routing decision written on the frames."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np


class EpisodeVideo:
    """Writes frames as they come (nothing kept in memory); ``seconds`` is the time spent encoding."""

    def __init__(self, path: str | Path, fps: int = 20, camera: str = "image") -> None:
        self.path = Path(path)
        self.fps = int(fps)
        self.camera = camera
        self.label = ""
        self.frames = 0
        self.seconds = 0.0
        self._writer: Any = None

    def add(self, obs: dict[str, Any], repeat: int = 1) -> None:
        images = obs.get("images") or {}
        if self.camera not in images:
            return
        t0 = time.perf_counter()
        import cv2  # opencv-python-headless, a lerobot dependency; only videos need it

        frame = cv2.cvtColor(np.ascontiguousarray(images[self.camera], dtype=np.uint8), cv2.COLOR_RGB2BGR)
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            h, w = frame.shape[:2]
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter.fourcc(*"mp4v"), self.fps, (w, h))
        if self.label:
            scale = max(frame.shape[1] / 256, 0.3)
            cv2.putText(
                frame,
                self.label,
                (4, int(14 * scale) + 2),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45 * scale,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
        for _ in range(repeat):
            self._writer.write(frame)
            self.frames += 1
        self.seconds += time.perf_counter() - t0

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
