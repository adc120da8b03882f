"""Camera frames on the wire: what each codec costs per 480x640 RGB frame, and the resize to the encoder's size.

Per codec (medians over alternating repetitions, one codec after the other in each round): encode ms, decode ms
and bytes on the wire, for raw, Pillow JPEG q95/90/75 and PNG (level 1) through att_wire.frames (the project's
own encode_frame/decode_frame), OpenCV JPEG q90 (RGB->BGR swap included, as a caller must do it) and
simplejpeg q90 (4:4:4 and 4:2:0) when it is importable. Then the resize of the 480x640 frame to full-size
SmolVLA's fitted size (512x512 with top-left padding: 384x512) with OpenCV (att_wire.frames.resize_frame) and
with torch ``F.interpolate(bilinear, align_corners=False)`` on float as lerobot does it (ms, and the largest
difference in grey levels), and decode + resize per frame against a 3 ms budget, for frames sent at camera size
and frames resized at the client (which the backbone then only pads).

The frame is LIBERO's agentview camera rendered at 480x640 (libero_object task 0, MUJOCO_GL=egl); without
LIBERO, ``--synthetic`` (or a failed render) uses a smooth scene with texture and sensor noise.

    MUJOCO_GL=egl .venv/bin/python -m bench.bench_frames [--repeats 30] [--synthetic]

Prints a table; the last line is the JSON of every figure.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

HEIGHT, WIDTH = 480, 640
ENCODER_SIZE = 512  # full-size SmolVLA's resize_imgs_with_padding
BUDGET_MS = 3.0


def libero_frames(n: int, height: int = HEIGHT, width: int = WIDTH) -> list[dict[str, np.ndarray]]:
    """``n`` observations' camera frames ({"image", "wrist_image"} -> HxWx3 uint8) from LIBERO: libero_object
    task 0, init states 0..n-1, each rendered upright at height x width after the settle steps."""
    from clients.sim.libero_env import CAMERA_NAMES, CAMERAS, LiberoEpisodeEnv, list_tasks, upright

    env = LiberoEpisodeEnv(list_tasks("libero_object")[0], render=True, image_size=64, settle_steps=2)
    try:
        out = []
        for i in range(n):
            env.reset(i % env.n_init_states, render=False)
            sim = env.raw_env.env.sim
            out.append(
                {
                    cam: upright(sim.render(width, height, camera_name=name))
                    for cam, name in zip(CAMERAS, CAMERA_NAMES, strict=True)
                }
            )
        return out
    finally:
        env.raw_env.close()


def synthetic_frame(seed: int = 0, height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """A smooth scene (gradients, a few shaded blobs) with fine texture and sensor noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    img = np.stack([x / width, y / height, 0.5 + 0.5 * np.sin(x / 37.0 + y / 53.0)], axis=-1) * 160 + 40
    for _ in range(6):
        cy, cx, r = rng.uniform(0, height), rng.uniform(0, width), rng.uniform(20, 90)
        blob = np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * r * r))[..., None]
        img = img * (1 - blob) + blob * rng.uniform(0, 255, 3)
    img += 12 * np.sin(x / 2.3)[..., None] * np.sin(y / 3.1)[..., None]  # wood-grain-like texture
    img += rng.normal(0, 3, img.shape)  # sensor noise
    return np.clip(img, 0, 255).astype(np.uint8)


def _codecs() -> dict[str, tuple[Callable[[np.ndarray], Any], Callable[[Any], Any]]]:
    """name -> (encode(image) -> payload, decode(payload) -> HxWx3 uint8)."""
    import cv2

    from att_wire.frames import FrameEncoding, decode_frame, encode_frame

    def wire(encoding: FrameEncoding) -> tuple[Callable, Callable]:
        return (lambda img: encode_frame(img, encoding)), (lambda msg: decode_frame(msg, "bench"))

    codecs = {
        "raw": wire(FrameEncoding("raw")),
        **{f"pillow jpeg{q}": wire(FrameEncoding("jpeg", q)) for q in (95, 90, 75)},
        "pillow png1": wire(FrameEncoding("png")),
        "opencv jpeg90": (
            lambda img: cv2.imencode(
                ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90]
            )[1].tobytes(),
            lambda data: cv2.cvtColor(
                cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
            ),
        ),
    }
    if importlib.util.find_spec("simplejpeg") is not None:
        import simplejpeg

        for sub in ("444", "420"):
            codecs[f"simplejpeg jpeg90 {sub}"] = (
                lambda img, sub=sub: simplejpeg.encode_jpeg(
                    img, quality=90, colorspace="RGB", colorsubsampling=sub
                ),
                lambda data: simplejpeg.decode_jpeg(data, colorspace="RGB"),
            )
    return codecs


def _nbytes(payload: Any) -> int:
    if isinstance(payload, bytes):
        return len(payload)
    kind = payload.WhichOneof("payload")
    return len(payload.raw.data) if kind == "raw" else len(getattr(payload, kind))


def _time_ms(fn: Callable[..., Any], *args: Any) -> tuple[float, Any]:
    t0 = time.perf_counter()
    out = fn(*args)
    return (time.perf_counter() - t0) * 1e3, out


def codec_table(frames: dict[str, np.ndarray], repeats: int) -> dict[str, dict[str, Any]]:
    """Per codec and frame size ("480x640" and the client-resized "384x512"): medians over ``repeats`` rounds,
    each round running every codec once in turn."""
    codecs = _codecs()
    times: dict[tuple[str, str], dict[str, list[float]]] = {
        (c, s): {"encode": [], "decode": []} for c in codecs for s in frames
    }
    payloads: dict[tuple[str, str], Any] = {}
    for _ in range(repeats + 1):  # the first round warms up (imports, libjpeg tables) and is dropped
        for size, img in frames.items():
            for name, (encode, decode) in codecs.items():
                enc_ms, payload = _time_ms(encode, img)
                dec_ms, decoded = _time_ms(decode, payload)
                times[name, size]["encode"].append(enc_ms)
                times[name, size]["decode"].append(dec_ms)
                payloads[name, size] = (payload, decoded)
    rows: dict[str, dict[str, Any]] = {}
    for (name, size), t in times.items():
        payload, decoded = payloads[name, size]
        img = frames[size]
        err = np.abs(np.asarray(decoded, dtype=np.int16) - img.astype(np.int16))
        rows[f"{name} @ {size}"] = {
            "codec": name,
            "size": size,
            "encode_ms": statistics.median(t["encode"][1:]),
            "decode_ms": statistics.median(t["decode"][1:]),
            "bytes": _nbytes(payload),
            "mean_abs_error": float(err.mean()),
            "max_abs_error": int(err.max()),
        }
    return rows


def resize_figures(img: np.ndarray, repeats: int) -> dict[str, Any]:
    """OpenCV (uint8) against torch's float bilinear (what lerobot's resize_with_pad runs), alternating."""
    import torch
    import torch.nn.functional as F

    from att_wire.frames import EncoderInput, resize_frame

    fitted = EncoderInput("image", ENCODER_SIZE, ENCODER_SIZE).fitted(*img.shape[:2])
    tensor = torch.from_numpy(img).permute(2, 0, 1)[None].float().div(255.0)

    def torch_resize() -> torch.Tensor:
        return F.interpolate(tensor, size=fitted, mode="bilinear", align_corners=False)

    cv_ms, torch_ms = [], []
    for _ in range(repeats + 1):
        t, cv_out = _time_ms(resize_frame, img, fitted)
        cv_ms.append(t)
        t, torch_out = _time_ms(torch_resize)
        torch_ms.append(t)
    ref = torch_out[0].permute(1, 2, 0).numpy() * 255.0
    diff = np.abs(cv_out.astype(np.float64) - ref)
    return {
        "fitted": list(fitted),
        "opencv_ms": statistics.median(cv_ms[1:]),
        "torch_float_ms": statistics.median(torch_ms[1:]),
        "torch_threads": torch.get_num_threads(),
        "max_diff_levels": float(diff.max()),
        "mean_diff_levels": float(diff.mean()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=30, help="alternating rounds per figure (median)")
    parser.add_argument(
        "--synthetic", action="store_true", help="a synthetic scene instead of a LIBERO render"
    )
    args = parser.parse_args(argv)

    from att_wire.frames import EncoderInput, resize_frame

    source = "synthetic scene (gradients, blobs, texture, noise)"
    frame = None
    if not args.synthetic:
        try:
            frame = libero_frames(1)[0]["image"]
            source = "LIBERO libero_object task 0, agentview, rendered at 480x640 (MUJOCO_GL=egl)"
        except Exception as exc:  # noqa: BLE001 - no LIBERO or no EGL here: say so, measure the synthetic scene
            print(f"LIBERO render failed ({type(exc).__name__}: {exc}); using the synthetic scene")
    if frame is None:
        frame = synthetic_frame()
    fitted = EncoderInput("image", ENCODER_SIZE, ENCODER_SIZE).fitted(HEIGHT, WIDTH)
    frames = {f"{HEIGHT}x{WIDTH}": frame, f"{fitted[0]}x{fitted[1]}": resize_frame(frame, fitted)}
    rows = codec_table(frames, args.repeats)
    resize = resize_figures(frame, args.repeats)
    full, small = frames
    for row in rows.values():
        # what the service does per frame before its vision encoder: decode, then resize unless the client did
        row["decode_resize_ms"] = row["decode_ms"] + (resize["opencv_ms"] if row["size"] == full else 0.0)
        row["within_budget"] = row["decode_resize_ms"] <= BUDGET_MS

    print(f"frame: {source}; {args.repeats} alternating rounds, medians")
    print(
        f"{'codec @ frame size':34s} {'encode ms':>9s} {'decode ms':>9s} {'bytes':>8s} {'mean|err|':>9s} "
        f"{'max|err|':>8s} {'dec+resize ms':>13s}"
    )
    for name, r in rows.items():
        print(
            f"{name:34s} {r['encode_ms']:9.2f} {r['decode_ms']:9.2f} {r['bytes']:8d} {r['mean_abs_error']:9.2f} "
            f"{r['max_abs_error']:8d} {r['decode_resize_ms']:10.2f} {'ok' if r['within_budget'] else 'OVER'}"
        )
    print(
        f"resize {full} -> {small}: OpenCV {resize['opencv_ms']:.2f} ms, torch float bilinear "
        f"{resize['torch_float_ms']:.2f} ms ({resize['torch_threads']} threads); max difference "
        f"{resize['max_diff_levels']:.2f} grey levels (mean {resize['mean_diff_levels']:.3f}); budget {BUDGET_MS} ms "
        "per frame for decode + resize"
    )
    missing = [m for m in ("simplejpeg", "turbojpeg") if importlib.util.find_spec(m) is None]
    if missing:
        print(f"not measured (not importable): {', '.join(missing)}")
    print(
        json.dumps(
            {
                "source": source,
                "repeats": args.repeats,
                "budget_ms": BUDGET_MS,
                "codecs": rows,
                "resize": resize,
                "not_measured": missing,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
