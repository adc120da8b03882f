"""Between lerobot's flat robot dicts and our observation dict / action arrays.

lerobot: ``{"shoulder_pan.pos": float, ..., "front": HxWx3 uint8}`` for observations and
``{"shoulder_pan.pos": float, ...}`` for actions, described by ``robot.observation_features`` (float for a
scalar, ``(H, W, 3)`` for a camera) and ``robot.action_features``.
Ours: ``{"images": {cam: HxWx3 uint8}, "state": float32 (S,), "instruction": str}`` and float32 ``(A,)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot


class MappingError(ValueError):
    """A robot dict or an action that does not fit; the message names the key."""


@dataclass(frozen=True)
class RobotLayout:
    """Which lerobot keys make the state, the action and the images, in a fixed order."""

    state_keys: tuple[str, ...]
    action_keys: tuple[str, ...]
    camera_keys: tuple[str, ...]

    @classmethod
    def of(cls, robot: Robot) -> RobotLayout:
        obs_ft = robot.observation_features
        state = tuple(k for k, v in obs_ft.items() if v is float)
        cameras = tuple(k for k, v in obs_ft.items() if isinstance(v, tuple) and len(v) == 3 and v[2] == 3)
        actions = tuple(robot.action_features)
        if not actions:
            raise MappingError(f"{robot}: action_features is empty")
        if set(actions) - set(state):
            # The joint-motion limit needs each commanded joint's current position.
            raise MappingError(
                f"{robot}: action keys {sorted(set(actions) - set(state))} have no position in the observation"
            )
        return cls(state_keys=state, action_keys=actions, camera_keys=cameras)

    @property
    def action_dim(self) -> int:
        return len(self.action_keys)


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    if image.shape[:2] == (height, width):
        return image
    import cv2  # lerobot's OpenCV; only needed when the gateway asks for another size

    return np.ascontiguousarray(cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA))


def to_observation(
    raw: Mapping[str, Any],
    layout: RobotLayout,
    instruction: str,
    image_size: tuple[int, int] | None = None,
) -> dict:
    """Our observation dict from ``robot.get_observation()``; ``image_size`` = (H, W) resizes the frames."""
    state = np.empty(len(layout.state_keys), dtype=np.float32)
    for i, key in enumerate(layout.state_keys):
        if key not in raw:
            raise MappingError(f"robot observation: missing {key!r}")
        value = float(raw[key])
        if not np.isfinite(value):
            raise MappingError(f"robot observation: {key!r} is {value}")
        state[i] = value
    images: dict[str, np.ndarray] = {}
    for key in layout.camera_keys:
        if key not in raw:
            raise MappingError(f"robot observation: missing camera {key!r}")
        image = np.asarray(raw[key])
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise MappingError(
                f"robot observation: camera {key!r} must be HxWx3 uint8, got {image.dtype} {image.shape}"
            )
        images[key] = resize_image(image, *image_size) if image_size else image
    return {"images": images, "state": state, "instruction": instruction}


def joint_positions(raw: Mapping[str, Any], layout: RobotLayout) -> np.ndarray:
    """Current positions of the commanded joints, in action order."""
    try:
        return np.array([float(raw[k]) for k in layout.action_keys], dtype=np.float64)
    except KeyError as exc:
        raise MappingError(f"robot observation: missing {exc.args[0]!r}") from None


def to_robot_action(action: np.ndarray, layout: RobotLayout) -> dict[str, float]:
    """lerobot's action dict from one action row."""
    arr = np.asarray(action, dtype=np.float64).reshape(-1)
    if arr.shape[0] != layout.action_dim:
        raise MappingError(
            f"action has {arr.shape[0]} values, the robot takes {layout.action_dim} {layout.action_keys}"
        )
    if not np.all(np.isfinite(arr)):
        bad = [k for k, v in zip(layout.action_keys, arr, strict=True) if not np.isfinite(v)]
        raise MappingError(f"action is not finite at {bad}")
    return {k: float(v) for k, v in zip(layout.action_keys, arr, strict=True)}


def clamp_joint_step(
    target: np.ndarray, current: np.ndarray, max_step: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each joint target limited to ``current ± max_step``; also returns which joints were clamped."""
    target = np.asarray(target, dtype=np.float64)
    current = np.asarray(current, dtype=np.float64)
    if target.shape != current.shape:
        raise MappingError(f"action shape {target.shape} does not match the joint positions {current.shape}")
    clamped = np.clip(target, current - max_step, current + max_step)
    return clamped, clamped != target
