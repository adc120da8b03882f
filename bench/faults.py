"""Fault campaign against a real `att stack up`: kill, hang, crash and starve its processes and count what is lost.

Starts the five services as `att stack up` does (tools.stack.supervisor, free ports, a run dir of its own), on a
calibration bundle fitted here on the tiny backbone's own embeddings of random frames (one instruction labelled
success, another failure), so that episodes of the first instruction Act and their outcomes get recorded.
Processes are signalled by the pids the supervisor recorded in stack.json, never by name, and restarted with
``restart_service`` (same argv and ports). The faults:

- ``kill-<svc>``: SIGKILL embedding, scoring, router or policy while episodes are open, then restart it.
  During the outage StartEpisode must answer Abstain within its deadline; with the policy dead a Step fails
  its episode with UNAVAILABLE; the other open episodes go on and, once the service is back, a new episode
  acts again, the gateway never restarted.
- ``stop-<svc>``: SIGSTOP (a hang, not a death) while 8 calls are made: every call still answers within its
  deadline, and after SIGCONT the gateway's descriptors (/proc/PID/fd) are back where they were and its threads
  (/proc/PID/task) at most ``POOL_SLACK`` above (a leak per hung call would be +8; the server's pool may add a
  thread when calls overlap, up to the highest concurrency seen).
- ``kill-gateway-in-end``: SIGKILL the gateway while EndEpisodes are in flight, restart it: no partial shard in
  the episode store and every outcome acknowledged with recorded=true is there.
- ``store-full`` / ``store-read-only``: the store's file system (a tmpfs mounted for the campaign when this
  process may mount, as root here) filled up with a filler file, or remounted read-only; without mount rights
  the store is a plain directory, made read-only with chmod (root ignores chmod, so then the fault is not run).
  EndEpisode must say recorded=false with the reason, and every shard recorded before stays readable.
- ``reload-truncated`` / ``reload-checksum`` / ``reload-truncated-rehashed``: ReloadBundle on scoring and
  router with a truncated safetensors file, a manifest whose checksum is wrong, and a truncated file whose
  checksum was updated to match (the safetensors parser must refuse it): refused, and the old bundle serves
  every StartEpisode sent meanwhile and after.

``lost`` counts outcomes acknowledged with recorded=true that are not in the store at the end (must be 0).

Prints a table (fault, what the clients saw, what was lost, ok) and, last, one JSON line
``{"faults": [{"name": ..., "ok": true|false, "lost": N}, ...]}``. Exit code 1 if any fault is not ok.

    .venv/bin/python -m bench.faults [--only kill-policy,store-full,...] [--keep-run-dir]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from att_wire.client import GatewayClient, RouterClient, ScoringClient
from bench.common import start_stack
from services.common.config import cache_dir
from services.gateway.store import TMP_PREFIX, EpisodeStore
from tools.stack import supervisor
from tools.stack.artifacts import resolve_checkpoint
from tools.stack.config import StackConfig

ACT_INSTRUCTION = "pick up the black bowl and place it on the plate"
ABSTAIN_INSTRUCTION = "zq vex the lorn blicket under the far plinth"
DOWNSTREAMS = ("embedding", "scoring", "router", "policy")
BUNDLE_VERSION = 1
STORE_FS_BYTES = 8 * 1024 * 1024
POOL_SLACK = 2  # threads the gateway's server pool may add in a stop fault (see stop_downstream)


# ---- observations and the campaign's bundle --------------------------------------------------------------------


def observation(info: dict[str, Any], seed: int, instruction: str = ACT_INSTRUCTION) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "images": {
            cam: rng.integers(0, 256, (info["image_height"], info["image_width"], 3), dtype=np.uint8)
            for cam in info["cameras"]
        },
        "state": rng.normal(size=info["state_dim"]).astype(np.float32),
        "instruction": instruction,
    }


def fault_bundle(checkpoint: str, *, rows: int = 24) -> Path:
    """A real bundle (detector.calibrate) on the backbone's embeddings of random frames: ``ACT_INSTRUCTION``
    labelled success, ``ABSTAIN_INSTRUCTION`` failure. Built once per checkpoint under the cache."""
    from backbone import BackboneConfig, load_backbone
    from detector import DetectorSettings, TrainSettings, calibrate, load_dataset, save_dataset
    from tools.bootstrap import _backbone_info, _checkpoint_fingerprint

    key = hashlib.sha256(f"{BUNDLE_VERSION}|{rows}|{_checkpoint_fingerprint(Path(checkpoint))}".encode())
    out = cache_dir() / "faults" / key.hexdigest()[:16]
    if (out / "bundle" / "manifest.json").exists():
        return out / "bundle"
    from att_wire.observation import DecodedObservation

    backbone = load_backbone(BackboneConfig(checkpoint=checkpoint, device="cpu"))
    info = _backbone_info(backbone)
    info["cameras"] = tuple(info["cameras"])
    obs = [observation(info, i, ACT_INSTRUCTION) for i in range(rows)]
    obs += [observation(info, 1000 + i, ABSTAIN_INSTRUCTION) for i in range(rows)]
    z_vis, z_text = [], []
    for start in range(0, len(obs), 8):
        batch = [
            DecodedObservation(images=o["images"], state=o["state"], instruction=o["instruction"])
            for o in obs[start : start + 8]
        ]
        v, t = backbone.embed(batch)
        z_vis.append(np.asarray(v, np.float32))
        z_text.append(np.asarray(t, np.float32))
    tmp = Path(tempfile.mkdtemp(dir=cache_dir(), prefix=".faults-bundle-"))
    try:
        outcome = np.r_[np.ones(rows), np.zeros(rows)].astype(np.int8)
        dataset = save_dataset(
            tmp / "dataset.npz",
            z_vis=np.concatenate(z_vis),
            z_text=np.concatenate(z_text),
            outcome=outcome,
            episode_id=np.array([f"faults-{i}" for i in range(2 * rows)]),
            suite=np.array(["faults"] * (2 * rows)),
            variant=np.array(["act"] * rows + ["abstain"] * rows),
            meta={"backbone_id": str(info["backbone_id"]), "created_by": "bench/faults.py"},
        )
        bundle = calibrate(
            load_dataset(dataset),
            "gmm_fused",
            seed=0,
            detector_settings=DetectorSettings(pca_dim=8, n_init=1),
            train_settings=TrainSettings(max_epochs=60),
            evaluate=False,
        )
        bundle.save(tmp / "bundle")
        out.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(OSError):  # another builder won: use its copy
            tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out / "bundle"


# ---- the store's file system ----------------------------------------------------------------------------------


def can_mount() -> bool:
    return os.geteuid() == 0 and shutil.which("mount") is not None


class StoreFS:
    """Where the gateway's episode store lives: a small tmpfs of its own when mountable, else a directory."""

    def __init__(self, path: Path, *, mount: bool = True):
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        self.mounted = False
        if mount and can_mount():
            done = subprocess.run(
                ["mount", "-t", "tmpfs", "-o", f"size={STORE_FS_BYTES}", "tmpfs", str(path)],
                capture_output=True,
                text=True,
            )
            self.mounted = done.returncode == 0
        self.store = self.path / "episodes"

    @contextlib.contextmanager
    def full(self) -> Iterator[int]:
        """Fills the file system; yields the bytes left (0). Only on a tmpfs of its own."""
        if not self.mounted:
            raise RuntimeError("store-full: needs a file system of its own (a tmpfs: run as root)")
        filler = self.path / "filler"
        try:
            fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:  # unbuffered, so that nothing is left to flush (and fail) at close
                for size in (1 << 16, 512, 1):
                    with contextlib.suppress(OSError):
                        while True:
                            os.write(fd, b"\0" * size)
            finally:
                os.close(fd)
            yield shutil.disk_usage(self.path).free
        finally:
            filler.unlink(missing_ok=True)

    @contextlib.contextmanager
    def read_only(self) -> Iterator[str]:
        """Remounts the tmpfs read-only (EROFS), or chmods the directory where root is not needed to stop us."""
        if self.mounted:
            subprocess.run(["mount", "-o", "remount,ro", str(self.path)], check=True)
            try:
                yield "file system remounted read-only"
            finally:
                subprocess.run(["mount", "-o", "remount,rw", str(self.path)], check=True)
        elif os.geteuid() != 0:
            mode = self.store.stat().st_mode
            self.store.chmod(0o555)
            try:
                yield "store directory chmod 555"
            finally:
                self.store.chmod(mode)
        else:
            raise RuntimeError("store-read-only: root ignores chmod and this process cannot mount")

    def close(self) -> None:
        if self.mounted:
            subprocess.run(["umount", "-l", str(self.path)], capture_output=True)
            self.mounted = False


# ---- the campaign's stack -------------------------------------------------------------------------------------


def proc_counts(pid: int) -> tuple[int, int]:
    """(threads, open descriptors) of a process, from /proc."""
    return len(os.listdir(f"/proc/{pid}/task")), len(os.listdir(f"/proc/{pid}/fd"))


def proc_rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def bundle_root_supported() -> bool:
    """Whether scoring and router take ``--bundle-root`` (ReloadBundle then takes a name under it)."""
    from services.scoring.server import ScoringServiceConfig

    return "bundle_root" in {f.name for f in dataclasses.fields(ScoringServiceConfig)}


@dataclass
class Campaign:
    stack: supervisor.Stack
    fs: StoreFS
    bundle: Path
    bundle_root: Path
    info: dict[str, Any] = field(default_factory=dict)
    acting_seeds: list[int] = field(default_factory=list)
    acked: set[str] = field(default_factory=set)  # episode ids whose EndEpisode said recorded=true
    _seed: int = 0

    @property
    def run_dir(self) -> Path:
        return self.stack.run_dir

    def pid(self, name: str) -> int:
        return next(p.pid for p in supervisor.read_state(self.run_dir) if p.name == name)

    def target(self, name: str) -> str:
        return self.stack.target(name)

    def client(self, timeout_s: float = 60.0) -> GatewayClient:
        return GatewayClient(self.target("gateway"), timeout_s=timeout_s)

    def signal(self, name: str, sig: signal.Signals) -> int:
        pid = self.pid(name)
        os.kill(pid, sig)
        return pid

    def kill(self, name: str) -> int:
        pid = self.signal(name, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while supervisor._pid_alive(pid) and time.monotonic() < deadline:
            time.sleep(0.02)
        return pid

    def restart(self, name: str) -> None:
        supervisor.restart_service(name, self.run_dir, grace_s=5, timeout_s=600)

    def request_for_bundle(self, path: Path) -> str:
        """What ReloadBundle takes for a bundle directory: its name under the root once servers have one."""
        return str(path.relative_to(self.bundle_root)) if bundle_root_supported() else str(path)

    def next_observation(self, acting: bool = True) -> dict[str, Any]:
        if acting and self.acting_seeds:
            seed = self.acting_seeds[self._seed % len(self.acting_seeds)]
            self._seed += 1
            return observation(self.info, seed)
        self._seed += 1
        return observation(self.info, 5000 + self._seed, ACT_INSTRUCTION if acting else ABSTAIN_INSTRUCTION)

    def warm_up(self) -> None:
        """Finds observations that Act through the whole stack (the campaign needs recorded outcomes)."""
        with self.client() as client:
            self.info = client.backbone_info()
            for seed in range(40):
                start = client.start_episode(observation(self.info, seed), tags={"fault": "warm-up"})
                if start.acts:
                    self.acting_seeds.append(seed)
                    client.step(start.episode_id, observation(self.info, seed))
                self.end(client, start.episode_id, True)
                if len(self.acting_seeds) >= 4:
                    break
        if not self.acting_seeds:
            raise RuntimeError("no observation Acts on the campaign's bundle: nothing would be recorded")

    def open_acting(self, client: GatewayClient, tag: str) -> str:
        for _ in range(8):
            start = client.start_episode(self.next_observation(), tags={"fault": tag})
            if start.acts:
                return start.episode_id
            self.end(client, start.episode_id, True)
        raise RuntimeError(f"{tag}: no acting episode in 8 tries (the stack is not healthy)")

    def end(self, client: GatewayClient, episode_id: str, success: bool) -> Any:
        reply = client.end_episode(episode_id, success=success)
        if reply.recorded:
            self.acked.add(episode_id)
        return reply

    def stored_ids(self) -> set[str]:
        return {r["episode_id"] for r in EpisodeStore(self.fs.store).records()}

    def lost(self) -> int:
        return len(self.acked - self.stored_ids())


def start_campaign(run_dir: Path, *, progress: bool = False, mount: bool = True) -> Campaign:
    checkpoint = resolve_checkpoint(StackConfig())
    bundle = fault_bundle(checkpoint)
    bundle_root = run_dir / "bundles"
    shutil.copytree(bundle, bundle_root / "good")
    fs = StoreFS(run_dir / "store", mount=mount)
    extra: dict[str, list[str]] = {
        "gateway": [f"--episode-store={fs.store}", "--episode-ttl-s=3600"],
    }
    if bundle_root_supported():
        for name in ("scoring", "router"):
            extra.setdefault(name, []).append(f"--bundle-root={bundle_root}")
    try:
        stack = start_stack(
            run_dir / "stack",
            checkpoint,
            bundle_root / "good",
            progress=progress,
            startup_timeout_s=600,
            stop_grace_s=10,
            extra_args=extra,
            topology="separate",  # the campaign kills the policy on its own (kill-policy, stop-policy)
        )
    except BaseException:
        fs.close()
        raise
    campaign = Campaign(stack, fs, bundle_root / "good", bundle_root)
    try:
        campaign.warm_up()
    except BaseException:
        stop_campaign(campaign)
        raise
    return campaign


def stop_campaign(campaign: Campaign) -> None:
    with contextlib.suppress(Exception):
        for name in DOWNSTREAMS:  # a stopped process ignores SIGTERM until it is continued
            with contextlib.suppress(ProcessLookupError, StopIteration):
                campaign.signal(name, signal.SIGCONT)
    supervisor.stack_down(campaign.run_dir, grace_s=10)
    campaign.fs.close()


# ---- the faults -----------------------------------------------------------------------------------------------


@dataclass
class FaultResult:
    name: str
    saw: str  # what the clients saw
    lost: int
    checks: dict[str, bool]
    lost_what: str = ""

    @property
    def ok(self) -> bool:
        return all(self.checks.values()) and self.lost == 0


def _code(call: Callable[[], Any]) -> tuple[str, Any, float]:
    """(status code name or "OK", the answer, seconds)."""
    started = time.perf_counter()
    try:
        answer = call()
    except grpc.RpcError as exc:
        return exc.code().name, exc, time.perf_counter() - started
    return "OK", answer, time.perf_counter() - started


def kill_downstream(c: Campaign, name: str, *, deadline_s: float = 10.0) -> FaultResult:
    """SIGKILL ``name`` with episodes open, see the outage through the gateway, restart, see it recover."""
    gateway_pid = c.pid("gateway")
    checks: dict[str, bool] = {}
    with c.client(timeout_s=60) as client:
        open_ids = [c.open_acting(client, f"kill-{name}") for _ in range(3)]
        for episode_id in open_ids:
            client.step(episode_id, c.next_observation())
        c.kill(name)
        with c.client(timeout_s=deadline_s) as short:
            code, start, seconds = _code(lambda: short.start_episode(c.next_observation()))
        outage_start = f"Start {code} {getattr(start, 'decision', '')} in {seconds:.2f}s"
        checks["outage StartEpisode answers Abstain within its deadline"] = (
            code == "OK" and start.decision == "abstain" and seconds < deadline_s
        )
        if code == "OK":
            c.end(client, start.episode_id, True)
        saw = [outage_start]
        if name == "policy":
            code, err, _ = _code(lambda: client.step(open_ids[0], c.next_observation()))
            saw.append(f"Step {code}")
            checks["a Step whose policy died fails with UNAVAILABLE"] = code == "UNAVAILABLE"
            failed = client.end_episode(open_ids[0], success=True)
            checks["that episode ends unrecorded, saying why"] = (
                not failed.recorded and "policy" in failed.reason
            )
            open_ids = open_ids[1:]
        else:
            # The policy is up: the open episodes go on through the outage.
            codes = [_code(lambda e=e: client.step(e, c.next_observation()))[0] for e in open_ids]
            saw.append(f"open episodes' Steps {'/'.join(sorted(set(codes)))}")
            checks["open episodes go on during the outage"] = set(codes) == {"OK"}
        c.restart(name)
        codes = [_code(lambda e=e: client.step(e, c.next_observation()))[0] for e in open_ids]
        checks["open episodes go on after the restart"] = set(codes) == {"OK"}
        ends = [c.end(client, e, True) for e in open_ids]
        checks["their outcomes are recorded"] = all(e.recorded for e in ends)
        start = client.start_episode(c.next_observation(), tags={"fault": f"kill-{name}"})
        checks["a new episode acts after the restart"] = start.acts
        saw.append(f"after restart: {start.decision}")
        if start.acts:
            client.step(start.episode_id, c.next_observation())
        c.end(client, start.episode_id, True)
    checks["the gateway was not restarted"] = c.pid("gateway") == gateway_pid and supervisor._pid_alive(
        gateway_pid
    )
    return FaultResult(
        f"kill-{name}",
        "; ".join(saw),
        c.lost(),
        checks,
        "open episode of the dead policy (unrecorded, said so)" if name == "policy" else "",
    )


def stop_downstream(c: Campaign, name: str, *, deadline_s: float = 2.0, calls: int = 8) -> FaultResult:
    """SIGSTOP ``name``: calls through the gateway answer within their deadline; no thread or fd leak after."""
    gateway_pid = c.pid("gateway")
    checks: dict[str, bool] = {}
    with c.client(timeout_s=60) as client, c.client(timeout_s=deadline_s) as short:
        # The same concurrency once before counting, so the server's thread pool has grown to it already.
        def opened() -> list[str]:  # Steps need acting episodes, opened while the policy runs
            return [c.open_acting(client, f"stop-{name}") for _ in range(calls)] if name == "policy" else []

        def burst(ids: list[str]) -> tuple[list[tuple[str, Any, float]], list[str]]:

            def one(i: int) -> tuple[str, Any, float]:
                if name == "policy":
                    return _code(lambda: short.step(ids[i], c.next_observation()))
                return _code(lambda: short.start_episode(c.next_observation()))

            with ThreadPoolExecutor(calls) as pool:
                out = list(pool.map(one, range(calls)))
            return out, ids + [a.episode_id for code, a, _ in out if name != "policy" and code == "OK"]

        def end_all(ids: list[str]) -> None:
            for episode_id in ids:
                c.end(client, episode_id, True)

        end_all(burst(opened())[1])
        before = proc_counts(gateway_pid)
        ids = opened()
        pid = c.signal(name, signal.SIGSTOP)
        try:
            results, ids = burst(ids)
        finally:
            os.kill(pid, signal.SIGCONT)
        end_all(ids)
        codes = sorted(
            {r[0] if r[0] != "OK" else f"OK {r[1].decision}" for r in results if name != "policy"}
            | {r[0] for r in results if name == "policy"}
        )
        slowest = max(r[2] for r in results)
        checks[f"every call answered within its {deadline_s:g}s deadline"] = slowest < deadline_s
        if name == "policy":
            checks["Steps fail with DEADLINE_EXCEEDED"] = codes == ["DEADLINE_EXCEEDED"]
        else:
            checks["StartEpisode answers Abstain"] = codes == ["OK abstain"]
        # The hung calls the gateway made are settled once the peer runs again (or their own deadline passes).
        for _ in range(3):
            start = client.start_episode(c.next_observation(), tags={"fault": f"stop-{name}"})
            if start.acts:
                client.step(start.episode_id, c.next_observation())
            c.end(client, start.episode_id, True)
        checks["a new episode acts after SIGCONT"] = start.acts
        after = before
        for _ in range(50):  # threads of finished calls go back to the pool; give them a moment
            after = proc_counts(gateway_pid)
            if after[0] <= before[0] + POOL_SLACK and after[1] <= before[1]:
                break
            time.sleep(0.1)
        # A thread kept per hung call would show +calls; the server's pool may still add one or two when a reply
        # and the next request overlap (it grows to the highest concurrency seen, then stays).
        checks["no thread leak in the gateway"] = after[0] <= before[0] + POOL_SLACK
        checks["no descriptor leak in the gateway"] = after[1] <= before[1]
    saw = f"{calls} calls: {'/'.join(codes)}, slowest {slowest:.2f}s; gateway threads {before[0]}->{after[0]}, fds {before[1]}->{after[1]}"
    return FaultResult(f"stop-{name}", saw, c.lost(), checks)


def kill_gateway_in_end(c: Campaign, *, episodes: int = 12) -> FaultResult:
    """SIGKILL the gateway while EndEpisodes are in flight; restart it; check the store."""
    checks: dict[str, bool] = {}
    with c.client(timeout_s=60) as client:
        with ThreadPoolExecutor(4) as pool:
            ids = list(pool.map(lambda _: c.open_acting(client, "kill-gateway"), range(episodes)))
        first_ack = threading.Event()
        acked: list[str] = []
        codes: list[str] = []
        lock = threading.Lock()

        def end(episode_id: str) -> None:
            code, reply, _ = _code(lambda: client.end_episode(episode_id, success=True))
            with lock:
                codes.append(code)
                if code == "OK" and reply.recorded:
                    acked.append(episode_id)
            first_ack.set()

        threads = [threading.Thread(target=end, args=(e,)) for e in ids]
        for t in threads:
            t.start()
        first_ack.wait(30)
        c.kill("gateway")
        for t in threads:
            t.join(60)
    c.acked.update(acked)
    tmp_left = sorted(p.name for p in c.fs.store.glob(f"{TMP_PREFIX}*"))
    c.restart("gateway")
    partial = sorted(p.name for p in c.fs.store.glob(f"{TMP_PREFIX}*"))
    unreadable = []
    for shard in EpisodeStore(c.fs.store).shards():
        try:
            with np.load(shard, allow_pickle=False) as npz:
                _ = [npz[k] for k in npz.files]
        except Exception:  # noqa: BLE001 - any shard that does not load is partial
            unreadable.append(shard.name)
    stored = c.stored_ids()
    checks["no partial shard after the restart"] = not partial and not unreadable
    checks["every acknowledged outcome is stored"] = set(acked) <= stored
    in_flight = len(ids) - len(acked)
    with c.client() as client:
        start = client.start_episode(c.next_observation(), tags={"fault": "kill-gateway"})
        checks["the restarted gateway serves episodes"] = start.acts
        c.end(client, start.episode_id, True)
    saw = (
        f"{len(acked)}/{len(ids)} EndEpisode acknowledged before the kill, {in_flight} failed "
        f"({'/'.join(sorted(set(c for c in codes if c != 'OK'))) or '-'}); temp files at kill {len(tmp_left)}, "
        f"after restart {len(partial)}; {len(set(ids) & stored)} of the {len(ids)} stored"
    )
    return FaultResult(
        "kill-gateway-in-end",
        saw,
        c.lost(),
        checks,
        f"{in_flight} unacknowledged ends (robots saw the error)",
    )


def store_unwritable(c: Campaign, how: str) -> FaultResult:
    """The store's disk full or read-only: EndEpisode says recorded=false with the reason; nothing before is lost."""
    checks: dict[str, bool] = {}
    before = EpisodeStore(c.fs.store).shards()
    with c.client() as client:
        episode_id = c.open_acting(client, f"store-{how}")
        context = c.fs.full() if how == "full" else c.fs.read_only()
        with context as state:
            what = f"disk full ({state} bytes free)" if how == "full" else state
            reply = c.end(client, episode_id, True)
            readable = len(list(EpisodeStore(c.fs.store).records())) >= len(before)
        checks["EndEpisode says recorded=false"] = not reply.recorded
        checks["with the reason"] = "not recorded" in reply.reason
        checks["what was recorded before stays readable"] = readable
        # Once the disk is writable again, outcomes are recorded again.
        again = c.open_acting(client, f"store-{how}")
        checks["recorded again once writable"] = c.end(client, again, True).recorded
    tmp_left = list(c.fs.store.glob(f"{TMP_PREFIX}*"))
    checks["no partial shard"] = not tmp_left
    saw = f"{what}: EndEpisode recorded={reply.recorded} reason {reply.reason!r}"
    return FaultResult(f"store-{how}", saw, c.lost(), checks, "the one outcome, refused and said so")


def broken_bundle(c: Campaign, how: str) -> Path:
    out = c.bundle_root / f"broken-{how}"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(c.bundle, out)
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    target = out / "detectors.safetensors"
    if how in ("truncated", "truncated-rehashed"):
        data = target.read_bytes()
        target.write_bytes(data[: len(data) // 2])
    if how == "truncated-rehashed":
        digest = hashlib.sha256(target.read_bytes()).hexdigest()
        _set_checksum(manifest, target.name, digest, target.stat().st_size)
    if how == "checksum":
        _set_checksum(manifest, target.name, "0" * 64, None)
    manifest_path.write_text(json.dumps(manifest, indent=2))
    return out


def _set_checksum(manifest: Any, name: str, digest: str, size: int | None) -> None:
    """Finds the file's checksum entry wherever the manifest keeps it."""
    if isinstance(manifest, dict):
        if name in manifest and isinstance(manifest[name], dict) and "sha256" in manifest[name]:
            manifest[name]["sha256"] = digest
            if size is not None and "bytes" in manifest[name]:
                manifest[name]["bytes"] = size
        for value in manifest.values():
            _set_checksum(value, name, digest, size)


def reload_broken(c: Campaign, how: str, *, workers: int = 3) -> FaultResult:
    """ReloadBundle of a broken bundle on scoring and router while episodes start: refused, old bundle serves."""
    checks: dict[str, bool] = {}
    path = broken_bundle(c, how)
    request = c.request_for_bundle(path)
    with ScoringClient(c.target("scoring"), timeout_s=30) as scoring:
        old_id = scoring.bundle_info().bundle_id
    stop = threading.Event()
    seen: list[tuple[str, str]] = []

    def traffic() -> None:
        with c.client(timeout_s=60) as client:
            while not stop.is_set():
                code, start, _ = _code(lambda: client.start_episode(c.next_observation()))
                seen.append((code, start.bundle_id if code == "OK" else ""))
                if code == "OK":
                    c.end(client, start.episode_id, True)

    threads = [threading.Thread(target=traffic) for _ in range(workers)]
    for t in threads:
        t.start()
    refusals = {}
    try:
        for name, client_type in (("scoring", ScoringClient), ("router", RouterClient)):
            with client_type(c.target(name), timeout_s=30) as admin:
                code, err, _ = _code(lambda a=admin: a.reload_bundle(request))
                refusals[name] = code
                checks[f"{name} refuses it (not INTERNAL/UNKNOWN)"] = code in (
                    "FAILED_PRECONDITION",
                    "INVALID_ARGUMENT",
                    "NOT_FOUND",
                )
                checks[f"{name} keeps the old bundle"] = admin.bundle_info().bundle_id == old_id
        deadline = time.monotonic() + 30
        while len(seen) < 2 * workers and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        for t in threads:
            t.join(120)
    with c.client() as client:
        start = client.start_episode(c.next_observation())
        seen.append(("OK", start.bundle_id))
        c.end(client, start.episode_id, True)
    checks["every StartEpisode meanwhile and after answered"] = bool(seen) and all(
        code == "OK" for code, _ in seen
    )
    checks["all on the old bundle"] = all(bundle == old_id for _, bundle in seen)
    saw = (
        f"refused: scoring {refusals.get('scoring')}, router {refusals.get('router')}; {len(seen)} StartEpisodes all on {old_id[:12]}"
        if checks["all on the old bundle"]
        else f"refused {refusals}; bundles seen {sorted({b for _, b in seen})}"
    )
    return FaultResult(f"reload-{how}", saw, c.lost(), checks)


FAULTS: dict[str, Callable[[Campaign], FaultResult]] = {
    **{
        f"reload-{h}": (lambda c, h=h: reload_broken(c, h))
        for h in ("truncated", "checksum", "truncated-rehashed")
    },
    **{f"stop-{n}": (lambda c, n=n: stop_downstream(c, n)) for n in ("embedding", "router", "policy")},
    **{f"kill-{n}": (lambda c, n=n: kill_downstream(c, n)) for n in DOWNSTREAMS},
    "kill-gateway-in-end": kill_gateway_in_end,
    "store-full": lambda c: store_unwritable(c, "full"),
    "store-read-only": lambda c: store_unwritable(c, "read-only"),
}


def run_faults(c: Campaign, names: Sequence[str]) -> list[FaultResult]:
    results = []
    for name in names:
        print(f"[faults] {name} ...", file=sys.stderr, flush=True)
        try:
            results.append(FAULTS[name](c))
        except Exception as exc:  # noqa: BLE001 - a fault that breaks the campaign is a failed fault, reported
            results.append(
                FaultResult(name, f"campaign error: {type(exc).__name__}: {exc}", c.lost(), {"ran": False})
            )
        print(f"[faults] {name}: {'ok' if results[-1].ok else 'NOT OK'}", file=sys.stderr, flush=True)
    return results


def table(results: Sequence[FaultResult]) -> str:
    lines = [f"{'fault':<26} {'ok':<4} {'lost':>4}  what the clients saw", "-" * 110]
    for r in results:
        lines.append(f"{r.name:<26} {'yes' if r.ok else 'NO':<4} {r.lost:>4}  {r.saw}")
        if r.lost_what:
            lines.append(f"{'':<37}not lost, by design: {r.lost_what}")
        for check, passed in r.checks.items():
            if not passed:
                lines.append(f"{'':<37}FAILED: {check}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--only", default="", help="comma-separated faults (default all): " + ", ".join(FAULTS)
    )
    parser.add_argument("--keep-run-dir", action="store_true", help="keep logs and the store")
    args = parser.parse_args(argv)
    names = [n for n in args.only.split(",") if n] or list(FAULTS)
    unknown = [n for n in names if n not in FAULTS]
    if unknown:
        parser.error(f"--only: unknown faults {unknown}; known: {', '.join(FAULTS)}")
    if not can_mount():
        names = [n for n in names if n != "store-full" and (n != "store-read-only" or os.geteuid() != 0)]
        print(
            "[faults] cannot mount a tmpfs here: store-full (and, as root, store-read-only) not run",
            file=sys.stderr,
        )
    run_dir = Path(tempfile.mkdtemp(prefix="att-faults-"))
    started = time.monotonic()
    campaign = start_campaign(run_dir, progress=True)
    print(
        f"[faults] stack up and warmed in {time.monotonic() - started:.0f}s, run dir {run_dir}",
        file=sys.stderr,
    )
    try:
        results = run_faults(campaign, names)
        lost = campaign.lost()
    finally:
        stop_campaign(campaign)
        if not args.keep_run_dir:
            shutil.rmtree(run_dir, ignore_errors=True)
    print(table(results))
    print(
        f"acknowledged recorded outcomes {len(campaign.acked)}, missing from the store {lost}; {time.monotonic() - started:.0f}s in all"
    )
    print(json.dumps({"faults": [{"name": r.name, "ok": r.ok, "lost": r.lost} for r in results]}))
    return 0 if all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
