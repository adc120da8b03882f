"""Backbone latency and memory on the full-size SmolVLA architecture (random weights; SmolVLM2-500M values).

Prints, for the VLM in float32 and in bfloat16 (median of --repeats runs, one LIBERO-like observation with two
256x256 cameras): the vision pass (both cameras), the text pass (z_text), one action chunk, Think, and the
time to first action (TTFA) without routing (the policy's own first chunk) and with the routing embeddings
(Embed then PredictChunk on the shared vision pass, and on separate vision passes for comparison). Then the
peak RSS of one process hosting Embedding + Policy on one model vs two processes with one model each
(each measured in a fresh subprocess, through real gRPC calls on loopback).

    HF_HUB_OFFLINE=1 .venv/bin/python -m bench.bench_backbone [--repeats 3] [--threads 2] [--dtypes float32 bfloat16]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def _observation(seed: int = 0, size: int = 256):
    from att_wire.observation import DecodedObservation

    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("image", "wrist_image")}
    return DecodedObservation(
        images=images,
        state=rng.normal(size=8).astype(np.float32),
        instruction="pick up the black bowl between the plate and the ramekin and place it on the plate",
    )


def _sync(device: str) -> None:
    """CUDA kernels run asynchronously: a timing ends when the GPU has finished, not when Python has."""
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _median_s(fn, repeats: int, device: str = "cpu") -> float:
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def latency(checkpoint: str, dtype: str, repeats: int, think_tokens: int, device: str = "cpu") -> dict:
    import torch

    from backbone import BackboneConfig, ChunkRequest, load_backbone

    t0 = time.perf_counter()
    bb = load_backbone(BackboneConfig(checkpoint=checkpoint, vlm_dtype=dtype, noise_seed=0, device=device))
    load_s = time.perf_counter() - t0
    obs = _observation(size=bb.info.image_height)
    with torch.no_grad():
        bb.predict_chunks([ChunkRequest("warmup", obs)])  # first-call allocations out of the figures
        vision = _median_s(lambda: bb._vision_pass([obs]), repeats, device)
        text = _median_s(lambda: bb.embed_text([obs.instruction]), repeats, device)
        counter = iter(range(10**6))

        def routed_shared() -> None:
            eid = f"shared-{next(counter)}"
            bb.embed([obs], [eid])
            [chunk] = bb.predict_chunks([ChunkRequest(eid, obs)])
            assert chunk.reused_vision_features, "the shared vision pass was not used"

        def routed_separate() -> None:
            bb.embed([obs])
            bb.predict_chunks([ChunkRequest("separate", obs)])

        # Interleaved, so that a change in the machine's load hits the three variants alike.
        runs: dict[str, list[float]] = {"own": [], "shared": [], "separate": []}
        for _ in range(repeats):
            for name, fn in (
                ("own", lambda: bb.predict_chunks([ChunkRequest("own", obs)])),
                ("shared", routed_shared),
                ("separate", routed_separate),
            ):
                runs[name].append(_median_s(fn, 1, device))
        chunk, ttfa_shared, ttfa_separate = (
            statistics.median(runs[k]) for k in ("own", "shared", "separate")
        )
        think = _median_s(lambda: bb.think(obs, think_tokens), 1, device) if think_tokens else float("nan")
    return {
        "dtype": dtype,
        "device": device,
        "cameras": len(bb.cameras),
        "load_s": load_s,
        "vision_s": vision,
        "text_s": text,
        "chunk_s": chunk,
        "think_s": think,
        "ttfa_no_routing_s": chunk,
        "ttfa_routed_shared_s": ttfa_shared,
        "ttfa_routed_separate_s": ttfa_separate,
        "overhead_shared_pct": 100.0 * (ttfa_shared - chunk) / chunk,
        "overhead_separate_pct": 100.0 * (ttfa_separate - chunk) / chunk,
    }


def _rss_child(checkpoint: str, role: str, dtype: str, device: str = "cpu") -> None:
    """Runs in a subprocess: host ``role`` services, drive one routed first step through gRPC, print peak RSS
    (and, on CUDA, the peak GPU memory torch's allocator held)."""
    import resource

    import grpc
    import torch

    from att_wire.observation import observation_to_proto
    from att_wire.pb import embedding_pb2, embedding_pb2_grpc, policy_pb2, policy_pb2_grpc
    from backbone import BackboneConfig
    from services.common.server import ServerConfig
    from services.embedding.server import EmbeddingServiceConfig, build_embedding_server
    from services.policy.server import PolicyServiceConfig, build_policy_server

    backbone = BackboneConfig(checkpoint=checkpoint, vlm_dtype=dtype, noise_seed=0, device=device)
    if role in ("both", "embedding"):
        cfg = EmbeddingServiceConfig(
            backbone=backbone, serve_policy=role == "both", server=ServerConfig(port=0)
        )
        built = build_embedding_server(cfg)
        size = built.backbone.info.image_height
    else:
        built = build_policy_server(PolicyServiceConfig(backbone=backbone, server=ServerConfig(port=0)))
        size = built.servicer.core.backend.info.image_height
    obs = _observation(size=size)
    msg = observation_to_proto(obs.images, obs.state, obs.instruction)
    channel = grpc.insecure_channel(f"127.0.0.1:{built.port}")
    if role in ("both", "embedding"):
        embedding_pb2_grpc.EmbeddingStub(channel).Embed(
            embedding_pb2.EmbedRequest(observations=[msg], episode_ids=["e"]), timeout=600
        )
    if role in ("both", "policy"):
        policy_pb2_grpc.PolicyStub(channel).PredictChunk(
            policy_pb2.PredictChunkRequest(episode_id="e", observation=msg), timeout=600
        )
    channel.close()
    built.stop()
    peak = {"role": role, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if device.startswith("cuda"):
        peak["peak_gpu_allocated_mib"] = torch.cuda.max_memory_allocated() / 2**20
        peak["peak_gpu_reserved_mib"] = torch.cuda.max_memory_reserved() / 2**20
    print(json.dumps(peak))


def peak_rss(checkpoint: str, dtype: str, threads: int, device: str = "cpu") -> dict:
    """Peak memory of one process serving Embedding + Policy on one model against two processes with one model
    each: RSS always, GPU memory (torch's allocator, allocated and reserved) on CUDA."""
    out = {}
    for role in ("both", "embedding", "policy"):
        cmd = [
            sys.executable,
            "-m",
            "bench.bench_backbone",
            "--rss-child",
            role,
            "--checkpoint",
            checkpoint,
            "--dtypes",
            dtype,
            "--threads",
            str(threads),
            "--device",
            device,
        ]
        result = subprocess.run(cmd, capture_output=True, text=True, check=True)
        out[role] = json.loads(result.stdout.strip().splitlines()[-1])
    mem = {"dtype": dtype, "device": device}
    for key, name in (("peak_rss_mib", "mib"), ("peak_gpu_allocated_mib", "gpu_mib")):
        if key in out["both"]:
            mem[f"one_process_{name}"] = out["both"][key]
            mem[f"two_processes_{name}"] = out["embedding"][key] + out["policy"][key]
            mem[f"embedding_process_{name}"] = out["embedding"][key]
            mem[f"policy_process_{name}"] = out["policy"][key]
    if "peak_gpu_reserved_mib" in out["both"]:
        mem["one_process_gpu_reserved_mib"] = out["both"]["peak_gpu_reserved_mib"]
        mem["two_processes_gpu_reserved_mib"] = (
            out["embedding"]["peak_gpu_reserved_mib"] + out["policy"]["peak_gpu_reserved_mib"]
        )
    return mem


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per figure (median)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument(
        "--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"]
    )
    parser.add_argument("--think-tokens", type=int, default=32, help="Think token cap (0 skips Think)")
    parser.add_argument("--rss-dtype", default="float32", help="VLM dtype for the memory comparison")
    parser.add_argument(
        "--checkpoint", default="", help="policy dir (default: build full_smolvla in the cache)"
    )
    parser.add_argument("--skip-rss", action="store_true", help="latency only (no memory comparison)")
    parser.add_argument(
        "--device", default="cpu", help="torch device (bench/gpu_check.py runs the CUDA side)"
    )
    parser.add_argument("--rss-child", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    if args.rss_child:
        _rss_child(args.checkpoint, args.rss_child, args.dtypes[0], args.device)
        return 0
    from testing.checkpoints import cached_checkpoint, default_cache_dir

    t0 = time.perf_counter()
    checkpoint = args.checkpoint or str(cached_checkpoint("full_smolvla", default_cache_dir()))
    print(f"checkpoint {checkpoint} ready in {time.perf_counter() - t0:.1f}s; torch threads {args.threads}")
    rows = []
    for dtype in args.dtypes:  # each row also goes out as JSON at once: the full model is slow on a busy CPU
        rows.append(latency(checkpoint, dtype, args.repeats, args.think_tokens, args.device))
        print(json.dumps({"latency_row": rows[-1]}), flush=True)
    print(
        f"\nLatency, full-size SmolVLA (random weights), CPU, median of {args.repeats}, 2 cameras 256x256 -> 512:"
    )
    header = (
        "vlm dtype",
        "vision",
        "text",
        "chunk",
        f"think({args.think_tokens})",
        "TTFA no-route",
        "TTFA shared",
        "overhead",
        "TTFA separate",
        "overhead",
    )
    print(" | ".join(f"{h:>13}" for h in header))
    for r in rows:
        cells = [
            r["dtype"],
            f"{r['vision_s'] * 1e3:.0f} ms",
            f"{r['text_s'] * 1e3:.0f} ms",
            f"{r['chunk_s'] * 1e3:.0f} ms",
            f"{r['think_s'] * 1e3:.0f} ms",
            f"{r['ttfa_no_routing_s'] * 1e3:.0f} ms",
            f"{r['ttfa_routed_shared_s'] * 1e3:.0f} ms",
            f"{r['overhead_shared_pct']:+.1f}%",
            f"{r['ttfa_routed_separate_s'] * 1e3:.0f} ms",
            f"{r['overhead_separate_pct']:+.1f}%",
        ]
        print(" | ".join(f"{c:>13}" for c in cells))
    if args.skip_rss:
        print(json.dumps({"latency": rows}))
        return 0
    mem = peak_rss(checkpoint, args.rss_dtype, args.threads, args.device)
    print(
        f"\nPeak RSS (VLM {mem['dtype']}): one process Embedding+Policy {mem['one_process_mib']:.0f} MiB; "
        f"two processes {mem['two_processes_mib']:.0f} MiB (embedding {mem['embedding_process_mib']:.0f} + "
        f"policy {mem['policy_process_mib']:.0f})"
    )
    print(json.dumps({"latency": rows, "memory": mem}, indent=None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
