"""Shaped links (bench/links.py, toxiproxy from .tools/bin: `make test` builds it) under the lerobot comparison
(bench/bench_vs_lerobot.py), in its small setting: one link (100 Mbit/s, 2 ms each way), one frame size, two
requests per system and encoding.

Frames go at the camera's size (no resize at the client), so only what physics holds is asserted: a raw
480x640 pair of frames is 1.8 MB, at least 147 ms at 12.5 MB/s, so
its round trip is longer than that of the same frames as JPEG, which are several times smaller on the wire."""

from __future__ import annotations

import pytest

from bench.links import LINKS, TOXIPROXY_SERVER

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not TOXIPROXY_SERVER.is_file(), reason="toxiproxy not built: make test builds it"),
]


def test_100mbit_rows_say_bytes_round_trips_and_overheads_for_every_system() -> None:
    from att_wire.frames import FrameEncoding
    from bench import bench_vs_lerobot

    encodings = [FrameEncoding("raw", resize_at_client=False), FrameEncoding("jpeg", resize_at_client=False)]
    rows = bench_vs_lerobot.run([LINKS["100mbit"]], encodings, [(480, 640)], requests=2)

    keys = {"link", "size", "encoding", "system", "sent_size", "bytes_per_obs", "rtt_ms", "overhead_ms"}
    assert all(set(r) == keys for r in rows)
    by = {(r["system"], r["encoding"]): r for r in rows}
    assert set(by) == {
        ("lerobot PolicyServer", "pickle-raw"),
        ("policy service", "raw"),
        ("policy service", "jpeg90"),
        ("gateway Step", "raw"),
        ("gateway Step", "jpeg90"),
    }
    assert all(r["link"] == "100mbit" and r["size"] == "480x640" for r in rows)
    assert {r["sent_size"] for r in rows} == {"480x640"}
    seconds_at_link_rate = 2 * 480 * 640 * 3 / (LINKS["100mbit"].rate_kb_s * 1000)
    for system in ("policy service", "gateway Step"):
        raw, jpeg = by[(system, "raw")], by[(system, "jpeg90")]
        assert raw["bytes_per_obs"] > 2 * 480 * 640 * 3
        assert jpeg["bytes_per_obs"] * 3 < raw["bytes_per_obs"]
        assert raw["rtt_ms"] >= 1e3 * seconds_at_link_rate
        assert raw["rtt_ms"] > jpeg["rtt_ms"]
        assert 0 < raw["overhead_ms"] <= raw["rtt_ms"]
    lerobot = by[("lerobot PolicyServer", "pickle-raw")]
    assert lerobot["bytes_per_obs"] > 2 * 480 * 640 * 3
    assert lerobot["rtt_ms"] >= 1e3 * seconds_at_link_rate
