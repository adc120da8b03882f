"""Configuration of the SO-ARM 101 client, and construction of the lerobot robot and cameras from it.

The hardware is described in lerobot's own configuration types (``SO101FollowerConfig`` with
``OpenCVCameraConfig`` cameras) and built with lerobot's ``SO101Follower``; nothing here talks to the bus.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.cameras.opencv import OpenCVCameraConfig
from lerobot.robots.robot import Robot
from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig

from clients.pipelining import check_pipelining, check_rtc

DEFAULT_CAMERA_WIDTH = 640
DEFAULT_CAMERA_HEIGHT = 480
DEFAULT_CAMERA_FPS = 30

# name=index_or_path[:WIDTHxHEIGHT][@FPS], e.g. front=0, wrist=/dev/video2:640x480@30
_CAMERA_RE = re.compile(
    r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)=(?P<source>[^:@]+)(?::(?P<w>\d+)x(?P<h>\d+))?(?:@(?P<fps>\d+))?$"
)


@dataclass(frozen=True)
class CameraSpec:
    """One OpenCV camera: the name the policy knows it by, and where to read it."""

    name: str = field(metadata={"help": "camera name on the wire (must match the policy's cameras)"})
    index_or_path: int | Path = field(
        metadata={"help": "OpenCV device index (0, 1, ...) or a /dev/video* path"}
    )
    width: int = field(default=DEFAULT_CAMERA_WIDTH, metadata={"help": "capture width in pixels"})
    height: int = field(default=DEFAULT_CAMERA_HEIGHT, metadata={"help": "capture height in pixels"})
    fps: int = field(default=DEFAULT_CAMERA_FPS, metadata={"help": "capture frame rate"})

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self.name):
            raise ValueError(f"cameras: name {self.name!r} must be an identifier (letters, digits, _)")
        if isinstance(self.index_or_path, int) and self.index_or_path < 0:
            raise ValueError(f"cameras[{self.name!r}].index_or_path must be >= 0, got {self.index_or_path}")
        for attr in ("width", "height", "fps"):
            if getattr(self, attr) <= 0:
                raise ValueError(f"cameras[{self.name!r}].{attr} must be positive, got {getattr(self, attr)}")

    @classmethod
    def parse(cls, text: str) -> CameraSpec:
        """``name=index_or_path[:WIDTHxHEIGHT][@FPS]``, e.g. ``front=0`` or ``wrist=/dev/video2:640x480@30``."""
        match = _CAMERA_RE.match(text.strip())
        if match is None:
            raise ValueError(
                f"cameras: {text!r} is not name=index_or_path[:WIDTHxHEIGHT][@FPS] (e.g. front=0:640x480@30)"
            )
        source = match["source"]
        index_or_path: int | Path = int(source) if source.isdigit() else Path(source)
        return cls(
            name=match["name"],
            index_or_path=index_or_path,
            width=int(match["w"]) if match["w"] else DEFAULT_CAMERA_WIDTH,
            height=int(match["h"]) if match["h"] else DEFAULT_CAMERA_HEIGHT,
            fps=int(match["fps"]) if match["fps"] else DEFAULT_CAMERA_FPS,
        )

    @property
    def text(self) -> str:
        """The camera as :meth:`parse` reads it: ``name=index_or_path:WIDTHxHEIGHT@FPS``."""
        return f"{self.name}={self.index_or_path}:{self.width}x{self.height}@{self.fps}"

    def to_lerobot(self) -> OpenCVCameraConfig:
        return OpenCVCameraConfig(
            index_or_path=self.index_or_path, fps=self.fps, width=self.width, height=self.height
        )


@dataclass
class So101HardwareConfig:
    """The follower arm (Feetech bus), its calibration and its cameras."""

    port: str = field(
        metadata={
            "help": "serial port of the follower's Feetech bus (find it with lerobot-find-port)",
            # not for argparse to require: `att robot report` runs no arm
            "required": False,
        }
    )
    cameras: tuple[CameraSpec, ...] = field(
        default=(),
        metadata={
            "help": "OpenCV cameras, e.g. front=0 wrist=/dev/video2:640x480@30; names must match the policy's",
            "nargs": "+",
            "parse": CameraSpec.parse,
            "format": lambda camera: camera.text,
            "metavar": "NAME=INDEX[:WxH][@FPS]",
            "default_text": "none",
        },
    )
    robot_id: str | None = field(
        default=None,
        metadata={
            "help": "lerobot robot id: the calibration file is <calibration dir>/<id>.json",
            "default_text": None,
        },
    )
    calibration: Path | None = field(
        default=None,
        metadata={
            "help": "calibration JSON file written by lerobot-calibrate, or the directory holding <id>.json",
            "default_text": "lerobot's calibration directory for the SO follower",
        },
    )
    run_lerobot_calibration: bool = field(
        default=False,
        metadata={
            "help": "let lerobot's interactive calibration run at connect when the motors and the file disagree "
            "(otherwise the client refuses to move an uncalibrated arm)",
            "flag": "calibrate",
        },
    )
    disable_torque_on_disconnect: bool = field(
        default=True,
        metadata={
            "help": "leave the motors holding with torque on when the program ends (--no-keep-torque-on-exit: "
            "torque off, as lerobot; the arm goes limp: support it)",
            "flag": "keep-torque-on-exit",
            "invert": True,
        },
    )

    def __post_init__(self) -> None:
        if not self.port.strip():
            raise ValueError("port must name the follower's serial port, e.g. /dev/ttyACM0")
        self.cameras = tuple(CameraSpec.parse(c) if isinstance(c, str) else c for c in self.cameras)
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"cameras: duplicate camera names {names}")
        if self.calibration is not None:
            self.calibration = Path(self.calibration).expanduser()
            if self.calibration.suffix == ".json":
                if self.robot_id is not None and self.robot_id != self.calibration.stem:
                    raise ValueError(
                        f"robot_id {self.robot_id!r} does not match the calibration file name "
                        f"{self.calibration.name!r} (lerobot reads <calibration dir>/<id>.json)"
                    )
                if not self.calibration.is_file():
                    raise ValueError(f"calibration: file {self.calibration} does not exist")
            elif self.calibration.exists() and not self.calibration.is_dir():
                raise ValueError(f"calibration: {self.calibration} is neither a .json file nor a directory")
        if self.robot_id is None and (self.calibration is None or self.calibration.suffix != ".json"):
            raise ValueError(
                "robot_id is required (the id you gave lerobot-calibrate), unless calibration names the JSON file"
            )

    @property
    def calibration_dir(self) -> Path | None:
        if self.calibration is None:
            return None
        return self.calibration.parent if self.calibration.suffix == ".json" else self.calibration

    @property
    def resolved_robot_id(self) -> str:
        if self.robot_id is not None:
            return self.robot_id
        assert self.calibration is not None  # noqa: S101  guaranteed by __post_init__ (narrows the type)
        return self.calibration.stem

    def to_lerobot(self) -> SO101FollowerConfig:
        """lerobot's own configuration of this arm and its cameras."""
        return SO101FollowerConfig(
            port=self.port,
            id=self.resolved_robot_id,
            calibration_dir=self.calibration_dir,
            cameras={c.name: c.to_lerobot() for c in self.cameras},
            disable_torque_on_disconnect=self.disable_torque_on_disconnect,
            use_degrees=True,  # joint targets in degrees, as SO-101 SmolVLA datasets record them
        )


def make_so101_robot(config: So101HardwareConfig) -> Robot:
    """The lerobot SO-101 follower with its OpenCV cameras, not yet connected."""
    return SO101Follower(config.to_lerobot())


@dataclass
class ControlLoopConfig:
    """How episodes are run: rate, length, safety limits."""

    fps: float = field(
        default=30.0, metadata={"help": "control rate in Hz: the rate the policy was trained at"}
    )
    max_steps: int = field(
        default=900, metadata={"help": "actions executed per episode at most (30 s at 30 Hz)"}
    )
    max_joint_step_deg: float = field(
        default=5.0,
        metadata={
            "help": "largest change of any joint target per step, relative to its current position, in degrees "
            "(the gripper's 0-100 range uses the same number)"
        },
    )
    actions_per_chunk: int | None = field(
        default=None,
        metadata={
            "help": "actions executed of each chunk before the next Step (the gateway's --actions-per-chunk)",
            "aliases": ("chunk-steps",),
            "default_text": "the whole chunk",
        },
    )
    dry_run: bool = field(
        default=False,
        metadata={"help": "print the actions instead of sending them (observations are still read)"},
    )
    disable_torque_on_stop: bool = field(
        default=False,
        metadata={
            "help": "on Ctrl-C or a gateway failure turn the torque off (arm goes limp) instead of holding"
        },
    )
    confirm_start: bool = field(
        default=True,
        metadata={"help": "wait for ENTER before each episode (time to reset the scene)", "flag": "confirm"},
    )

    pipelined: bool = field(
        default=False,
        metadata={
            "help": "ask for the next chunk in the background when the queue falls to chunk_threshold and go "
            "on executing (off: ask when the chunk is used up, and wait)"
        },
    )
    chunk_threshold: float = field(
        default=0.5,
        metadata={"help": "pipelined: the queue's fraction of a chunk at which the next is asked"},
    )
    aggregate: str = field(
        default="latest",
        metadata={
            "help": "pipelined: merge of a new chunk's overlap with the queue: latest|average|weighted",
            "choices": ("latest", "average", "weighted"),
        },
    )

    rtc: bool = field(
        default=False,
        metadata={
            "help": "pipelined: real-time chunking, each chunk conditioned on the actions committed before it "
            "(through the gateway; refused by a policy whose backbone has none)"
        },
    )

    def __post_init__(self) -> None:
        check_pipelining(self.chunk_threshold, self.aggregate)
        check_rtc(self.rtc, not self.pipelined, self.aggregate)
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        if not self.max_joint_step_deg > 0:
            raise ValueError(f"max_joint_step_deg must be positive, got {self.max_joint_step_deg}")
        if self.actions_per_chunk is not None and self.actions_per_chunk <= 0:
            raise ValueError(f"actions_per_chunk must be positive, got {self.actions_per_chunk}")
