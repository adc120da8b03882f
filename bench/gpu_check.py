"""The GPU check: every GPU figure of the project in one run, on one CUDA GPU, offline (bench/gpu_check.sh).

Sections, each written to the JSON file as soon as it is done (a run cut short keeps what it measured):

1. ``device``: torch sees the GPU (exit 2 with the reason otherwise, before anything else runs);
2. ``tests``: the test suite's ``gpu``-marked tests (``pytest -m gpu``) pass;
3. ``latency``: full-size SmolVLA (SmolVLM2-500M architecture, random weights, built here offline), VLM in
   float32 and in bfloat16: vision pass per image, text pass, one chunk, time to first action without routing,
   with routing on the shared vision pass and on separate passes (bench/bench_backbone.py's measurements);
   the routing overhead stands against the paper's +523 ms (Act, RTX Quadro 6000);
4. ``stack``: the local stack (`att stack up`, one process per service) with embedding and policy on the GPU:
   StartEpisode and Step p50 / p99 through the gateway, and their non-model overhead (StartEpisode against the
   in-process Embed + PredictChunk on separate vision passes of section 3, which is the model work of the stack's
   separate embedding and policy processes; Step against a direct PredictChunk to the policy service);
5. ``memory``: peak GPU memory of Embedding + Policy in one process (one model) and in two (one model each);
6. ``frames``: a 480x640 JPEG (q90) camera frame decoded on the GPU (backbone.decode_frame_on, nvJPEG) equals
   the CPU's decode (Pillow) within GPU_JPEG_MAX_LEVELS / GPU_JPEG_MEAN_LEVELS grey levels, and both decodes'
   medians; without CUDA (the dry run) only the CPU decode is timed and the GPU half says why it did not run.

``--device cpu --dry-run`` runs the same code on the tiny SmolVLA with few repeats (tests/test_gpu.py runs it
on the CPU): only the figures differ.

    .venv/bin/python -m bench.gpu_check --out gpu_check.json [--budget-s 420] [--device cuda] [--dry-run]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np  # noqa: E402

from bench import bench_backbone, bench_gateway  # noqa: E402
from bench.common import latency_summary, start_stack  # noqa: E402

PAPER_ACT_TTFA_OVERHEAD_MS = 523.0  # Section IV-C, SmolVLA and pi0 on an RTX Quadro 6000
DTYPES = ("float32", "bfloat16")
# nvJPEG against libjpeg-turbo (Pillow) on one frame: IDCT rounding and chroma upsampling differ by a few levels.
GPU_JPEG_MAX_LEVELS = 24.0
GPU_JPEG_MEAN_LEVELS = 1.0


class HardTimeout(Exception):
    """bench/gpu_check.sh's timeout sent SIGTERM: the section in progress fails, the table is still written."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise HardTimeout("stopped by the hard timeout (SIGTERM)")


class Check:
    """The JSON result, rewritten after every section, and the time budget the sections share."""

    def __init__(self, out: Path, budget_s: float, args: argparse.Namespace) -> None:
        self.out = out
        self.started = time.monotonic()
        self.budget_s = budget_s
        self.result: dict[str, Any] = {
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "device": args.device,
            "dry_run": args.dry_run,
            "budget_s": budget_s,
            "paper_act_ttfa_overhead_ms": PAPER_ACT_TTFA_OVERHEAD_MS,
            "sections": {},
        }
        self.failed: list[str] = []
        self.write()

    def elapsed(self) -> float:
        return time.monotonic() - self.started

    def write(self) -> None:
        self.result["elapsed_s"] = round(self.elapsed(), 1)
        self.result["failed"] = self.failed
        self.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.result, indent=2, default=float) + "\n")
        os.replace(tmp, self.out)

    def section(self, name: str, needs_s: float, fn: Callable[[], dict[str, Any]]) -> dict[str, Any] | None:
        """Runs ``fn`` unless fewer than ``needs_s`` seconds of the budget are left; records what happened."""
        left = self.budget_s - self.elapsed()
        if left < needs_s:
            entry: dict[str, Any] = {"status": "skipped", "reason": f"{left:.0f} s of the budget left"}
            self.failed.append(name)
        else:
            t0 = time.monotonic()
            print(f"[gpu_check {self.elapsed():5.0f} s] {name} ...", flush=True)
            try:
                entry = {"status": "ok", **fn()}
            except HardTimeout as exc:
                entry = {"status": "failed", "error": str(exc)}
                self.budget_s = 0.0  # nothing more starts
            except Exception as exc:  # noqa: BLE001 - recorded, the other sections still run
                entry = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
            entry["seconds"] = round(time.monotonic() - t0, 1)
            if entry["status"] != "ok":
                self.failed.append(name)
        self.result["sections"][name] = entry
        self.write()
        print(f"[gpu_check {self.elapsed():5.0f} s] {name}: {entry['status']}", flush=True)
        return entry if entry["status"] == "ok" else None


def device_section(device: str) -> dict[str, Any]:
    """What torch sees; raises ValueError with the reason if ``device`` is not usable here."""
    import torch

    from backbone import check_device

    check_device(device)
    out: dict[str, Any] = {"torch": torch.__version__, "torch_cuda": torch.version.cuda}
    if device.startswith("cuda"):
        props = torch.cuda.get_device_properties(torch.device(device))
        out |= {
            "gpu": props.name,
            "gpu_memory_gib": round(props.total_memory / 2**30, 1),
            "capability": f"{props.major}.{props.minor}",
            "bf16_supported": torch.cuda.is_bf16_supported(),
        }
    return out


def tests_section(out_dir: Path, require_run: bool) -> dict[str, Any]:
    """``pytest -m gpu``: ok if none failed and, with ``require_run`` (on CUDA), none was skipped."""
    junit = out_dir / "gpu_tests.xml"
    cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "-m", "gpu", f"--junitxml={junit}"]
    proc = subprocess.run(
        [*cmd, "tests/test_gpu.py"], cwd=ROOT, capture_output=True, text=True, timeout=300, check=False
    )
    suite = ET.parse(junit).getroot()  # noqa: S314  the junit file pytest just wrote here
    suite = suite.find("testsuite") if suite.tag == "testsuites" else suite
    assert suite is not None
    counts = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
    counts["passed"] = counts["tests"] - counts["failures"] - counts["errors"] - counts["skipped"]
    tail = proc.stdout.strip().splitlines()[-3:]
    if counts["failures"] or counts["errors"] or not counts["tests"]:
        raise AssertionError(f"gpu-marked tests: {counts}; {' / '.join(tail)}")
    if require_run and (counts["skipped"] or not counts["passed"]):
        raise AssertionError(f"gpu-marked tests did not all run on the GPU: {counts}; {' / '.join(tail)}")
    return {"returncode": proc.returncode, **counts, "tail": tail}


def latency_section(checkpoint: str, device: str, repeats: int, think_tokens: int) -> dict[str, Any]:
    rows = {}
    for dtype in DTYPES:
        row = bench_backbone.latency(checkpoint, dtype, repeats, think_tokens, device)
        row["think_tokens"] = think_tokens
        row["vision_per_image_s"] = row["vision_s"] / row["cameras"]
        row["overhead_shared_ms"] = (row["ttfa_routed_shared_s"] - row["ttfa_no_routing_s"]) * 1e3
        row["overhead_separate_ms"] = (row["ttfa_routed_separate_s"] - row["ttfa_no_routing_s"]) * 1e3
        row["overhead_shared_vs_paper"] = row["overhead_shared_ms"] / PAPER_ACT_TTFA_OVERHEAD_MS
        rows[dtype] = row
        _free(device)
    return {"checkpoint": checkpoint, "repeats": repeats, "rows": rows}


def _free(device: str) -> None:
    import gc

    import torch

    gc.collect()
    if device.startswith("cuda"):
        torch.cuda.empty_cache()


def stack_section(
    checkpoint: str, device: str, episodes: int, steps: int, warmup: int, model_ttfa_s: float | None
) -> dict[str, Any]:
    """The local stack's five processes, embedding and policy on ``device`` (VLM float32), on a bundle fitted
    around the benchmark observation's embeddings (testing.synthetic.bundle_around) so that it Acts."""
    from att_wire.client import GatewayClient, PolicyClient
    from backbone import BackboneConfig, load_backbone
    from testing.synthetic import bundle_around
    from tools.stack import supervisor
    from tools.stack.config import SERVICE_NAMES

    with tempfile.TemporaryDirectory(prefix="gpu-check-stack-") as tmp:
        backbone = load_backbone(BackboneConfig(checkpoint=checkpoint, device=device))
        size = backbone.info.image_height
        decoded = bench_backbone._observation(size=size)
        z_vis, z_text = backbone.embed([decoded])
        bundle = bundle_around(Path(tmp) / "bundle", backbone.info.backbone_id, z_vis, z_text)
        del backbone
        _free(device)
        t0 = time.perf_counter()
        stack = start_stack(
            Path(tmp) / "run",
            checkpoint,
            bundle,
            device=device,
            startup_timeout_s=240.0,
            topology="separate",  # its figures compare against separate vision passes (section 3)
        )
        up_s = time.perf_counter() - t0
        target = {name: stack.target(name) for name in SERVICE_NAMES}
        observation = {"images": decoded.images, "state": decoded.state, "instruction": decoded.instruction}
        gateway = GatewayClient(target["gateway"], timeout_s=120)
        policy = PolicyClient(target["policy"], timeout_s=120)
        try:
            starts, stages = bench_gateway.start_episode_latencies(gateway, observation, episodes, warmup)
            episode = gateway.start_episode(observation)
            for _ in range(warmup):
                gateway.step(episode.episode_id, observation)
                policy.predict_chunk("direct", observation)
            step_s, direct_s = [], []
            for _ in range(steps):  # interleaved: both sides see the same GPU and host state
                t = time.perf_counter()
                gateway.step(episode.episode_id, observation)
                step_s.append(time.perf_counter() - t)
                t = time.perf_counter()
                policy.predict_chunk("direct", observation)
                direct_s.append(time.perf_counter() - t)
            gateway.end_episode(episode.episode_id, True)
        finally:
            gateway.close()
            policy.close()
            supervisor.stack_down(stack.run_dir, grace_s=20.0)
    start = latency_summary(starts)
    out: dict[str, Any] = {
        "up_s": up_s,
        "episodes": episodes,
        "steps": steps,
        "start_episode": start,
        "gateway_stages_p50_ms": {k: float(np.median(v)) * 1e3 for k, v in stages.items()},
        "step": latency_summary(step_s),
        "predict_chunk_direct": latency_summary(direct_s),
        "step_overhead_p50_ms": (float(np.median(step_s)) - float(np.median(direct_s))) * 1e3,
    }
    if model_ttfa_s is not None:  # in-process Embed + PredictChunk on separate vision passes, float32
        out["start_overhead_p50_ms"] = start["p50_ms"] - model_ttfa_s * 1e3
    return out


def memory_section(checkpoint: str, device: str) -> dict[str, Any]:
    return bench_backbone.peak_rss(checkpoint, "float32", threads=1, device=device)


def frames_section(device: str, repeats: int) -> dict[str, Any]:
    """GPU JPEG decode against the CPU's: the largest and mean difference in grey levels, and medians."""
    from att_wire.frames import FrameEncoding, encode_frame
    from backbone import decode_frame_on
    from bench.bench_frames import HEIGHT, WIDTH, synthetic_frame

    cam = encode_frame(synthetic_frame(0, HEIGHT, WIDTH), FrameEncoding("jpeg", 90))
    out: dict[str, Any] = {
        "frame": f"{HEIGHT}x{WIDTH} synthetic, Pillow JPEG q90",
        "jpeg_bytes": len(cam.jpeg),
    }
    on_cpu = decode_frame_on(cam, "frame", "cpu")
    out["cpu_decode_ms"] = (
        bench_backbone._median_s(lambda: decode_frame_on(cam, "frame", "cpu"), repeats) * 1e3
    )
    if not device.startswith("cuda"):
        out["gpu"] = f"not run: --device {device} (needs CUDA)"
        return out
    decode_frame_on(cam, "frame", device)  # nvJPEG's first call sets up its handle
    on_gpu = decode_frame_on(cam, "frame", device)
    diff = (on_gpu.cpu() - on_cpu).abs() * 255.0
    out["max_diff_levels"], out["mean_diff_levels"] = float(diff.max()), float(diff.mean())
    out["gpu_decode_ms"] = (
        bench_backbone._median_s(lambda: decode_frame_on(cam, "frame", device), repeats, device) * 1e3
    )
    out["gpu"] = "ran"
    if out["max_diff_levels"] > GPU_JPEG_MAX_LEVELS or out["mean_diff_levels"] > GPU_JPEG_MEAN_LEVELS:
        raise AssertionError(
            f"GPU JPEG decode differs from the CPU's by {out['max_diff_levels']:.1f} grey levels at most, "
            f"{out['mean_diff_levels']:.2f} on average (allowed {GPU_JPEG_MAX_LEVELS}, {GPU_JPEG_MEAN_LEVELS})"
        )
    return out


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} ms"


def table(result: dict[str, Any]) -> str:
    """One markdown table of every figure measured (what the README's GPU subsection takes)."""
    sections = result["sections"]
    dev = sections.get("device", {})
    lines = [
        f"GPU check on {dev.get('gpu', result['device'])} (torch {dev.get('torch', '?')}, CUDA "
        f"{dev.get('torch_cuda', '?')}){' DRY RUN: tiny SmolVLA' if result['dry_run'] else ''}; "
        f"{result['elapsed_s']:.0f} s",
        "",
        "| figure | value |",
        "| --- | --- |",
    ]
    for name, entry in sections.items():
        if entry["status"] != "ok":
            lines.append(
                f"| {name} | {entry['status'].upper()}: {entry.get('error') or entry.get('reason')} |"
            )
    tests = sections.get("tests", {})
    if tests.get("status") == "ok":
        lines.append(
            f"| gpu-marked tests | {tests['passed']} passed, {tests['failures'] + tests['errors']} failed, "
            f"{tests['skipped']} skipped |"
        )
    for dtype, r in sections.get("latency", {}).get("rows", {}).items():
        lines += [
            f"| {dtype}: vision pass per image | {_ms(r['vision_per_image_s'] * 1e3)} |",
            f"| {dtype}: text pass | {_ms(r['text_s'] * 1e3)} |",
            f"| {dtype}: one chunk = TTFA without routing | {_ms(r['chunk_s'] * 1e3)} |",
            f"| {dtype}: TTFA routed, vision pass shared | {_ms(r['ttfa_routed_shared_s'] * 1e3)} "
            f"({r['overhead_shared_ms']:+.1f} ms, {r['overhead_shared_pct']:+.1f}%; "
            f"{r['overhead_shared_vs_paper']:.2f}x the paper's +{PAPER_ACT_TTFA_OVERHEAD_MS:.0f} ms) |",
            f"| {dtype}: TTFA routed, separate vision passes | {_ms(r['ttfa_routed_separate_s'] * 1e3)} "
            f"({r['overhead_separate_ms']:+.1f} ms) |",
            f"| {dtype}: Think ({r.get('think_tokens', '?')} tokens max) | {_ms(r['think_s'] * 1e3)} |",
        ]
    st = sections.get("stack", {})
    if st.get("status") == "ok":
        s, p, d = st["start_episode"], st["step"], st["predict_chunk_direct"]
        lines += [
            f"| stack StartEpisode p50 / p99 | {_ms(s['p50_ms'])} / {_ms(s['p99_ms'])} (n={s['n']}) |",
            f"| stack StartEpisode non-model overhead (p50 - in-process float32 TTFA, separate vision passes) | "
            f"{_ms(st.get('start_overhead_p50_ms'))} |",
            f"| stack Step p50 / p99 | {_ms(p['p50_ms'])} / {_ms(p['p99_ms'])} (n={p['n']}) |",
            f"| direct PredictChunk p50 / p99 | {_ms(d['p50_ms'])} / {_ms(d['p99_ms'])} |",
            f"| stack Step non-model overhead (p50 - direct p50) | {_ms(st['step_overhead_p50_ms'])} |",
        ]
    mem = sections.get("memory", {})
    if mem.get("status") == "ok":
        key = "gpu_mib" if "one_process_gpu_mib" in mem else "mib"
        what = "peak GPU memory (allocated)" if key == "gpu_mib" else "peak RSS (no GPU)"
        lines += [
            f"| {what}, Embedding + Policy in one process | {mem[f'one_process_{key}']:.0f} MiB |",
            f"| {what}, in two processes | {mem[f'two_processes_{key}']:.0f} MiB "
            f"({mem[f'embedding_process_{key}']:.0f} + {mem[f'policy_process_{key}']:.0f}) |",
        ]
    fr = sections.get("frames", {})
    if fr.get("status") == "ok":
        gpu = (
            f"GPU {_ms(fr['gpu_decode_ms'])} (max {fr['max_diff_levels']:.1f}, mean {fr['mean_diff_levels']:.2f} "
            "grey levels from the CPU's)"
            if fr["gpu"] == "ran"
            else f"GPU {fr['gpu']}"
        )
        lines.append(f"| JPEG decode, {fr['frame']} | CPU {_ms(fr['cpu_decode_ms'])}; {gpu} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", default="gpu_check.json", help="JSON result file (the table goes beside, .md)"
    )
    parser.add_argument("--device", default="cuda", help="torch device (cpu only with --dry-run)")
    parser.add_argument(
        "--dry-run", action="store_true", help="tiny SmolVLA, few repeats: the code paths, not the figures"
    )
    parser.add_argument("--budget-s", type=float, default=420.0, help="skip sections that would not fit")
    parser.add_argument("--repeats", type=int, default=None, help="runs per latency figure (median)")
    parser.add_argument("--episodes", type=int, default=None, help="StartEpisodes measured on the stack")
    parser.add_argument("--steps", type=int, default=None, help="Steps (and direct PredictChunks) measured")
    parser.add_argument("--skip-tests", action="store_true", help="leave out the gpu-marked tests")
    args = parser.parse_args(argv)
    if args.device == "cpu" and not args.dry_run:
        parser.error("--device cpu measures nothing for the GPU: use it with --dry-run")
    repeats = args.repeats or (2 if args.dry_run else 10)
    episodes = args.episodes or (5 if args.dry_run else 50)
    steps = args.steps or (5 if args.dry_run else 50)
    warmup = 1 if args.dry_run else 5
    think_tokens = 4 if args.dry_run else 32

    out = Path(args.out).resolve()
    signal.signal(signal.SIGTERM, _on_sigterm)
    check = Check(out, args.budget_s, args)
    # 1. Nothing else runs unless the device is there: a CPU fallback would measure the wrong machine.
    if check.section("device", 0, lambda: device_section(args.device)) is None:
        print(f"FAIL: {check.result['sections']['device']['error']}", file=sys.stderr)
        return 2
    import torch

    # The dry run shares a small CPU with the stack's processes; on the GPU machine a few threads feed the GPU.
    torch.set_num_threads(1 if args.device == "cpu" else min(4, os.cpu_count() or 1))
    from services.common.config import cache_dir
    from testing.checkpoints import cached_checkpoint

    if not args.skip_tests:
        check.section("tests", 60, lambda: tests_section(out.parent, args.device != "cpu"))
    kind = "tiny_smolvla" if args.dry_run else "full_smolvla"
    built = check.section(
        "checkpoint", 60, lambda: {"path": str(cached_checkpoint(kind, cache_dir() / "checkpoints"))}
    )
    if built is not None:
        checkpoint = built["path"]
        lat = check.section(
            "latency", 90, lambda: latency_section(checkpoint, args.device, repeats, think_tokens)
        )
        # The stack's embedding and policy are two processes: each runs its own vision pass.
        ttfa = lat["rows"]["float32"]["ttfa_routed_separate_s"] if lat else None
        check.section(
            "stack",
            90,
            lambda: stack_section(checkpoint, args.device, episodes, steps, warmup, ttfa),
        )
        check.section("memory", 60, lambda: memory_section(checkpoint, args.device))
    check.section("frames", 20, lambda: frames_section(args.device, 20 if args.dry_run else 100))
    check.write()
    text = table(check.result)
    out.with_suffix(".md").write_text(text + "\n")
    print("\n" + text)
    print(f"\nJSON: {out}\ntable: {out.with_suffix('.md')}")
    if check.failed:
        print(f"FAILED sections: {', '.join(check.failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
