"""How far JPEG and client-side resizing move the detector's inputs, on the tiny and the full-size SmolVLA.

Observations: two LIBERO cameras rendered at 480x640 (libero_object task 0, init states 0..n-1, MUJOCO_GL=egl;
without LIBERO, or with ``--synthetic``, a synthetic scene per camera and observation). Each goes through the
wire exactly as a client sends it and the embedding service reads it (att_wire.observation: observation_to_proto,
then observation_from_proto) in each variant:

- ``raw``: camera-size frames, raw (the reference);
- ``jpeg95`` / ``jpeg90`` / ``jpeg75``: camera-size frames as Pillow JPEG;
- ``resized``: resized at the client to the backbone's fitted encoder size (att_wire.frames.resize_frame to
  EncoderInput.fitted), raw, so the backbone only pads;
- ``resized+jpeg90``: both (the client's defaults with ``--image-encoding jpeg``);
- ``float-resize``: camera-size frames, raw, resized by lerobot's own float interpolation inside the policy's
  preprocessing (the path before the services shrank frames in uint8): how far the references a bundle embedded
  before that change lie from what the services embed now.

For each variant, ``Backbone.embed`` gives z_vis and z_text; the figure is the median over observations of
||z_vis_variant - z_vis_raw|| relative to the median pairwise distance between the raw observations' z_vis (the
spread of the reference set); z_text comes from the text pass alone, so its largest change is printed as a check
(0). The fused score: a bundle fitted around the raw embeddings (testing.synthetic.bundle_around,
gmm_fused), its score vector on each variant; median |shift| relative to the raw scores' standard deviation.

Checkpoints: the tiny SmolVLA test fixture, and the full-size SmolVLA architecture (SmolVLM2-500M values,
random weights, built offline as bench/gpu_check.py does); random weights do not know what a milk carton looks
like, so the full-size figures say how much the architecture's own input pipeline moves, not how a trained
encoder reacts.

    MUJOCO_GL=egl .venv/bin/python -m bench.bench_frame_fidelity [--tiny 24] [--full 4] [--synthetic]

Prints a table; the last line is the JSON of every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from bench.bench_frames import HEIGHT, WIDTH, libero_frames, synthetic_frame  # noqa: E402

VARIANTS = ("raw", "jpeg95", "jpeg90", "jpeg75", "resized", "resized+jpeg90", "float-resize")
INSTRUCTION = "pick up the alphabet soup and place it in the basket"


def scenes(n: int, synthetic: bool) -> tuple[list[dict[str, np.ndarray]], str]:
    if not synthetic:
        try:
            return libero_frames(n), "LIBERO libero_object task 0, init states 0..n-1, 2 cameras at 480x640"
        except Exception as exc:  # noqa: BLE001 - no LIBERO or no EGL here: say so, use the synthetic scenes
            print(f"LIBERO render failed ({type(exc).__name__}: {exc}); using synthetic scenes")
    frames = [{"image": synthetic_frame(2 * i), "wrist_image": synthetic_frame(2 * i + 1)} for i in range(n)]
    return frames, "synthetic scenes (gradients, blobs, texture, noise), 2 cameras at 480x640"


def through_the_wire(images: dict[str, np.ndarray], variant: str, fitted: tuple[int, int]) -> Any:
    """The DecodedObservation the embedding service gets for ``images`` sent as ``variant``."""
    from att_wire.frames import FrameEncoding
    from att_wire.observation import observation_from_proto, observation_to_proto

    encoding = FrameEncoding("jpeg", int(variant[-2:])) if "jpeg" in variant else FrameEncoding("raw")
    sizes = dict.fromkeys(images, fitted) if variant.startswith("resized") else None
    msg = observation_to_proto(images, np.zeros(8, np.float32), INSTRUCTION, encoding=encoding, sizes=sizes)
    return observation_from_proto(msg)


def _median_pairwise(z: np.ndarray) -> float:
    d = np.linalg.norm(z[:, None, :] - z[None, :, :], axis=-1)
    return float(np.median(d[np.triu_indices(len(z), 1)]))


def fidelity(checkpoint: Path, frames: list[dict[str, np.ndarray]], label: str) -> dict[str, Any]:
    from att_wire.frames import EncoderInput
    from backbone import BackboneConfig, load_backbone
    from testing.synthetic import bundle_around

    t0 = time.perf_counter()
    backbone = load_backbone(BackboneConfig(checkpoint=str(checkpoint)))
    load_s = time.perf_counter() - t0
    encoder = int(backbone.policy.config.resize_imgs_with_padding[0])
    fitted = EncoderInput("image", encoder, encoder).fitted(HEIGHT, WIDTH)
    t0 = time.perf_counter()
    backbone.embed([through_the_wire(frames[0], "raw", fitted)])
    one_embed_s = time.perf_counter() - t0
    print(
        f"[{label}] loaded in {load_s:.0f} s; one embed (2 cameras) {one_embed_s:.2f} s; "
        f"{len(frames)} observations x {len(VARIANTS)} variants",
        flush=True,
    )
    z: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for variant in VARIANTS:
        inputs = backbone.encoder_inputs
        if variant == "float-resize":  # no encoder inputs: to_batch leaves the resize to lerobot's float one
            backbone.encoder_inputs = {}
        try:
            rows = [backbone.embed([through_the_wire(f, variant, fitted)]) for f in frames]
        finally:
            backbone.encoder_inputs = inputs
        z[variant] = (np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows]))
    vis_raw, text_raw = z["raw"]
    spread_vis = _median_pairwise(vis_raw)
    with tempfile.TemporaryDirectory(prefix="frame-fidelity-") as tmp:
        bundle_dir = bundle_around(Path(tmp) / "bundle", backbone.info.backbone_id, vis_raw, text_raw)
        from detector import CalibrationBundle

        bundle = CalibrationBundle.load(bundle_dir)
    names = bundle.score_vector_names
    score_raw = bundle.score_vector(vis_raw, text_raw)
    score_std = score_raw.std(axis=0)
    rows_out: dict[str, Any] = {}
    for variant in VARIANTS:
        vis, text = z[variant]
        d_vis = np.linalg.norm(vis - vis_raw, axis=1)
        d_text = np.linalg.norm(text - text_raw, axis=1)
        shift = np.abs(bundle.score_vector(vis, text) - score_raw)
        rows_out[variant] = {
            "z_vis_rel": float(np.median(d_vis)) / spread_vis,
            "z_vis_rel_max": float(d_vis.max()) / spread_vis,
            "z_text_max_abs": float(d_text.max()),  # the text pass sees no image: 0 is the check
            "score_shift_rel": {n: float(np.median(shift[:, i]) / score_std[i]) for i, n in enumerate(names)},
            "score_shift_rel_max": {n: float(shift[:, i].max() / score_std[i]) for i, n in enumerate(names)},
        }
    return {
        "checkpoint": label,
        "encoder_size": encoder,
        "fitted": list(fitted),
        "observations": len(frames),
        "one_embed_s": one_embed_s,
        "spread_z_vis": spread_vis,
        "scores": list(names),
        "rows": rows_out,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tiny", type=int, default=24, help="observations on the tiny SmolVLA (0: skip)")
    parser.add_argument("--full", type=int, default=4, help="observations on the full-size SmolVLA (0: skip)")
    parser.add_argument("--synthetic", action="store_true", help="synthetic scenes instead of LIBERO renders")
    args = parser.parse_args(argv)

    from services.common.config import cache_dir
    from testing.checkpoints import cached_checkpoint

    frames, source = scenes(max(args.tiny, args.full), args.synthetic)
    results = []
    for kind, n in (("tiny_smolvla", args.tiny), ("full_smolvla", args.full)):
        if n >= 3:  # a spread needs a few pairs
            results.append(fidelity(cached_checkpoint(kind, cache_dir() / "checkpoints"), frames[:n], kind))
    print(f"observations: {source}")
    print(
        "distance to the raw frame's embedding / median pairwise distance of the raw observations (median over "
        "observations, max in brackets); fused score shift / std of the raw observations' scores"
    )
    print(f"{'checkpoint':14s} {'variant':15s} {'z_vis':>16s} {'|dz_text|':>9s} {'score shift':>18s}")
    for res in results:
        for variant, r in res["rows"].items():
            score = " ".join(
                f"{r['score_shift_rel'][n]:.3f} ({r['score_shift_rel_max'][n]:.3f})" for n in res["scores"]
            )
            print(
                f"{res['checkpoint']:14s} {variant:15s} {r['z_vis_rel']:7.4f} ({r['z_vis_rel_max']:.4f}) "
                f"{r['z_text_max_abs']:7.1g} {score:>18s}"
            )
    print(json.dumps({"source": source, "results": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
