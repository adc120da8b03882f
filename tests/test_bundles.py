"""Collection mode and bundle promotion over real gRPC servers on port 0 (synthetic embedding and policy peers):
a stack with no bundle refuses StartEpisode naming the next command, a promotion reaches every bundle holder (the
gateway routing in process too) or none of them, the registry keeps parents and rolls back."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import grpc
import pytest
from metrics_page import metrics_text

from att_wire.client import GatewayClient
from att_wire.pb import gateway_pb2, gateway_pb2_grpc, scoring_pb2, scoring_pb2_grpc
from att_wire.tensors import to_proto
from detector import CalibrationBundle
from services.common.bundles import NO_BUNDLE_PREFIX
from services.common.config import cache_dir
from services.common.server import ServerConfig
from testing.synthetic import SyntheticBackbone, cached_synthetic_bundle, embeddings_by_decision, start_chain
from tools.bundles import (
    Holder,
    PromotionRefused,
    RegistryError,
    StackBundles,
    add_bundle,
    bundle_rows,
    promote,
    read_registry,
    reload_everywhere,
    rollback,
    served_bundles,
    stack_mode,
)

CACHE = cache_dir()
BACKBONE = SyntheticBackbone()


@pytest.fixture(scope="module")
def world() -> dict:
    a = cached_synthetic_bundle(CACHE, BACKBONE, seed=0)
    b = cached_synthetic_bundle(CACHE, BACKBONE, seed=1)
    bundle_a = CalibrationBundle.load(a)
    act = embeddings_by_decision(bundle_a, BACKBONE)[0]
    backbone = SyntheticBackbone(embeddings={"act task": act})
    return {
        "a": a,
        "b": b,
        "id_a": bundle_a.bundle_id,
        "id_b": CalibrationBundle.load(b).bundle_id,
        "bb": backbone,
    }


def _root_with(tmp_path: Path, *paths: Path) -> Path:
    root = tmp_path / "registry"
    root.mkdir(parents=True)
    for path in paths:
        shutil.copytree(path, root / CalibrationBundle.load(path).bundle_id)
    return root


def _holders(chain, route_in_process: bool) -> tuple[Holder, ...]:
    holders = [
        Holder("scoring", f"127.0.0.1:{chain.scoring.port}"),
        Holder("router", f"127.0.0.1:{chain.router.port}"),
    ]
    if route_in_process:
        holders.append(Holder("gateway", chain.target))
    return tuple(holders)


@pytest.mark.parametrize("route_in_process", [False, True], ids=["router-service", "route-in-process"])
def test_collection_mode_refuses_with_the_next_command_until_a_promotion(world, tmp_path, route_in_process):
    root = _root_with(tmp_path, world["a"])
    chain = start_chain(
        world["bb"],
        "",
        bundle_root=root,
        route_in_process=route_in_process,
        server=ServerConfig(metrics_port=0),
    )
    try:
        holders = _holders(chain, route_in_process)
        assert served_bundles(holders, {}) == {h.name: "" for h in holders}
        assert stack_mode(served_bundles(holders, {})).startswith("collection")
        client = GatewayClient(chain.target)
        with pytest.raises(grpc.RpcError) as refused:
            client.start_episode(world["bb"].observation("act task"))
        assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert refused.value.details().startswith(NO_BUNDLE_PREFIX)
        assert "att bundles promote" in refused.value.details()
        assert chain.gateway.gateway.open_episodes() == 0
        with grpc.insecure_channel(f"127.0.0.1:{chain.scoring.port}") as channel:
            z = embeddings_by_decision(CalibrationBundle.load(world["a"]), BACKBONE)[0]
            with pytest.raises(grpc.RpcError) as score_refused:
                scoring_pb2_grpc.ScoringStub(channel).Score(
                    scoring_pb2.ScoreRequest(z_vis=to_proto(z[0][None]), z_text=to_proto(z[1][None])),
                    timeout=5,
                )
            assert score_refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION
            info = scoring_pb2_grpc.ScoringStub(channel).GetBundleInfo(
                scoring_pb2.GetBundleInfoRequest(), timeout=5
            )
            assert info.collection_mode and not info.bundle_id

        # promotion without a restart: the same processes now route
        served = reload_everywhere(holders, world["id_a"], {}, root=root)
        assert served == {h.name: world["id_a"] for h in holders}
        assert stack_mode(served_bundles(holders, {})) == f"routing on bundle {world['id_a']}"
        start = client.start_episode(world["bb"].observation("act task"))
        assert start.bundle_id == world["id_a"]
        assert start.acts, start.reason
        client.end_episode(start.episode_id, success=True)
        client.close()
        # decisions and outcomes per bundle: the refused StartEpisode decided nothing and is not counted
        page = metrics_text(chain.gateway.handle.metrics_port)
        a = world["id_a"]
        assert f'att_bundle_decisions_total{{bundle_id="{a}",decision="act"}} 1.0' in page
        assert f'att_bundle_episodes_total{{bundle_id="{a}",outcome="success"}} 1.0' in page
        assert 'att_bundle_decisions_total{bundle_id=""' not in page
    finally:
        chain.stop()


def test_a_promotion_one_process_refuses_leaves_every_process_on_the_old_bundle(world, tmp_path):
    root = _root_with(tmp_path, world["a"], world["b"])
    chain = start_chain(world["bb"], root / world["id_a"], bundle_root=root, route_in_process=True)
    try:
        # The gateway's router reloads from a root without bundle b, as one started with another --bundle-root.
        chain.gateway.gateway.router.router.holder.root = _root_with(tmp_path / "gw", world["a"])
        holders = _holders(chain, True)
        with pytest.raises(PromotionRefused, match="every process keeps its bundle") as refused:
            reload_everywhere(holders, world["id_b"], {}, root=root)
        assert "gateway" in str(refused.value) and "NOT_FOUND" in str(refused.value)
        assert "scoring" not in str(refused.value).split(":", 1)[1]  # only the gateway refused
        assert served_bundles(holders, {}) == {h.name: world["id_a"] for h in holders}
        client = GatewayClient(chain.target)
        assert client.start_episode(world["bb"].observation("act task")).bundle_id == world["id_a"]
        client.close()
        # a process that cannot be reached refuses too, before anything is swapped
        down = (*holders, Holder("router", "127.0.0.1:1"))
        with pytest.raises(PromotionRefused, match="nothing changed"):
            reload_everywhere(down, world["id_b"], {}, root=root)
        assert served_bundles(holders, {}) == {h.name: world["id_a"] for h in holders}
    finally:
        chain.stop()


def test_registry_records_parents_and_rolls_back(world, tmp_path):
    root = tmp_path / "registry"
    chain = start_chain(world["bb"], "", bundle_root=root)
    try:
        stack = StackBundles(_holders(chain, False), root, {})
        with pytest.raises(RegistryError, match="nothing earlier"):
            rollback(stack)
        assert promote(stack, str(world["a"]))[0] == world["id_a"]
        assert promote(stack, str(world["b"]))[1] == {"scoring": world["id_b"], "router": world["id_b"]}
        rows = {r["bundle_id"]: r for r in bundle_rows(root)}
        assert rows[world["id_b"]]["parent"] == world["id_a"] and rows[world["id_a"]]["parent"] is None
        assert rows[world["id_b"]]["in_service"] and not rows[world["id_a"]]["in_service"]
        assert rows[world["id_a"]]["dataset_sha256"]  # the manifest's record of D
        assert add_bundle(root, world["b"]) == world["id_b"]  # the same bundle twice is one entry
        assert len(read_registry(root)["bundles"]) == 2

        assert rollback(stack) == (world["id_a"], {"scoring": world["id_a"], "router": world["id_a"]})
        assert served_bundles(stack.holders, {}) == {"scoring": world["id_a"], "router": world["id_a"]}
        assert read_registry(root)["history"] == [world["id_a"]]
        with pytest.raises(RegistryError, match="nothing earlier"):
            rollback(stack)
        with pytest.raises(RegistryError, match="neither a bundle id"):
            promote(stack, "no-such-bundle")
    finally:
        chain.stop()


@pytest.mark.slow
def test_from_a_checkpoint_to_a_routing_stack_in_five_commands(tmp_path, capsys):
    """The README's journey with the tiny random-weight pi0: `att stack up --checkpoint` (collection mode),
    `att sim --collect` (finding the stack by its stack.json), `att calibrate`, `att bundles promote`, and the
    same processes route. Random weights never succeed at a LIBERO task, so every collected outcome is a failure:
    before calibrating, the rollouts are relabelled by source as the bootstrap is (base = success, position shift
    = failure). What this shows is the path, real services and real LIBERO throughout, not a detector's quality."""
    import numpy as np

    from detector import load_dataset, save_dataset
    from testing.checkpoints import tiny_pi0_checkpoint
    from tools import cli as att_cli
    from tools.stack.supervisor import stack_down

    run, registry = tmp_path / "run", tmp_path / "registry"
    ports = [
        f"--{n}-{kind}port=0"
        for n in ("gateway", "embedding", "scoring", "router", "policy")
        for kind in ("", "metrics-")
    ]
    checkpoint = str(tiny_pi0_checkpoint(CACHE / "checkpoints"))
    assert (
        att_cli.main(
            [
                "stack",
                "up",
                "--checkpoint",
                checkpoint,
                "--run-dir",
                str(run),
                "--bundle-root",
                str(registry),
                *ports,
            ]
        )
        == 0
    )
    try:
        assert "COLLECTION MODE" in capsys.readouterr().out
        assert att_cli.main(["stack", "status", "--run-dir", str(run)]) == 0
        assert "mode       collection" in capsys.readouterr().out
        gateway = next(
            s for s in json.loads((run / "stack.json").read_text())["services"] if s["name"] == "gateway"
        )
        with GatewayClient(f"127.0.0.1:{gateway['port']}", timeout_s=120) as client:
            info = client.backbone_info()
            rng = np.random.default_rng(0)
            observation = {
                "images": {
                    c: rng.integers(0, 256, (info["image_height"], info["image_width"], 3), dtype=np.uint8)
                    for c in info["cameras"]
                },
                "state": rng.normal(size=info["state_dim"]).astype(np.float32),
                "instruction": "pick up the alphabet soup and place it in the basket",
            }
            with pytest.raises(grpc.RpcError) as refused:
                client.start_episode(observation)
            assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION
            assert "att bundles promote" in refused.value.details()

            collected = tmp_path / "D.npz"
            sim = [
                "sim",
                "--suites",
                "libero_object",
                "--variants",
                "base,swap",
                "--tasks",
                "0",
                "--episodes",
                "8",
            ]
            sim += [
                "--max-steps",
                "1",
                "--settle-steps",
                "0",
                "--mode",
                "baseline",
                "--workers",
                "0",
                "--no-progress",
            ]
            sim += ["--collect", str(collected), "--report", str(tmp_path / "report"), "--stack", str(run)]
            assert att_cli.main(sim) == 0
            d = load_dataset(collected)
            assert len(d) == 16 and d.backbone_id == info["backbone_id"]
            by_source = save_dataset(
                tmp_path / "D_by_source.npz",
                z_vis=d.z_vis,
                z_text=d.z_text,
                outcome=(d.variant == "base").astype(np.int8),
                episode_id=d.episode_id,
                suite=d.suite,
                variant=d.variant,
                meta={**d.meta, "labels": "by source (random weights never succeed)"},
            )
            assert att_cli.main(["calibrate", "--dataset", str(by_source), "--out", str(tmp_path / "B")]) == 0
            capsys.readouterr()
            assert att_cli.main(["bundles", "promote", str(tmp_path / "B"), "--run-dir", str(run)]) == 0
            bundle_id = json.loads((tmp_path / "B" / "manifest.json").read_text())["bundle_id"]
            assert f"promote: {bundle_id} now served by scoring, router" in capsys.readouterr().out
            assert att_cli.main(["stack", "status", "--run-dir", str(run)]) == 0
            assert f"mode       routing on bundle {bundle_id}" in capsys.readouterr().out
            assert att_cli.main(["bundles", "list", "--run-dir", str(run)]) == 0
            assert capsys.readouterr().out.startswith(f"* {bundle_id}")

            # a restarted holder comes back on its startup argv (no bundle) and is given the promoted one
            assert att_cli.main(["stack", "restart", "scoring", "--run-dir", str(run)]) == 0
            assert att_cli.main(["stack", "status", "--run-dir", str(run)]) == 0
            assert f"mode       routing on bundle {bundle_id}" in capsys.readouterr().out

            start = client.start_episode(observation)
            assert start.bundle_id == bundle_id and start.decision in ("act", "abstain") and start.reason
            client.end_episode(start.episode_id, success=False)
    finally:
        stack_down(run, grace_s=20)


def test_the_dashboard_shows_the_abstain_rate_per_bundle():
    from prometheus_client import CollectorRegistry

    from services.gateway.servicer import GatewayMetrics

    dashboard = json.loads((Path(__file__).parents[1] / "deploy" / "grafana" / "dashboard.json").read_text())
    panel = next(p for p in dashboard["panels"] if p["title"] == "Abstain rate per bundle")
    (target,) = panel["targets"]
    assert "by (bundle_id)" in target["expr"] and target["legendFormat"] == "{{bundle_id}}"
    registry = CollectorRegistry()
    GatewayMetrics(registry)
    families = {f.name: f for f in registry.collect()}
    assert "att_bundle_decisions" in families and "att_bundle_episodes" in families  # prometheus drops _total


def test_shadow_mode_counts_disagreements_and_routes_with_the_bundle_in_service(world, tmp_path):
    import numpy as np

    from tools.bundles import shadow

    root = _root_with(tmp_path, world["a"], world["b"])
    bundle_b = CalibrationBundle.load(world["b"])
    rng = np.random.default_rng(3)
    # first embeddings of each decision of bundle a, and a spread of others
    cases = embeddings_by_decision(CalibrationBundle.load(world["a"]), BACKBONE)
    embeddings = {f"case {d}": v for d, v in cases.items()}
    for i in range(12):
        scale = 1.0 + i / 2
        embeddings[f"random {i}"] = (
            (rng.normal(size=BACKBONE.vision_dim) * scale).astype(np.float32),
            (rng.normal(size=BACKBONE.text_dim) * scale).astype(np.float32),
        )
    backbone = SyntheticBackbone(embeddings=embeddings)
    chain = start_chain(backbone, root / world["id_a"], bundle_root=root, server=ServerConfig(metrics_port=0))
    try:
        stack = StackBundles(_holders(chain, False), root, {}, chain.target)
        with pytest.raises(RegistryError, match="neither a bundle id"):
            shadow(stack, "no-such-bundle-here")
        with grpc.insecure_channel(chain.target) as channel:  # the gateway's own checks
            stub = gateway_pb2_grpc.GatewayStub(channel)
            for name, code in (("nothing", "NOT_FOUND"), ("../up", "INVALID_ARGUMENT")):
                with pytest.raises(grpc.RpcError) as refused:
                    stub.ShadowBundle(gateway_pb2.ShadowBundleRequest(name=name), timeout=5)
                assert refused.value.code().name == code and refused.value.details().startswith("name: ")
        assert shadow(stack, world["id_b"]) == world["id_b"]
        client = GatewayClient(chain.target)
        expected = 0
        for instruction, (z_vis, z_text) in embeddings.items():
            start = client.start_episode(backbone.observation(instruction))
            assert start.bundle_id == world["id_a"]  # routed with the bundle in service
            u = bundle_b.score_vector(z_vis[None], z_text[None])
            shadow_decision = int(bundle_b.decide(u, bundle_b.classify(u))[0])
            expected += start.initial_decision != ("act", "think", "abstain")[shadow_decision]
        assert expected > 0, "the two bundles should disagree somewhere"
        page = metrics_text(chain.gateway.handle.metrics_port)
        a, b = world["id_a"], world["id_b"]
        line = f'att_shadow_disagreements_total{{served_bundle_id="{a}",shadow_bundle_id="{b}"}} {float(expected)}'
        assert line in page
        shadowed = sum(
            float(row.rsplit(" ", 1)[1])
            for row in page.splitlines()
            if row.startswith(f'att_shadow_decisions_total{{bundle_id="{b}"')
        )
        assert shadowed == len(embeddings)
        assert shadow(stack, "none") == ""
        client.start_episode(backbone.observation("case 0"))
        assert metrics_text(chain.gateway.handle.metrics_port).count(
            "att_shadow_decisions_total{"
        ) == page.count("att_shadow_decisions_total{")
        client.close()
    finally:
        chain.stop()


def test_att_sim_takes_the_services_from_the_stack_json_unless_flags_say_otherwise(tmp_path):
    import argparse

    from clients.sim.cli import register as register_sim
    from clients.sim.cli import resolve_targets

    run = tmp_path / "run"
    run.mkdir()
    services = [{"name": n, "port": p} for n, p in (("gateway", 7001), ("embedding", 7002), ("policy", 7005))]
    (run / "stack.json").write_text(json.dumps({"services": services, "host": "127.0.0.2", "tls_dir": None}))
    parser = argparse.ArgumentParser()
    register_sim(parser.add_subparsers())
    base = ["sim", "--suites", "libero_object", "--report", str(tmp_path / "r"), "--stack", str(run)]
    targets = resolve_targets(parser.parse_args(base))  # routed (gateway) and baseline / collect alike
    assert targets == {"gateway": "127.0.0.2:7001", "policy": "127.0.0.2:7005", "embedding": "127.0.0.2:7002"}
    assert resolve_targets(parser.parse_args([*base, "--policy", "h:1"]))["policy"] == "h:1"
    # the shared topology (att stack up's default) has no policy process: the embedding process serves Policy
    shared = [s for s in services if s["name"] != "policy"]
    state = {"services": shared, "host": "127.0.0.2", "tls_dir": None, "topology": "shared"}
    (run / "stack.json").write_text(json.dumps(state))
    assert resolve_targets(parser.parse_args(base))["policy"] == "127.0.0.2:7002"
    with pytest.raises(ValueError, match="no stack recorded"):
        resolve_targets(parser.parse_args([*base[:-1], str(tmp_path / "nothing")]))
    (run / "stack.json").write_text("{not json")
    with pytest.raises(ValueError, match="stack: .* cannot be read"):
        resolve_targets(parser.parse_args(base))


def test_the_bootstrap_refuses_a_checkpoint_without_liberos_cameras():
    from tools.bootstrap import check_libero_cameras

    check_libero_cameras({"cameras": ["image", "wrist_image"]}, Path("ckpt"))
    with pytest.raises(ValueError, match=r"checkpoint: ckpt takes cameras \['top'\] but LIBERO renders"):
        check_libero_cameras({"cameras": ["top"]}, Path("ckpt"))
