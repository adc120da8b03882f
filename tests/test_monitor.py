"""The run-time monitor: chunk consistency, the functional conformal band, the per-step signals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from detector_synthetic import add_step_arrays, make_three_regime_dataset

from detector.dataset import DatasetError, load_dataset, save_dataset, split_dataset
from detector.monitor import (
    DISAGREEMENT,
    PROBE,
    FunctionalConformalBand,
    Rollouts,
    StepMonitor,
    chunk_disagreement,
)

# ----------------------------------------------------------------------------- chunk consistency


def test_chunk_disagreement_compares_the_unexecuted_tail_with_the_new_head() -> None:
    previous = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    new = np.array([[2.0, 0.0], [3.0, 1.0], [9.0, 9.0]])
    # Two actions ran: previous[2:] and new[:2] plan the same timesteps; distances 0 and 1.
    assert chunk_disagreement(previous, 2, new) == pytest.approx(0.5)
    # One ran: previous[1:4] against new[0:3]: distances 1, sqrt(2) and |(3,0)-(9,9)|.
    assert chunk_disagreement(previous, 1, new) == pytest.approx((1 + math.sqrt(2) + math.hypot(6, 9)) / 3)
    assert chunk_disagreement(previous, 0, previous) == 0.0
    # The whole previous chunk ran: nothing to compare, the signal is unknown.
    assert math.isnan(chunk_disagreement(previous, 4, new))


@pytest.mark.parametrize(
    ("previous", "executed", "new", "field"),
    [
        (np.zeros((3, 2)), 1, np.zeros((3, 3)), "new"),
        (np.zeros((3, 2)), -1, np.zeros((3, 2)), "executed"),
        (np.zeros((3, 2)), 1.5, np.zeros((3, 2)), "executed"),
        (np.full((3, 2), np.nan), 1, np.zeros((3, 2)), "previous"),
        (np.zeros(3), 1, np.zeros((3, 2)), "previous"),
    ],
)
def test_chunk_disagreement_names_bad_input(previous, executed, new, field) -> None:
    with pytest.raises(ValueError, match=field):
        chunk_disagreement(previous, executed, new)


# ----------------------------------------------------------------------------- the conformal band


def _score_trajectories(rng: np.random.Generator, n: int, steps: int = 20) -> tuple[np.ndarray, ...]:
    """Two signals with a time-varying mean and spread, AR(1) noise, varying lengths, some unknown entries."""
    tau = np.arange(steps) / steps
    mean = np.stack([2.0 + 3.0 * tau, 1.0 - tau], axis=-1)
    spread = np.stack([0.5 + tau, 0.2 + 0.0 * tau], axis=-1)
    noise = np.zeros((n, steps, 2))
    noise[:, 0] = rng.standard_normal((n, 2))
    for j in range(1, steps):
        noise[:, j] = 0.7 * noise[:, j - 1] + math.sqrt(1 - 0.49) * rng.standard_normal((n, 2))
    scores = mean + spread * noise
    scores[rng.random((n, steps)) < 0.1, 1] = np.nan
    valid = np.arange(steps)[None, :] < rng.integers(steps // 2, steps + 1, size=n)[:, None]
    progress = np.broadcast_to(tau, (n, steps)).copy()
    return scores, progress, valid


def test_band_false_alarm_rate_on_fresh_successes_is_alpha_over_many_seeds() -> None:
    alpha, n_fit, n_fresh, seeds = 0.1, 60, 400, 200
    rates = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        band = FunctionalConformalBand(alpha=alpha, random_state=seed).fit(*_score_trajectories(rng, n_fit))
        fresh = _score_trajectories(rng, n_fresh)
        rates.append(float(np.mean(band.first_alarm(*fresh) >= 0)))
    n_cal = band.n_calibration_
    k = math.ceil((n_cal + 1) * (1 - alpha))
    expected = 1 - k / (n_cal + 1)  # the exact expectation for continuous statistics
    assert expected <= alpha
    # Per seed: Beta-distributed coverage of the calibration draw plus the fresh episodes' binomial noise.
    per_seed_var = k * (n_cal + 1 - k) / ((n_cal + 1) ** 2 * (n_cal + 2)) + alpha * (1 - alpha) / n_fresh
    tolerance = 4 * math.sqrt(per_seed_var / seeds)
    assert abs(np.mean(rates) - expected) < tolerance, (np.mean(rates), expected, tolerance)
    assert np.mean(rates) <= alpha + tolerance


def test_band_follows_the_time_varying_scores_and_names_its_inputs() -> None:
    rng = np.random.default_rng(0)
    scores, progress, valid = _score_trajectories(rng, 200)
    band = FunctionalConformalBand(alpha=0.1).fit(scores, progress, valid)
    low, high = band.threshold(np.array([0.0, 0.95]))
    assert (
        high[0] - low[0] > 2.0
    )  # signal 0's mean rises by 3 over the episode: a constant threshold would not
    assert high[1] < low[1]
    # A hand-made trajectory: fine, fine, then signal 1 far above its band at step 2 (NaN at step 1 is unknown).
    trajectory = band.center_[[0, 0, 1]][None].copy()
    trajectory[0, 1, 1] = np.nan
    trajectory[0, 2, 1] += 100.0
    at = np.array([[0.0, 0.0, 0.1]])
    assert band.first_alarm(trajectory, at, np.ones((1, 3), bool)).tolist() == [2]
    assert band.first_alarm(trajectory, at, np.array([[True, True, False]])).tolist() == [-1]
    with pytest.raises(ValueError, match="alpha=0.01 needs at least 99"):
        FunctionalConformalBand(alpha=0.01).fit(scores[:40], progress[:40], valid[:40])
    with pytest.raises(ValueError, match="progress"):
        FunctionalConformalBand().fit(scores, progress[:, :3], valid)
    with pytest.raises(ValueError, match="valid"):
        FunctionalConformalBand().fit(scores, progress, valid.astype(int))
    bad = scores.copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="Inf"):
        FunctionalConformalBand().fit(bad, progress, valid)


# ----------------------------------------------------------------------------- the monitor


def _false_alarm_bound(alpha: float, n_calibration: int, n_fresh: int) -> float:
    """alpha plus 3 standard deviations of one calibration draw's false-alarm rate on n_fresh successes: the
    draw's coverage is Beta(k, n + 1 - k)-distributed, and the fresh episodes add their binomial noise."""
    k = math.ceil((n_calibration + 1) * (1 - alpha))
    beta_var = k * (n_calibration + 1 - k) / ((n_calibration + 1) ** 2 * (n_calibration + 2))
    return alpha + 3 * math.sqrt(beta_var + alpha * (1 - alpha) / n_fresh)


@pytest.fixture(scope="module")
def rollouts_dataset():
    return add_step_arrays(make_three_regime_dataset(n=500, seed=3), seed=3)


@pytest.fixture(scope="module")
def fitted(rollouts_dataset):
    ds = rollouts_dataset
    splits = split_dataset(ds.outcome, seed=0)
    monitor = StepMonitor(alpha=0.1, probe_epochs=30).fit(
        Rollouts.from_dataset(ds, splits.detector), Rollouts.from_dataset(ds, splits.mlp)
    )
    return monitor, Rollouts.from_dataset(ds, splits.validation)


def test_monitor_alarms_on_failures_and_rarely_on_successes(fitted) -> None:
    monitor, held_out = fitted
    assert monitor.alarm_signals_ == ("gmm_fused", "knn_vision", DISAGREEMENT)
    statistic = monitor.alarm_statistic(held_out)
    fired = (statistic > monitor.band_.quantile_).any(axis=1)
    successes, failures = held_out.outcome == 1, held_out.outcome == 0
    n_ok = int(successes.sum())
    assert fired[successes].mean() <= _false_alarm_bound(0.1, monitor.band_.n_calibration_, n_ok)
    assert fired[failures].mean() > 0.8  # the synthetic failures leave the successes' path
    scores = monitor.score_trajectories(held_out)
    assert np.isnan(scores["gmm_fused"][~held_out.valid]).all()
    assert np.isfinite(scores[PROBE][held_out.valid]).all()


def test_monitor_online_steps_match_the_batch_scores(fitted) -> None:
    monitor, held_out = fitted
    batch = monitor.score_trajectories(held_out)
    statistic = monitor.alarm_statistic(held_out)
    for row in np.flatnonzero(held_out.outcome == 0)[:5]:
        episode = monitor.start_episode(held_out.z_text[row])
        first = None
        for j in np.flatnonzero(held_out.valid[row]):
            disagreement = float(held_out.disagreement[row, j])
            step = episode.step(held_out.z_vis[row, j], int(held_out.t[row, j]), disagreement, probe=True)
            for name in ("gmm_fused", "knn_vision", PROBE):
                assert step.scores[name] == pytest.approx(batch[name][row, j], rel=1e-4, abs=1e-4)
            if step.fired and first is None:
                first = j
                assert set(step.fired_signals) <= set(monitor.alarm_signals_)
                assert any(step.scores[s] > step.thresholds[s] for s in step.fired_signals)
        expected = np.flatnonzero(statistic[row] > monitor.band_.quantile_)
        assert first == (int(expected[0]) if expected.size else None)
        assert episode.alarmed == (first is not None)
    episode = monitor.start_episode(held_out.z_text[0])
    with pytest.raises(ValueError, match="z_vis"):
        episode.step(np.zeros(3), 0)
    with pytest.raises(ValueError, match="t:"):
        episode.step(held_out.z_vis[0, 0], -1)
    with pytest.raises(ValueError, match="disagreement"):
        episode.step(held_out.z_vis[0, 0], 0, -1.0)
    with pytest.raises(ValueError, match="z_text"):
        monitor.start_episode(np.zeros(2))


def test_monitor_round_trips_through_its_arrays(fitted) -> None:
    monitor, held_out = fitted
    loaded = StepMonitor.from_arrays(monitor.manifest_entry(), monitor.arrays())
    a, b = monitor.score_trajectories(held_out), loaded.score_trajectories(held_out)
    for name in a:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(monitor.alarm_statistic(held_out), loaded.alarm_statistic(held_out))
    arrays = monitor.arrays()
    del arrays["bin0.reference"]
    with pytest.raises(ValueError, match="bin0.reference"):
        StepMonitor.from_arrays(monitor.manifest_entry(), arrays)
    entry = {**monitor.manifest_entry(), "alarm_signals": ["gmm_fused"]}
    with pytest.raises(ValueError, match="band has 3 signals"):
        StepMonitor.from_arrays(entry, monitor.arrays())


def test_monitor_without_disagreement_uses_the_embedding_signals(rollouts_dataset) -> None:
    ds = rollouts_dataset.subset(np.arange(len(rollouts_dataset)))
    ds.steps_action_disagreement = None
    splits = split_dataset(ds.outcome, seed=1)
    monitor = StepMonitor(alpha=0.1, probe=False).fit(
        Rollouts.from_dataset(ds, splits.detector), Rollouts.from_dataset(ds, splits.mlp)
    )
    assert monitor.alarm_signals_ == ("gmm_fused", "knn_vision")
    assert monitor.probe_ is None and monitor.probe_band_ is None


# ----------------------------------------------------------------------------- the dataset's per-step arrays


def test_step_arrays_round_trip_and_are_validated(tmp_path, rollouts_dataset) -> None:
    ds = rollouts_dataset.subset(np.arange(20))
    common = dict(
        z_vis=ds.z_vis,
        z_text=ds.z_text,
        outcome=ds.outcome,
        episode_id=ds.episode_id,
        suite=ds.suite,
        variant=ds.variant,
    )
    path = save_dataset(tmp_path / "d.npz", **common, steps=ds.step_arrays())
    loaded = load_dataset(path)
    for name, array in ds.step_arrays().items():
        np.testing.assert_array_equal(getattr(loaded, name), array)
    assert not load_dataset(save_dataset(tmp_path / "plain.npz", **common)).has_steps
    broken = dict(ds.step_arrays())
    broken["steps_valid"] = broken["steps_valid"].copy()
    broken["steps_valid"][0, :] = [False, True] + [False] * (broken["steps_valid"].shape[1] - 2)
    with pytest.raises(DatasetError, match="steps_valid: row 0"):
        save_dataset(tmp_path / "x.npz", **common, steps=broken)
    with pytest.raises(DatasetError, match="steps_t: missing"):
        save_dataset(
            tmp_path / "x.npz", **common, steps={k: v for k, v in ds.step_arrays().items() if k != "steps_t"}
        )
    wrong = {**ds.step_arrays(), "steps_t": ds.steps_t.astype(np.int64)}
    with pytest.raises(DatasetError, match="steps_t: must be int32"):
        save_dataset(tmp_path / "x.npz", **common, steps=wrong)
    negative = {**ds.step_arrays(), "steps_action_disagreement": -np.ones_like(ds.steps_action_disagreement)}
    with pytest.raises(DatasetError, match="steps_action_disagreement"):
        save_dataset(tmp_path / "x.npz", **common, steps=negative)


# ----------------------------------------------------------------------------- bundle, calibrate, evaluate


def _att(*argv: str) -> int:
    from tools.cli import main

    return main(list(argv))


def _check_routing_comparison(routing, bundle, dataset, rows) -> None:
    """The offline comparison equals the serving path replayed one episode and one chunk boundary at a time: the
    bundle's first-frame decision (a Think resolved on the row's z_text_think), then MonitorEpisode.step until
    the first alarm."""
    from detector.constants import Decision
    from detector.think import resolve_decisions

    expected = {
        name: {
            "acted": 0,
            "stopped": 0,
            "failures_stopped": 0,
            "successes_stopped": 0,
            "kept": 0,
            "averted": 0,
            "saved": 0.0,
        }
        for name in ("start_only", "monitor_only", "both")
    }
    n_ok = n_fail = 0
    for row in rows:
        valid = dataset.steps_valid[row]
        if not valid.any():
            continue
        ok = bool(dataset.outcome[row] == 1)
        n_ok, n_fail = n_ok + ok, n_fail + (not ok)
        u = bundle.score_vector(dataset.z_vis[row : row + 1], dataset.z_text[row : row + 1])
        decision = int(bundle.decide(u, bundle.classify(u))[0])
        if decision == int(Decision.THINK):
            if dataset.has_think[row]:
                u = bundle.think_score_vector(
                    dataset.z_vis[row : row + 1], dataset.z_text_think[row : row + 1]
                )
                decision = int(resolve_decisions(bundle.decide_think(u, bundle.classify_think(u)))[0])
            else:
                decision = int(Decision.ABSTAIN)
        steps = np.flatnonzero(valid)
        length = float(dataset.steps_t[row, steps[-1]] + 1)
        episode = bundle.monitor.start_episode(dataset.z_text[row])
        stop_at = None
        for j in steps:
            disagreement = float(dataset.steps_action_disagreement[row, j])
            if episode.step(dataset.steps_z_vis[row, j], int(dataset.steps_t[row, j]), disagreement).fired:
                stop_at = float(dataset.steps_t[row, j])
                break
        for name, acts, watched in (
            ("start_only", decision == int(Decision.ACT), False),
            ("monitor_only", True, True),
            ("both", decision == int(Decision.ACT), True),
        ):
            e = expected[name]
            stopped = acts and watched and stop_at is not None
            completed = acts and not stopped
            e["acted"] += acts
            e["stopped"] += stopped
            e["failures_stopped"] += stopped and not ok
            e["successes_stopped"] += stopped and ok
            e["kept"] += completed and ok
            e["averted"] += (not completed) and not ok
            e["saved"] += length - (stop_at if stopped else length) if acts else length
    assert (routing["successes"], routing["failures"]) == (n_ok, n_fail) and n_ok and n_fail
    for name, e in expected.items():
        got = routing["routings"][name]
        assert {k: got[k] for k in ("acted", "stopped", "failures_stopped", "successes_stopped")} == {
            k: e[k] for k in ("acted", "stopped", "failures_stopped", "successes_stopped")
        }, name
        assert got["successes_kept"] == pytest.approx(e["kept"] / n_ok)
        assert got["failures_averted"] == pytest.approx(e["averted"] / n_fail)
        assert got["steps_saved"] == round(e["saved"])
    r = routing["routings"]
    assert r["start_only"]["stopped"] == 0 and r["monitor_only"]["abstained_at_start"] == 0
    # Both averts every failure either one averts, and keeps only the successes both keep.
    assert r["both"]["failures_averted"] >= max(
        r["start_only"]["failures_averted"], r["monitor_only"]["failures_averted"]
    )
    assert r["both"]["successes_kept"] <= min(
        r["start_only"]["successes_kept"], r["monitor_only"]["successes_kept"]
    )
    # The synthetic failures leave the successes' path: the monitor stops some that the start let act.
    assert r["monitor_only"]["failures_stopped"] > 0


def test_calibrate_monitor_into_the_bundle_and_evaluate_it(tmp_path, rollouts_dataset, capsys) -> None:
    import json

    from detector.bundle import MONITOR_FILE, BundleError, CalibrationBundle

    ds = rollouts_dataset.subset(np.arange(320))  # smaller: two calibrations run here
    data = save_dataset(
        tmp_path / "d.npz",
        z_vis=ds.z_vis,
        z_text=ds.z_text,
        outcome=ds.outcome,
        episode_id=ds.episode_id,
        suite=ds.suite,
        variant=ds.variant,
        meta=ds.meta,
        z_text_think=ds.z_text_think,
        steps=ds.step_arrays(),
    )
    out = tmp_path / "bundle"
    argv = ("calibrate", "--dataset", str(data), "--out", str(out), "--monitor", "--alpha", "0.1")
    assert _att(*argv) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    entry = manifest["monitor"]
    assert entry["params"]["alpha"] == 0.1 and entry["calibration_rows"] == "MLP split successes"
    assert entry["alarm_signals"] == ["gmm_fused", "knn_vision", DISAGREEMENT]
    assert MONITOR_FILE in manifest["files"]
    bundle = CalibrationBundle.load(out)
    assert bundle.monitor is not None and bundle.monitor.band_.quantile_ == pytest.approx(
        entry["band_quantile"]
    )
    capsys.readouterr()
    report_dir = tmp_path / "report"
    assert (
        _att(
            "evaluate", "--bundle", str(out), "--dataset", str(data), "--report", str(report_dir), "--monitor"
        )
        == 0
    )
    report = json.loads((report_dir / "report.json").read_text())["monitor"]
    assert report["alpha"] == 0.1
    # The report is the library's evaluation of the loaded bundle on its validation rows (coverage itself is
    # tested over many seeds above; one small calibration draw says little about it).
    from detector.evaluation import evaluation_rows, monitor_metrics

    loaded = load_dataset(data)
    rows = evaluation_rows(bundle, loaded)[0]
    expected = monitor_metrics(bundle, loaded, rows)
    assert report == json.loads(json.dumps(expected))
    _check_routing_comparison(report["routing"], bundle, loaded, rows)
    markdown = (report_dir / "report.md").read_text()
    assert "## Start-only vs monitor-only vs both" in markdown and "| monitor-only |" in markdown
    assert report["false_alarm_rate"] <= _false_alarm_bound(
        0.1, entry["band_calibration_successes"], report["successes"]
    )
    assert report["failures_caught"] > 0.8 and 0.0 <= report["detection_time"] <= 1.0
    assert len(report["roc_auc_by_time"]["alarm"]) == 10 and report["roc_auc_by_time"]["alarm"][-1] > 0.9
    # By the episode's end, the shares alarmed are the false-alarm rate and the failures caught; never falling.
    by_time = report["alarmed_by_time"]
    assert by_time["failures"][-1] == pytest.approx(report["failures_caught"])
    assert by_time["successes"][-1] == pytest.approx(report["false_alarm_rate"])
    assert all(np.diff(by_time["failures"]) >= 0) and all(np.diff(by_time["successes"]) >= 0)
    assert set(report["probe_baseline"]) >= {"false_alarm_rate", "failures_caught"}
    assert (report_dir / "monitor_auc.png").stat().st_size > 0
    # A bundle without a monitor: --monitor is a clear error; a tampered monitor file fails the checksum.
    plain = tmp_path / "plain"
    assert _att("calibrate", "--dataset", str(data), "--out", str(plain)) == 0
    assert "monitor" not in json.loads((plain / "manifest.json").read_text())
    assert CalibrationBundle.load(plain).monitor is None
    assert (
        _att(
            "evaluate",
            "--bundle",
            str(plain),
            "--dataset",
            str(data),
            "--report",
            str(report_dir),
            "--monitor",
        )
        == 2
    )
    (out / MONITOR_FILE).write_bytes((out / MONITOR_FILE).read_bytes()[:-8])
    with pytest.raises(BundleError, match="monitor.safetensors sha256"):
        CalibrationBundle.load(out)


def test_calibrate_monitor_needs_the_step_arrays(tmp_path, rollouts_dataset, caplog) -> None:
    ds = rollouts_dataset.subset(np.arange(200))
    data = save_dataset(
        tmp_path / "d.npz",
        z_vis=ds.z_vis,
        z_text=ds.z_text,
        outcome=ds.outcome,
        episode_id=ds.episode_id,
        suite=ds.suite,
        variant=ds.variant,
        meta=ds.meta,
    )
    assert _att("calibrate", "--dataset", str(data), "--out", str(tmp_path / "b"), "--monitor") == 2
    assert "steps_z_vis" in caplog.text
