"""Stages run in order into one folder: records, caching by a hash of each stage's configuration, progress,
timings and the child processes they run.

A stage is skipped (``cached``) when ``stages.json`` records the same key for it and its outputs still exist.
A stage whose needs did not finish is marked ``not run``; Ctrl-C / SIGTERM marks the rest ``not run`` too.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

STATE_FILE = "stages.json"
# Bump when a stage's recipe changes in a way its configuration does not capture, so caches rebuild.
RECIPE_VERSION = 1
FINISHED = ("done", "cached")


def config_key(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class StageResult:
    name: str
    status: str = "pending"  # pending | done | cached | failed | not run
    key: str = ""
    wall_s: float | None = None
    message: str = ""
    log: str = ""
    outputs: dict[str, str] = field(default_factory=dict)


class StageFailed(RuntimeError):
    """A stage could not produce its output; the message says why and where its log is."""


@dataclass(frozen=True)
class Stage:
    name: str
    run: Callable[[StageResult], None]
    # Stages that must be done or cached first; their keys are part of this stage's key.
    needs: tuple[str, ...] = ()


def say(text: str, stream: Any = None) -> None:
    """A line for the terminal; a closed terminal (broken pipe) must not stop the cleanup."""
    with contextlib.suppress(OSError, ValueError):
        print(text, file=stream or sys.stderr, flush=True)


class StageRunner:
    """Runs ``stages`` in order into ``out``, keeping what finished in ``out/stages.json``."""

    def __init__(self, out: Path, stages: Sequence[Stage]) -> None:
        self.out = out
        self.stages = {s.name: s for s in stages}
        self.results: dict[str, StageResult] = {s.name: StageResult(s.name) for s in stages}
        self.state: dict[str, Any] = {}
        self._child: subprocess.Popen[bytes] | None = None
        self.started = time.time()

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    @property
    def state_path(self) -> Path:
        return self.path(STATE_FILE)

    def failed_stages(self) -> list[str]:
        return [r.name for r in self.results.values() if r.status not in FINISHED]

    def _load_state(self) -> None:
        try:
            self.state = json.loads(self.state_path.read_text())
        except (OSError, ValueError):
            self.state = {}

    def _save_state(self) -> None:
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.state, indent=2, sort_keys=True) + "\n")
        tmp.replace(self.state_path)

    def release(self) -> None:
        """Frees what a stage may leave running (called after each stage and at the end)."""

    def run_stages(self) -> bool:
        """Every stage in order; True when Ctrl-C / SIGTERM stopped them."""
        self.out.mkdir(parents=True, exist_ok=True)
        self.path("logs").mkdir(exist_ok=True)
        self._load_state()
        interrupted = False
        try:
            for i, stage in enumerate(self.stages.values(), 1):
                result = self.results[stage.name]
                missing = [n for n in stage.needs if self.results[n].status not in FINISHED]
                if missing:
                    result.status, result.message = "not run", f"needs {', '.join(missing)}"
                    continue
                say(f"\n== att demo [{i}/{len(self.stages)}] {stage.name}")
                t0 = time.perf_counter()
                try:
                    stage.run(result)
                except StageFailed as exc:
                    result.status, result.message = "failed", str(exc)
                    logger.error("stage %s failed: %s", stage.name, exc)
                finally:
                    self.release()
                    if result.wall_s is None:
                        result.wall_s = time.perf_counter() - t0
                if result.status == "pending":
                    result.status = "done"
                if result.status in FINISHED:
                    self.state[stage.name] = {
                        "key": result.key,
                        "outputs": result.outputs,
                        "wall_s": result.wall_s,
                        "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                    }
                else:
                    self.state.pop(stage.name, None)
                self._save_state()
        except KeyboardInterrupt:
            interrupted = True
            for r in self.results.values():
                if r.status == "pending":
                    r.status, r.message = "not run", "interrupted (Ctrl-C / SIGTERM)"
            logger.error("interrupted; stopping")
        finally:
            self._kill_child()
            self.release()
        return interrupted

    def key(self, name: str, payload: Any) -> str:
        """The stage's configuration key: its recipe, its payload and the keys of the stages it needs."""
        upstream = [self.results[u].key for u in self.stages[name].needs]
        return config_key([RECIPE_VERSION, name, payload, upstream])

    def cached(self, result: StageResult, key: str, outputs: dict[str, str]) -> bool:
        """Whether the stage already ran with this key and its outputs still exist (then it is marked cached)."""
        result.key = key
        result.outputs = outputs
        prev = self.state.get(result.name)
        if prev and prev.get("key") == key and all(Path(p).exists() for p in outputs.values()):
            result.status = "cached"
            result.wall_s = 0.0
            result.message = f"cached (ran {prev.get('finished', '?')} in {prev.get('wall_s') or 0:.0f} s)"
            say(f"   {result.message}")
            return True
        return False

    def command(self, result: StageResult, argv: list[str], log_name: str | None = None) -> None:
        """Runs a child process, its output both on the terminal (progress bars) and in logs/<stage>.log."""
        log_path = self.path("logs", f"{log_name or result.name}.log")
        result.log = str(log_path)
        env = dict(os.environ)
        env.setdefault("HF_HUB_OFFLINE", "1")
        env.setdefault("MUJOCO_GL", "egl")
        env.setdefault("PYOPENGL_PLATFORM", "egl")
        env.setdefault("TOKENIZERS_PARALLELISM", "false")
        env["PYTHONUNBUFFERED"] = "1"
        with open(log_path, "ab") as log:
            log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n".encode())
            log.flush()
            # A process group of its own: on Ctrl-C / SIGTERM / failure the whole group (att sim and its env
            # worker processes) is stopped by _kill_child, not just its leader.
            self._child = subprocess.Popen(  # noqa: S603  argv is a list this tool built, no shell
                argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )
            assert self._child.stdout is not None  # noqa: S101  stdout=PIPE (narrows the type)
            while chunk := os.read(self._child.stdout.fileno(), 65536):
                log.write(chunk)
                log.flush()
                # The terminal may be gone (closed pipe): the log still gets everything.
                with contextlib.suppress(OSError, ValueError):
                    sys.stderr.buffer.write(chunk)
                    sys.stderr.flush()
            code = self._child.wait()
            self._child = None
        if code != 0:
            reason = last_error(log_path)
            raise StageFailed(
                f"`{' '.join(argv[2:5])} ...` exited with code {code}{': ' + reason if reason else ''}; "
                f"log {log_path}"
            )

    def _kill_child(self) -> None:
        child, self._child = self._child, None
        if child is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.wait(timeout=15)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(child.pid, signal.SIGKILL)  # what is left of the group (e.g. pool workers)
        child.wait()


def last_error(log_path: Path) -> str:
    """The last ERROR line (or traceback's last line) a child logged, for the index."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").replace("\r", "\n").splitlines()]
    except OSError:
        return ""
    for ln in reversed(lines):
        if " ERROR " in ln:
            return ln.split(" ERROR ", 1)[1].split(": ", 1)[-1][:300]
        if ln.split(":", 1)[0].endswith(("Error", "Exception", "error")):
            return ln[:300]
    return ""
