"""Where the gateway Step's second hop goes: Step against a direct PredictChunk on raw 480x640 frames (two cameras),
with every server in this process (as bench_vs_lerobot runs them) and with one server per process (the policy
service, `python -m services.policy`, in one; the gateway with its synthetic routing peers in another; the client
here), the requests alternating between all of them in one run.

Each Step row splits its round trip with the gateway's own timings (StepResponse.timings): the gateway's time
inside its PredictChunk call, the rest of the gateway's work, and the client <-> gateway transport. The processes
run twice, once with glibc's malloc as it comes and once with ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_``
raised above a message's size: by default every buffer of a megabyte or more is a fresh mmap, each of its pages
faulted in on first write, which makes serializing 1.8 MB cost ~3.5 ms instead of ~0.2 ms.

    .venv/bin/python -m bench.bench_hop [--size 480x640] [--requests 20]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from att_wire.client import GatewayClient, PolicyClient  # noqa: E402
from att_wire.observation import observation_to_proto  # noqa: E402
from att_wire.options import to_argv  # noqa: E402
from att_wire.pb import gateway_pb2, policy_pb2, tensor_pb2  # noqa: E402
from backbone import BackboneConfig  # noqa: E402
from bench.bench_vs_lerobot import checkpoint_for, gateway_chain, observations, our_servers  # noqa: E402
from services.common.config import cache_dir  # noqa: E402
from services.common.server import ServerConfig  # noqa: E402
from services.policy.server import PolicyServiceConfig  # noqa: E402
from testing.checkpoints import tiny_smolvla_checkpoint  # noqa: E402
from tools.stack.config import free_port  # noqa: E402

# Above any message here: big buffers come from the heap and stay there, instead of a fresh mmap each time.
LARGE_BUFFERS_ON_THE_HEAP = {
    "MALLOC_MMAP_THRESHOLD_": str(64 << 20),
    "MALLOC_TRIM_THRESHOLD_": str(256 << 20),
}


@contextlib.contextmanager
def separate_processes(
    checkpoint: Path, size: tuple[int, int], env: dict[str, str]
) -> Iterator[tuple[str, str]]:
    """The policy service in a process of its own and the gateway (with its peers) in another: their targets."""
    port = free_port()
    config = PolicyServiceConfig(
        backbone=BackboneConfig(checkpoint=str(checkpoint)), server=ServerConfig(port=port)
    )
    environ = os.environ | env
    procs: list[subprocess.Popen[str]] = []
    try:
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "services.policy", *to_argv(config)],
                env=environ,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )
        policy_target = f"127.0.0.1:{port}"
        with PolicyClient(policy_target) as probe:  # waits until it loaded the checkpoint and serves
            probe.stub.GetBackboneInfo(tensor_pb2.GetBackboneInfoRequest(), timeout=180, wait_for_ready=True)
        gateway = subprocess.Popen(
            [sys.executable, "-m", "bench.bench_hop", "--serve-gateway", "--policy-target", policy_target]
            + ["--size", f"{size[0]}x{size[1]}"],
            env=environ,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        procs.append(gateway)
        assert gateway.stdout is not None
        gateway_target = gateway.stdout.readline().strip()
        assert gateway_target, "the gateway process exited before it served"
        yield policy_target, gateway_target
    finally:
        for proc in reversed(procs):  # our own children, by their pids
            if proc.stdin is not None:
                proc.stdin.close()  # the gateway process stops its chain at end of input
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def serve_gateway(size: tuple[int, int], policy_target: str) -> int:
    """The child of separate_processes: prints the gateway's target, serves until its input ends."""
    chain = gateway_chain(size, policy_target)
    try:
        print(chain.target, flush=True)
        sys.stdin.read()
    finally:
        chain.stop()
    return 0


class Calls:
    """PredictChunk and Step on raw frames over one pair of targets; Step also keeps the gateway's timings."""

    def __init__(self, policy_target: str, gateway_target: str, first: Any) -> None:
        self.policy = PolicyClient(policy_target, timeout_s=60)
        self.gateway = GatewayClient(gateway_target, timeout_s=60)
        start = self.gateway.start_episode(first.as_dict())
        assert start.acts, start.reason
        self.episode_id = start.episode_id
        self.step_timings: list[tuple[float, float]] = []  # (policy call, gateway total) seconds

    def predict(self, obs: Any) -> None:
        request = policy_pb2.PredictChunkRequest(episode_id="hop")
        observation_to_proto(obs.images, obs.state, obs.instruction, out=request.observation)
        self.policy.stub.PredictChunk(request, timeout=60)

    def step(self, obs: Any) -> None:
        request = gateway_pb2.StepRequest(episode_id=self.episode_id)
        observation_to_proto(obs.images, obs.state, obs.instruction, out=request.observation)
        response = self.gateway.stub.Step(request, timeout=60)
        self.step_timings.append((response.timings.policy_seconds, response.timings.total_seconds))

    def close(self) -> None:
        self.gateway.end_episode(self.episode_id, success=False)
        self.policy.close()
        self.gateway.close()


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", default="480x640", help="camera frame size HxW")
    parser.add_argument("--requests", type=int, default=20, help="requests per setup and call")
    parser.add_argument("--serve-gateway", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--policy-target", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    h, w = (int(x) for x in args.size.split("x"))
    size = (h, w)
    if args.serve_gateway:
        return serve_gateway(size, args.policy_target)
    import torch

    torch.set_num_threads(1)
    source = tiny_smolvla_checkpoint(cache_dir() / "checkpoints")
    obs = observations(size, args.requests)
    setups: dict[str, Calls] = {}
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        checkpoint = checkpoint_for(source, size, Path(tmp))
        ours = stack.enter_context(our_servers(checkpoint, size))
        setups["one process"] = Calls(ours.policy_target, ours.gateway_target, obs[0])
        for name, env in (
            ("a process each", {}),
            ("a process each, big buffers on the heap", LARGE_BUFFERS_ON_THE_HEAP),
        ):
            setups[name] = Calls(*stack.enter_context(separate_processes(checkpoint, size, env)), obs[0])
        for calls in setups.values():
            stack.callback(calls.close)
        fns: dict[tuple[str, str], Callable[[Any], None]] = {}
        for name, calls in setups.items():
            fns[(name, "PredictChunk")] = calls.predict
            fns[(name, "Step")] = calls.step
        for fn in fns.values():  # warm-up, not counted
            fn(obs[0])
        for calls in setups.values():
            calls.step_timings.clear()
        times: dict[tuple[str, str], list[float]] = {key: [] for key in fns}
        keys = list(fns)
        for i, o in enumerate(obs):
            k = i % len(keys)
            for key in keys[k:] + keys[:k]:  # the order rotates: none always goes first
                t = time.perf_counter()
                fns[key](o)
                times[key].append(time.perf_counter() - t)
    rows = []
    print(
        f"\n### Step against PredictChunk, raw {h}x{w}, two cameras, {args.requests} requests each (medians, ms)\n"
    )
    print(
        "| setup | PredictChunk | Step | Step - PredictChunk (paired) | gateway's PredictChunk call | rest of the gateway "
        "| client <-> gateway |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, calls in setups.items():
        predict = 1e3 * statistics.median(times[(name, "PredictChunk")])
        step = 1e3 * statistics.median(times[(name, "Step")])
        paired = 1e3 * statistics.median(
            s - p for s, p in zip(times[(name, "Step")], times[(name, "PredictChunk")], strict=True)
        )
        inner = 1e3 * statistics.median(p for p, _ in calls.step_timings)
        total = 1e3 * statistics.median(t for _, t in calls.step_timings)
        print(
            f"| {name} | {predict:.2f} | {step:.2f} | {paired:+.2f} | {inner:.2f} | {total - inner:.2f} "
            f"| {step - total:.2f} |"
        )
        rows.append(
            {
                "setup": name,
                "predict_chunk_ms": round(predict, 2),
                "step_ms": round(step, 2),
                "step_minus_predict_chunk_ms": round(paired, 2),
                "gateway_policy_call_ms": round(inner, 2),
                "gateway_total_ms": round(total, 2),
            }
        )
    print(json.dumps({"results": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
