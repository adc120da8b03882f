"""The GPU path: `--device cuda` refuses without CUDA (here), bench/gpu_check.py's code on the CPU (dry run),
and the `gpu`-marked checks that only a CUDA machine runs (bench/gpu_check.sh runs them there; tests/conftest.py
skips them elsewhere with the reason): CUDA embeddings and chunks match the CPU's, bf16 runs, the shared vision
pass holds, the stack serves with --device cuda."""

# ruff: noqa: F811  (pytest fixtures imported from backbone_fixtures)
from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from backbone_fixtures import chunk, make_observation, tiny_checkpoint  # noqa: F401

from att_wire.options import parse_config
from backbone import BackboneConfig, check_device, load_backbone
from services.embedding.server import EmbeddingServiceConfig
from services.policy.server import PolicyServiceConfig

ROOT = Path(__file__).resolve().parents[1]
FREE_PORTS = ("gateway", "embedding", "scoring", "router", "policy")


@pytest.fixture
def no_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    """This machine as one without a GPU, wherever the test runs."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


# ---- `--device cuda` without CUDA refuses, with the reason -------------------------------------------------
def test_backbone_config_refuses_a_device_torch_cannot_use(no_cuda: None) -> None:
    for device in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match=r"device: .* torch sees no CUDA GPU on this machine"):
            BackboneConfig(device=device)
    with pytest.raises(ValueError, match="not a torch device"):
        BackboneConfig(device="gpu")
    with pytest.raises(ValueError, match="not supported"):
        BackboneConfig(device="mps")
    check_device("cpu")
    assert BackboneConfig(device="cpu").device == "cpu"


def test_a_missing_cuda_index_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    check_device("cuda:0")
    with pytest.raises(ValueError, match=r"'cuda:1' does not exist here; torch sees 1 CUDA device"):
        check_device("cuda:1")


@pytest.mark.parametrize("config_class", [EmbeddingServiceConfig, PolicyServiceConfig])
def test_the_services_refuse_to_start_on_cuda_without_it(
    config_class: type, no_cuda: None, tiny_checkpoint: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--backbone-checkpoint", str(tiny_checkpoint), "--backbone-device", "cuda"]
    with pytest.raises(SystemExit) as exited:
        parse_config(config_class, argv)
    assert exited.value.code == 2
    assert "device: 'cuda' was asked for, but torch sees no CUDA GPU" in capsys.readouterr().err


def test_stack_and_bootstrap_refuse_cuda_without_it(
    no_cuda: None, tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.bootstrap import main as bootstrap_main
    from tools.cli import main as att

    bundle = tmp_path / "bundle"
    bundle.mkdir()
    ports = [f"--{name}-{kind}port=0" for name in FREE_PORTS for kind in ("", "metrics-")]
    argv = ["stack", "up", "--run-dir", str(tmp_path / "run"), "--device", "cuda"]
    code = att([*argv, "--checkpoint", str(tiny_checkpoint), "--bundle", str(bundle), *ports])
    assert code == 1
    assert "torch sees no CUDA GPU" in capsys.readouterr().err
    assert not (tmp_path / "run" / "stack.json").exists()  # nothing was started
    with pytest.raises(ValueError, match="torch sees no CUDA GPU"):
        bootstrap_main(
            ["--checkpoint", str(tiny_checkpoint), "--cache-dir", str(tmp_path), "--device", "cuda"]
        )


def test_gpu_check_stops_first_when_torch_sees_no_gpu(no_cuda: None, tmp_path: Path) -> None:
    from bench import gpu_check

    out = tmp_path / "check.json"
    assert gpu_check.main(["--device", "cuda", "--out", str(out)]) == 2
    result = json.loads(out.read_text())
    assert result["sections"]["device"]["status"] == "failed"
    assert "torch sees no CUDA GPU" in result["sections"]["device"]["error"]
    assert list(result["sections"]) == ["device"]  # nothing else ran


def test_gpu_check_after_the_hard_timeout_starts_nothing_more_and_writes_the_table(tmp_path: Path) -> None:
    import argparse

    from bench import gpu_check

    out = tmp_path / "check.json"
    check = gpu_check.Check(out, 1000.0, argparse.Namespace(device="cuda", dry_run=False))

    def cut_short() -> dict:
        raise gpu_check.HardTimeout("stopped by the hard timeout (SIGTERM)")

    assert check.section("latency", 0, cut_short) is None
    assert check.section("stack", 1, lambda: {"never": "run"}) is None
    sections = json.loads(out.read_text())["sections"]
    assert sections["latency"]["status"] == "failed" and "hard timeout" in sections["latency"]["error"]
    assert sections["stack"]["status"] == "skipped" and check.failed == ["latency", "stack"]
    assert "| latency | FAILED: stopped by the hard timeout" in gpu_check.table(check.result)


@pytest.mark.slow  # minutes: five service processes and three memory probes, on the CPU
@pytest.mark.timeout(1700)
def test_gpu_check_dry_run_on_the_cpu_runs_every_section(tmp_path: Path) -> None:
    """The whole script through its shell entry point, on the tiny SmolVLA: what the GPU run will do."""
    out = tmp_path / "gpu_check.json"
    # The 8-minute bound is the GPU run's; a shared 2-core CPU takes longer, so the dry run gets more.
    env = {**os.environ, "PYTHON": sys.executable, "GPU_CHECK_TIMEOUT_S": "1500"}
    argv = ["--device", "cpu", "--dry-run", "--budget-s", "1400", "--out", str(out)]
    proc = subprocess.run(
        [str(ROOT / "bench" / "gpu_check.sh"), *argv],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1600,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(out.read_text())
    sections = result["sections"]
    assert list(sections) == ["device", "tests", "checkpoint", "latency", "stack", "memory", "frames"]
    assert all(s["status"] == "ok" for s in sections.values()), sections
    assert result["failed"] == []
    # On the CPU the gpu-marked tests are collected and skipped (with the reason), none fails.
    assert sections["tests"]["tests"] >= 4 and sections["tests"]["skipped"] == sections["tests"]["tests"]
    for dtype in ("float32", "bfloat16"):
        row = sections["latency"]["rows"][dtype]
        assert row["cameras"] == 2 and row["vision_per_image_s"] > 0 and row["chunk_s"] > 0
        assert row["ttfa_routed_shared_s"] > 0 and row["think_s"] > 0
    stack = sections["stack"]
    assert stack["start_episode"]["n"] == 5 and stack["step"]["n"] == 5
    assert "start_overhead_p50_ms" in stack and "step_overhead_p50_ms" in stack
    memory = sections["memory"]
    assert memory["one_process_mib"] > 0 and memory["two_processes_mib"] > memory["one_process_mib"]
    frames = sections["frames"]
    assert frames["cpu_decode_ms"] > 0 and frames["gpu"] == "not run: --device cpu (needs CUDA)"
    table = out.with_suffix(".md").read_text()
    assert "DRY RUN" in table and "TTFA routed, vision pass shared" in table
    assert "stack StartEpisode p50 / p99" in table and "Embedding + Policy in one process" in table
    assert "| JPEG decode, 480x640 synthetic, Pillow JPEG q90 | CPU " in table


# ---- on a CUDA GPU only -----------------------------------------------------------------------------------
@pytest.fixture
def exact_fp32() -> Iterator[None]:
    """TF32 off for the comparison with the CPU (cuDNN convolutions, the ViT's patch embedding, use it)."""
    saved = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


def _load(checkpoint: Path, device: str, dtype: str = "float32"):
    return load_backbone(
        BackboneConfig(checkpoint=str(checkpoint), device=device, vlm_dtype=dtype, noise_seed=0)
    )


@pytest.mark.gpu
def test_cuda_embeddings_and_chunks_match_the_cpu(tiny_checkpoint: Path, exact_fp32: None) -> None:
    cpu, cuda = _load(tiny_checkpoint, "cpu"), _load(tiny_checkpoint, "cuda")
    assert next(cuda.policy.parameters()).device.type == "cuda"
    observations = [make_observation(1), make_observation(2, instruction="open the middle drawer")]
    for got, want in zip(cuda.embed(observations), cpu.embed(observations), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(
        chunk(cuda, "e", observations[0]).actions, chunk(cpu, "e", observations[0]).actions, atol=1e-3
    )


@pytest.mark.gpu
def test_bf16_runs_on_cuda(tiny_checkpoint: Path) -> None:
    bb = _load(tiny_checkpoint, "cuda", "bfloat16")
    assert bb.policy.model.vlm_with_expert.vlm.dtype == torch.bfloat16
    z_vis, z_text = bb.embed([make_observation(3)])
    actions = chunk(bb, "e", make_observation(3)).actions
    assert z_vis.shape == (1, 32) and z_text.shape == (1, 64) and actions.shape == (8, 7)
    assert all(np.isfinite(a).all() for a in (z_vis, z_text, actions))


@pytest.mark.gpu
def test_the_shared_vision_pass_holds_on_cuda(tiny_checkpoint: Path) -> None:
    bb = _load(tiny_checkpoint, "cuda")
    obs = make_observation(7)
    own = chunk(bb, "own", obs)
    assert not own.reused_vision_features
    bb.embed([obs], ["shared"])
    after_embed = bb.vision_forward_count
    shared = chunk(bb, "shared", obs)
    assert shared.reused_vision_features
    assert bb.vision_forward_count == after_embed  # no second vision forward
    np.testing.assert_allclose(shared.actions, own.actions, rtol=1e-4, atol=1e-5)


@pytest.mark.gpu
def test_the_stack_serves_with_device_cuda(tiny_checkpoint: Path, tmp_path: Path) -> None:
    from att_wire.client import GatewayClient
    from testing.synthetic import bundle_around
    from tools.stack import supervisor
    from tools.stack.config import StackConfig

    bb = _load(tiny_checkpoint, "cuda")
    obs = make_observation(5)
    bundle = bundle_around(tmp_path / "bundle", bb.info.backbone_id, *bb.embed([obs]))
    del bb
    free = dict.fromkeys(FREE_PORTS, 0)
    config = StackConfig(
        run_dir=str(tmp_path / "run"),
        ports=dict(free),
        metrics_ports=dict(free),
        checkpoint=str(tiny_checkpoint),
        bundle=str(bundle),
        device="cuda",
        startup_timeout_s=240.0,
    )
    stack = supervisor.stack_up(config, progress=False)
    client = GatewayClient(stack.target("gateway"), timeout_s=60)
    try:
        observation = {"images": obs.images, "state": obs.state, "instruction": obs.instruction}
        start = client.start_episode(observation)
        assert start.acts, start.reason
        assert client.step(start.episode_id, observation).shape == (8, 7)
        assert client.end_episode(start.episode_id, True).recorded
    finally:
        client.close()
        supervisor.stack_down(config.run_path, grace_s=20.0)
    # the log says where the model went (the shared topology: one process holds it for Embedding and Policy)
    for name in [p.name for p in stack.services if p.name in ("embedding", "policy")]:
        log = Path(stack.by_name(name).log).read_text()
        assert "on cuda" in log, log[-2000:]


@pytest.mark.gpu
def test_jpeg_frames_decode_on_cuda_as_on_the_cpu() -> None:
    from att_wire.frames import FrameEncoding, encode_frame
    from backbone import decode_frame_on
    from bench.bench_frames import synthetic_frame
    from bench.gpu_check import GPU_JPEG_MAX_LEVELS, GPU_JPEG_MEAN_LEVELS

    cam = encode_frame(synthetic_frame(0, 120, 160), FrameEncoding("jpeg", 90))
    on_gpu = decode_frame_on(cam, "cam", "cuda")
    assert on_gpu.device.type == "cuda" and on_gpu.dtype == torch.float32
    # nvJPEG's IDCT and chroma upsampling differ from libjpeg-turbo's by a few grey levels at most
    diff = (on_gpu.cpu() - decode_frame_on(cam, "cam", "cpu")).abs() * 255
    assert diff.max() <= GPU_JPEG_MAX_LEVELS and diff.mean() <= GPU_JPEG_MEAN_LEVELS, (
        diff.max(),
        diff.mean(),
    )
