"""`att recalibrate`: D plus the episode store's outcomes (each episode once), both bundles judged on the same
held-out episodes, a worse candidate refused and a sound one promoted to every bundle holder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from detector import CalibrationBundle, DetectorSettings, TrainSettings, calibrate, load_dataset
from services.gateway.store import EpisodeRecord, EpisodeStore
from testing.synthetic import SyntheticBackbone, synthetic_dataset
from tools.recalibrate import RecalibrationSettings, new_store_records, recalibrate

BACKBONE = SyntheticBackbone()
SHIFT = 8.0  # failures this far from the successes: a bundle calibrated on clean outcomes separates them
FAST = {
    "detector_settings": DetectorSettings(pca_dim=8, n_init=1),
    "train_settings": TrainSettings(max_epochs=60),
}


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("served")
    d_path = synthetic_dataset(folder / "D.npz", BACKBONE, n=120, shift=SHIFT, seed=0)
    bundle = calibrate(load_dataset(d_path), "gmm_fused", 0, dataset_path=str(d_path), **FAST)
    bundle.save(folder / "bundle")
    return {"path": folder / "bundle", "dataset": d_path, "id": bundle.bundle_id}


def _store(
    tmp_path: Path, n: int, *, noisy: bool, seed: int, extra: list[EpisodeRecord] = ()
) -> EpisodeStore:
    """n new episodes from the clusters of synthetic_dataset; their outcomes coin flips when ``noisy``."""
    store = EpisodeStore(tmp_path / "store")
    rng = np.random.default_rng(seed)
    for i in range(n):
        failure_cluster = i % 2 == 1
        shift = SHIFT if failure_cluster else 0.0
        success = bool(rng.integers(0, 2)) if noisy else not failure_cluster
        store.append(
            EpisodeRecord(
                episode_id=f"live-{seed}-{i}",
                z_vis=rng.normal(size=BACKBONE.vision_dim).astype(np.float32) + shift,
                z_text=rng.normal(size=BACKBONE.text_dim).astype(np.float32) + shift,
                success=success,
                backbone_id=BACKBONE.backbone_id,
                ended_at=float(i),
            )
        )
    for record in extra:
        store.append(record)
    return store


def test_no_outcome_is_counted_twice(served, tmp_path):
    d = load_dataset(served["dataset"])
    again = EpisodeRecord(
        "live-7-3", np.zeros(BACKBONE.vision_dim), np.zeros(BACKBONE.text_dim), True, ended_at=99.0
    )
    old = EpisodeRecord(
        str(d.episode_id[0]), d.z_vis[0], d.z_text[0], False, backbone_id=BACKBONE.backbone_id
    )
    other = EpisodeRecord("elsewhere", np.zeros(3), np.zeros(3), True, backbone_id="another:backbone")
    store = _store(tmp_path, 10, noisy=False, seed=7, extra=[again, old, other])
    records, counts = new_store_records(store.records(), d.episode_id.astype(str), BACKBONE.backbone_id)
    assert counts == {
        "store_records": 13,
        "duplicates": 1,
        "already_in_dataset": 1,
        "other_backbone": 1,
        "added": 10,
    }
    ids = [r["episode_id"] for r in records]
    assert len(ids) == len(set(ids)) == 10
    assert next(r for r in records if r["episode_id"] == "live-7-3")["ended_at"] == 99.0  # the latest record

    report = recalibrate(served["path"], store.records(), tmp_path / "out", calibrate_options=FAST)
    merged = load_dataset(tmp_path / "out" / "D.npz")
    assert len(merged) == len(d) + 10 and len(set(merged.episode_id.astype(str))) == len(merged)
    assert report["dataset"]["merged_rows"] == len(merged)


def test_a_worse_candidate_is_refused_and_the_report_says_why(served, tmp_path):
    # Live outcomes that are coin flips, twice as many as D's: the candidate fitted on them cannot separate the
    # clusters any more. Held out: the served bundle's (clean) validation episodes and 10% of the noisy ones.
    store = _store(tmp_path, 240, noisy=True, seed=1)
    out = tmp_path / "out"
    report = recalibrate(
        served["path"],
        store.records(),
        out,
        RecalibrationSettings(holdout_fraction=0.1),
        calibrate_options=FAST,
    )
    assert report["promote"] is False
    served_m, cand_m = report["metrics"]["served"], report["metrics"]["candidate"]
    assert (
        cand_m["balanced_accuracy"] < served_m["balanced_accuracy"] or cand_m["roc_auc"] < served_m["roc_auc"]
    )
    assert any("WORSE" in r for r in report["reasons"])
    assert json.loads((out / "report.json").read_text())["promote"] is False
    assert "KEEP the bundle in service" in (out / "report.md").read_text()
    # the same held-out episodes for both, none of them in the candidate's training rows
    candidate = CalibrationBundle.load(out / "candidate")
    held = set(candidate.manifest["recalibration"]["held_out_episode_ids"])
    assert len(held) == report["held_out"]["rows"] and report["held_out"]["from_served_validation"] > 0
    merged = load_dataset(out / "D.npz")
    assert held <= set(merged.episode_id.astype(str))
    assert (
        candidate.manifest["dataset"]["rows"] == report["candidate_training_rows"] == len(merged) - len(held)
    )
    assert not held & set(candidate.manifest["validation_episode_ids"])
    assert candidate.manifest["parent"] == served["id"]


def test_a_sound_candidate_passes_and_margins_are_flags(served, tmp_path):
    store = _store(tmp_path, 80, noisy=False, seed=2)
    report = recalibrate(served["path"], store.records(), tmp_path / "out", calibrate_options=FAST)
    assert report["promote"] is True, report["reasons"]
    assert all("not worse" in r for r in report["reasons"])
    with pytest.raises(ValueError, match="margin_roc_auc"):
        RecalibrationSettings(margin_roc_auc=-0.1)


def _stack_json(run: Path, chain, root: Path) -> None:
    """The stack.json `att stack up` writes, for the chain's processes (so the commands find them)."""
    run.mkdir(parents=True)
    services = [
        {"name": n, "pid": 0, "port": p, "metrics_port": 0, "log": "", "argv": []}
        for n, p in (
            ("gateway", chain.gateway.port),
            ("scoring", chain.scoring.port),
            ("router", chain.router.port),
        )
    ]
    state = {
        "services": services,
        "host": "127.0.0.1",
        "bundle_root": str(root),
        "bundle_holders": ["scoring", "router"],
    }
    (run / "stack.json").write_text(json.dumps(state))


@pytest.mark.slow  # two calibrations with the command's default (full) settings
def test_att_recalibrate_promotes_a_sound_candidate_and_keeps_the_bundle_for_a_worse(
    served, tmp_path, capsys
):
    from testing.synthetic import start_chain
    from tools import cli as att_cli
    from tools.bundles import bundle_rows, read_registry, served_bundles

    root, run = tmp_path / "registry", tmp_path / "run"
    chain = start_chain(BACKBONE, "", bundle_root=root)
    try:
        _stack_json(run, chain, root)
        assert att_cli.main(["bundles", "promote", str(served["path"]), "--run-dir", str(run)]) == 0
        bad = _store(tmp_path / "bad", 240, noisy=True, seed=1)
        argv = ["recalibrate", "--run-dir", str(run), "--dataset", str(served["dataset"])]
        bad_run = [
            *argv,
            "--store",
            str(bad.directory),
            "--out",
            str(tmp_path / "r1"),
            "--holdout-fraction",
            "0.1",
        ]
        assert att_cli.main(bad_run) == 3
        assert "KEEP the bundle in service" in capsys.readouterr().out
        holders = read_stack_holders(run)
        assert set(served_bundles(holders, {}).values()) == {served["id"]}
        good = _store(tmp_path / "good", 80, noisy=False, seed=2)
        good_run = [*argv, "--store", str(good.directory), "--out", str(tmp_path / "r2")]
        assert att_cli.main([*good_run, "--shadow"]) == 0  # first beside the served bundle, on live traffic
        candidate = json.loads((tmp_path / "r2" / "report.json").read_text())["candidate_bundle_id"]
        assert (
            f"shadow: the gateway now scores with {candidate} beside {served['id']}"
            in capsys.readouterr().out
        )
        assert chain.gateway.gateway.shadow.bundle_id == candidate
        assert set(served_bundles(holders, {}).values()) == {served["id"]}
        assert att_cli.main(good_run) == 0
        assert f"promoted {candidate} to scoring, router" in capsys.readouterr().out
        assert set(served_bundles(holders, {}).values()) == {candidate}
        assert read_registry(root)["history"] == [served["id"], candidate]
        rows = {r["bundle_id"]: r for r in bundle_rows(root)}
        assert len(rows) == 3 and rows[candidate]["parent"] == served["id"] and rows[candidate]["in_service"]
    finally:
        chain.stop()


def read_stack_holders(run: Path):
    from tools.bundles import read_stack

    return read_stack(run).holders
