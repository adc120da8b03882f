"""Sim client pieces that need no LIBERO env: the report, the cache, the chunk / observation mapping, collection."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from clients.sim.collection import write_collection
from clients.sim.planning import RunConfig, plan_episodes
from clients.sim.records import EpisodeRecord, EpisodeSpec, RunnerError, append_cache, read_cache, record_for
from clients.sim.report import build_report, suite_totals, to_markdown, totals, write_report
from clients.sim.worker import ChunkError, check_chunk, observation_for_wire
from detector.dataset import load_dataset


def _rec(
    mode: str,
    seed: int,
    init: int,
    *,
    success: bool = False,
    decision: str | None = None,
    initial: str | None = None,
    errored: bool = False,
    t: float = 10.0,
    ttfa: float | None = 0.5,
    suite: str = "libero_goal",
    variant: str = "base",
) -> EpisodeRecord:
    spec = EpisodeSpec(suite, variant, 0, init, seed, mode)
    rec = record_for(
        spec,
        success=success and not errored,
        decision=decision,
        initial_decision=initial or decision,
        inference_s=t,
        ttfa_s=ttfa,
        steps=5,
        max_steps=300,
    )
    if decision == "abstain":
        rec.saved_steps, rec.ttfa_s, rec.steps = 300, None, 0
    if errored:
        rec.status, rec.error, rec.error_stage = "errored", "UNAVAILABLE: policy down", "policy"
    return rec


def _synthetic() -> list[EpisodeRecord]:
    """Two seeds x three episodes of libero_goal/base in both modes, plus one libero_goal/swap routed-only row."""
    recs = [
        # seed 0: baseline 2/3 successes
        _rec("baseline", 0, 0, success=True, t=40.0),
        _rec("baseline", 0, 1, success=True, t=50.0),
        _rec("baseline", 0, 2, success=False, t=150.0),
        # seed 1: baseline 1/3, one errored (never a success)
        _rec("baseline", 1, 3, success=True, t=45.0),
        _rec("baseline", 1, 4, success=False, t=160.0),
        _rec("baseline", 1, 5, errored=True, t=3.0),
        # routed seed 0: act ok, think->act ok, abstain on a baseline failure (prevented failure)
        _rec("routed", 0, 0, success=True, decision="act", t=42.0, ttfa=0.9),
        _rec("routed", 0, 1, success=True, decision="act", initial="think", t=55.0, ttfa=2.1),
        _rec("routed", 0, 2, decision="abstain", t=0.8),
        # routed seed 1: abstain through think on a baseline success (unnecessary), abstain on failure, errored
        _rec("routed", 1, 3, decision="abstain", initial="think", t=2.0),
        _rec("routed", 1, 4, decision="abstain", t=0.7),
        _rec("routed", 1, 5, decision="act", errored=True, t=4.0),
        # routed only, another variant: no baseline -> PF unknown
        _rec("routed", 0, 0, decision="abstain", t=0.5, variant="swap"),
    ]
    return recs


def test_report_rows_match_hand_computed_figures() -> None:
    rows = build_report(_synthetic())
    assert [(r.suite, r.variant) for r in rows] == [("libero_goal", "base"), ("libero_goal", "swap")]
    base = rows[0]
    b, o = base.baseline, base.routed
    assert b is not None and o is not None
    assert (b.episodes, b.errored, b.successes) == (6, 1, 3)
    # per-seed SR: 2/3 and 1/3 -> mean 50, sample std of (66.67, 33.33) = 23.57
    assert b.sr_per_seed == pytest.approx({"0": 200 / 3, "1": 100 / 3})
    assert b.sr_mean == pytest.approx(50.0)
    assert b.sr_std == pytest.approx(np.std([200 / 3, 100 / 3], ddof=1))
    assert b.t_inf_mean_s == pytest.approx(np.mean([40, 50, 150, 45, 160]))  # the errored one left out
    assert (o.episodes, o.errored, o.successes) == (6, 1, 2)
    assert o.sr_per_seed == pytest.approx({"0": 200 / 3, "1": 0.0})
    assert (o.act, o.act_through_think, o.abstain, o.abstain_through_think) == (2, 1, 3, 1)
    # abstentions on baseline failures: seed 0 init 2, seed 1 init 4; init 3 was a baseline success
    assert o.prevented_failures == 2
    assert o.abstain_on_baseline_success == 1
    assert o.paired_with_baseline == 5  # the errored routed episode is left out
    assert o.steps_saved == 900
    assert o.time_saved_s == pytest.approx((40 - 42) + (50 - 55) + (150 - 0.8) + (45 - 2.0) + (160 - 0.7))
    executed = [
        (40, 5),
        (50, 5),
        (150, 5),
        (45, 5),
        (160, 5),
        (42, 5),
        (55, 5),
    ]  # (inference_s, steps), ok ones
    assert o.time_saved_est_s == pytest.approx(
        900 * sum(t for t, _ in executed) / sum(n for _, n in executed)
    )
    assert o.ttfa_act_mean_s == pytest.approx(0.9) and o.ttfa_think_mean_s == pytest.approx(2.1)
    # TTFA overhead per path (paper Sec. IV-C): Act straight away and Act through Think, minus the baseline's.
    assert base.ttfa_overhead_act_s == pytest.approx(0.9 - 0.5)
    assert base.ttfa_overhead_think_s == pytest.approx(2.1 - 0.5)
    swap = rows[1]
    assert swap.baseline is None and swap.routed is not None
    assert swap.routed.prevented_failures is None and swap.routed.abstain == 1
    t = totals(rows)
    assert t["errored"] == {"baseline": 1, "routed": 1}
    assert t["prevented_failures"] == 2 and t["abstentions"] == 4 and t["added_successes"] == -1


def test_report_files_markdown_json_csv(tmp_path: Path) -> None:
    paths = write_report(_synthetic(), tmp_path, extra={"run": {"note": "synthetic"}})
    md = paths["markdown"].read_text()
    lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
    assert len(lines) == 4  # header, two rows, the pooled row (one suite: no per-variant pooled rows)
    assert "| Goal | base | 50.00 ± 23.57 | 89.00 | 33.33 ± 47.14 | 2 | 2 (1) / 3 (1) |" in lines[1]
    assert "| 0.500 / 1.500 | 0.400 / 1.600 | 6 (1) / 6 (1) |" in lines[1]
    assert "| position (`swap`) |" in lines[2] and "| – | 0 (0) / 1 (0) |" in lines[2]
    assert lines[3].startswith("| **All suites** | all | 50.00 ± 23.57 |") and "| 2 (1) / 4 (1) |" in lines[3]
    assert "TTFA overhead Act / Think (s)" in lines[0]
    data = json.loads(paths["json"].read_text())
    assert data["run"] == {"note": "synthetic"}
    assert data["rows"][0]["routed"]["prevented_failures"] == 2
    assert data["rows"][0]["ttfa_overhead_think_s"] == pytest.approx(1.6)
    assert data["rows"][1]["baseline"] is None
    (pooled,) = data["suite_totals"]
    assert (pooled["suite"], pooled["variant"]) == ("all", "all")
    assert pooled["routed"]["episodes"] == 7 and pooled["routed"]["abstain"] == 4
    with paths["csv"].open() as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["suite"], r["variant"]) for r in rows] == [
        ("libero_goal", "base"),
        ("libero_goal", "swap"),
        ("all", "all"),
    ]
    assert rows[0]["baseline_errored"] == "1" and rows[0]["routed_errored"] == "1"
    assert rows[0]["ttfa_overhead_act_s"] == "0.4" and float(rows[0]["ttfa_overhead_think_s"]) == 1.6
    assert rows[1]["prevented_failures"] == "" and rows[1]["abstain"] == "1"
    assert rows[1]["ttfa_overhead_act_s"] == ""
    assert to_markdown([]).count("\n| ") == 1  # an empty run still gives the header


def test_suite_totals_pool_the_suites_per_variant_and_overall() -> None:
    """Table III's totals beside its per-suite rows: pooled episodes, SR over seeds, summed counts."""
    goal = _synthetic()
    obj = [
        _rec("baseline", 0, 0, success=False, suite="libero_object", t=20.0),
        _rec("baseline", 1, 3, success=True, suite="libero_object", t=30.0, ttfa=1.5),
        _rec("routed", 0, 0, decision="abstain", suite="libero_object", t=1.0),
        _rec("routed", 1, 3, success=True, decision="act", initial="think", suite="libero_object", ttfa=3.5),
    ]
    rows = build_report(goal + obj)
    assert [(r.suite, r.variant) for r in rows] == [
        ("libero_goal", "base"),
        ("libero_goal", "swap"),
        ("libero_object", "base"),
    ]
    pooled = suite_totals(goal + obj)
    assert [(r.suite, r.variant) for r in pooled] == [("all", "base"), ("all", "swap"), ("all", "all")]
    base = pooled[0]
    assert base.baseline is not None and base.routed is not None
    # seed 0: goal 2/3 + object 0/1 -> 50 %; seed 1: goal 1/3 + object 1/1 -> 50 % (errored ones count)
    assert base.baseline.sr_per_seed == pytest.approx({"0": 50.0, "1": 50.0})
    assert (base.baseline.episodes, base.baseline.successes) == (8, 4)
    assert base.routed.prevented_failures == 2 + 1 and base.routed.abstain_on_baseline_success == 1
    assert (base.routed.act, base.routed.act_through_think) == (3, 2)
    # Act-through-Think TTFA pooled over the suites: (2.1 + 3.5) / 2; baseline TTFA over 7 non-errored: mean
    baseline_ttfa = np.mean([0.5] * 5 + [0.5, 1.5])
    assert base.ttfa_overhead_think_s == pytest.approx((2.1 + 3.5) / 2 - baseline_ttfa)
    assert base.ttfa_overhead_act_s == pytest.approx(0.9 - baseline_ttfa)
    everything = pooled[-1]
    assert everything.routed is not None and everything.routed.episodes == 6 + 1 + 2
    assert suite_totals([]) == []
    # The pooled counts are the per-suite rows' sums.
    assert everything.routed.abstain == sum(r.routed.abstain for r in rows if r.routed is not None)


def test_errored_episode_is_never_a_success() -> None:
    rec = _rec("baseline", 0, 0, errored=True)
    rec.success = True  # whatever a broken record says, the report must not count it
    row = build_report([rec])[0]
    assert row.baseline is not None
    assert (row.baseline.errored, row.baseline.successes, row.baseline.sr_mean) == (1, 0, 0.0)
    assert row.baseline.t_inf_mean_s is None


def test_cache_round_trip_and_torn_line(tmp_path: Path) -> None:
    path = tmp_path / "c" / "episodes.jsonl"
    recs = _synthetic()[:3]
    for r in recs:
        append_cache(path, r)
    with path.open("a") as handle:
        handle.write('{"suite": "libero_goal", "variant": "ba')  # an interrupted write
    got = read_cache(path)
    assert list(got) == [r.key for r in recs]
    assert got[recs[0].key] == recs[0]
    # a later line for the same key wins (a retried errored episode)
    fixed = _rec("baseline", 0, 0, success=False, t=99.0)
    with path.open("a") as handle:
        handle.write("\n")
    append_cache(path, fixed)
    assert read_cache(path)[fixed.key].inference_s == 99.0
    with pytest.raises(RunnerError, match="record.status"):
        EpisodeRecord.from_dict({**json.loads(fixed.to_json()), "status": "fine"})


def test_plan_episodes_counts_and_init_states() -> None:
    config = RunConfig(
        suites="libero_goal,libero_object",
        variants="base,swap",
        episodes=2,
        seeds=3,
        tasks=(1, 4),
        modes="baseline,routed",
        progress=False,
    )
    specs = plan_episodes(config, n_tasks=lambda s, v: 10, n_init_states=lambda s, v, t: 5)
    assert len(specs) == 2 * 2 * 2 * 3 * 2 * 2
    assert len({s.key for s in specs}) == len(specs)
    # seed s runs init states (s * episodes + e) mod n_init
    assert {(s.seed, s.init_index) for s in specs} == {(0, 0), (0, 1), (1, 2), (1, 3), (2, 4), (2, 0)}
    with pytest.raises(RunnerError, match="tasks: task 11"):
        plan_episodes(RunConfig(tasks=(11,)), n_tasks=lambda s, v: 10, n_init_states=lambda s, v, t: 5)
    with pytest.raises(RunnerError, match="modes"):
        RunConfig(modes="routed,fast")
    with pytest.raises(RunnerError, match="image_size"):
        RunConfig(image_size=8)


def test_chunk_mapping() -> None:
    chunk = np.arange(14, dtype=np.float32).reshape(2, 7) / 10
    out = check_chunk(chunk, "Step.actions")
    assert out.dtype == np.float64 and out.shape == (2, 7)
    np.testing.assert_allclose(out, chunk, rtol=0, atol=1e-7)
    assert check_chunk(np.zeros(7, np.float32), "x").shape == (1, 7)
    for bad, problem in [
        (np.zeros((3, 6), np.float32), "expected shape"),
        (np.zeros((0, 7), np.float32), "expected shape"),
        (np.full((1, 7), np.nan, np.float32), "NaN"),
        (np.zeros((1, 7), np.int32), "dtype"),
        (None, "no action chunk"),
    ]:
        with pytest.raises(ChunkError, match=f"Step.actions: .*{problem}"):
            check_chunk(bad, "Step.actions")


def test_observation_for_wire() -> None:
    img = np.zeros((8, 8, 3), np.uint8)
    obs = observation_for_wire(
        {
            "images": {"image": img, "wrist_image": img},
            "state": np.arange(8, dtype=np.float64),
            "instruction": "put the bowl on the plate",
        }
    )
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (8,)
    with pytest.raises(RunnerError, match="without cameras"):
        observation_for_wire({"images": {}, "state": np.zeros(8), "instruction": "x"})
    with pytest.raises(RunnerError, match=r"images\['image'\]"):
        observation_for_wire({"images": {"image": img[..., :2]}, "state": np.zeros(8), "instruction": "x"})


def test_collection_from_records_loads_in_detector(tmp_path: Path) -> None:
    cache = tmp_path / "episodes.jsonl"
    (tmp_path / "embeddings").mkdir()
    rng = np.random.default_rng(0)
    recs = []
    for i, (decision, success, think) in enumerate(
        [("act", True, False), ("act", False, True), ("abstain", False, False)]
    ):
        rec = record_for(
            EpisodeSpec("libero_goal", "base", 0, i, 0, "routed"),
            decision=decision,
            success=success,
            initial_decision="think" if think else decision,
        )
        arrays = {
            "z_vis": rng.normal(size=(1, 6)).astype(np.float32),
            "z_text": rng.normal(size=(1, 4)).astype(np.float32),
        }
        if think:
            arrays["z_text_think"] = rng.normal(size=(1, 4)).astype(np.float32)
        np.savez(tmp_path / "embeddings" / f"{i}.npz", **arrays)
        rec.embedding_file = f"embeddings/{i}.npz"
        recs.append(rec)
    recs.append(record_for(EpisodeSpec("libero_goal", "base", 0, 9, 0, "routed"), status="errored"))
    summary = write_collection(recs, cache, tmp_path / "D.npz", meta={"backbone_id": "test"})
    assert (summary.rows, summary.skipped_abstained, summary.skipped_errored) == (2, 1, 1)
    ds = load_dataset(tmp_path / "D.npz")
    assert len(ds) == 2 and ds.vision_dim == 6 and ds.text_dim == 4 and ds.backbone_id == "test"
    assert ds.outcome.tolist() == [1, 0]
    assert ds.has_think.tolist() == [False, True]
    assert list(ds.episode_id) == [recs[0].key, recs[1].key]
    with_abstained = write_collection(recs, cache, tmp_path / "D2.npz", include_abstained=True)
    assert with_abstained.rows == 3 and load_dataset(tmp_path / "D2.npz").outcome.tolist() == [1, 0, 0]


def test_think_offline_rows_reach_the_bundle(tmp_path: Path) -> None:
    """--think-offline's z_text_think, through write_collection, augments the fused reference set of the bundle."""
    from detector_synthetic import make_three_regime_dataset

    from detector.calibrate import calibrate
    from detector.router import TrainSettings

    source = make_three_regime_dataset(n=120, seed=4)
    cache = tmp_path / "episodes.jsonl"
    (tmp_path / "embeddings").mkdir()
    recs = []
    for i in range(len(source)):
        rec = record_for(
            EpisodeSpec("libero_goal", "base", 0, i, 0, "baseline"), success=bool(source.outcome[i])
        )
        arrays = {"z_vis": source.z_vis[i : i + 1], "z_text": source.z_text[i : i + 1]}
        parsed = bool(source.has_think[i])
        if parsed:
            arrays["z_text_think"] = source.z_text_think[i : i + 1]
        rec.think_offline = {"parsed": parsed, "parse_error": "" if parsed else "no fields", "seconds": 0.1}
        np.savez(tmp_path / "embeddings" / f"{i}.npz", **arrays)
        rec.embedding_file = f"embeddings/{i}.npz"
        recs.append(rec)
    summary = write_collection(recs, cache, tmp_path / "D.npz", meta={"backbone_id": "synthetic-smolvla"})
    assert summary.think_rows == int(source.has_think.sum()) > 0
    assert summary.think_unparsed == len(source) - summary.think_rows
    ds = load_dataset(tmp_path / "D.npz")
    np.testing.assert_array_equal(ds.has_think, source.has_think)

    settings = TrainSettings(max_epochs=5)
    bundle = calibrate(ds, "gmm_fused", 0, train_settings=settings, evaluate=False)
    rows = bundle.manifest["fused_reference_rows"]
    assert rows["think_augmented"] > 0 and rows["successes"] > rows["think_augmented"]
    # The same split without Think: the fused GMM sees the successes only, and scores differently.
    plain = calibrate(
        dataclasses.replace(ds, z_text_think=None), "gmm_fused", 0, train_settings=settings, evaluate=False
    )
    assert plain.manifest["fused_reference_rows"] == {"successes": rows["successes"], "think_augmented": 0}
    with_think = bundle.detectors.scores(ds.z_vis, ds.z_text, ("gmm_fused",))
    without = plain.detectors.scores(ds.z_vis, ds.z_text, ("gmm_fused",))
    assert not np.allclose(with_think, without)
