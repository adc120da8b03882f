"""Every `att` command and every service declares its options through one configuration dataclass: what to_argv
writes for a configuration, the command's own parser reads back as that configuration."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import pytest

from att_wire.options import config_parser, dataclass_from_args, parse_config, to_argv
from tools import cli


def att_options(argv: list[str], cls: type) -> Any:
    """``att ARGV`` parsed by the dispatcher's parser, then built into ``cls``."""
    return dataclass_from_args(cls, cli._parser(argv[0]).parse_args(argv))


def _commands() -> list[tuple[list[str], Any]]:
    """(the command, a configuration of it with every kind of field changed from its default)."""
    from att_wire.frames import FrameEncoding
    from clients.connection import Connection
    from clients.robot.cli import RobotClientConfig, RobotReportOptions
    from clients.robot.config import CameraSpec, ControlLoopConfig, So101HardwareConfig
    from clients.sim.cli import SimCommand
    from clients.sim.planning import RunConfig
    from detector.baselines import BaselineSettings
    from detector.calibrate import DecisionSettings, DetectorSettings, MonitorSettings
    from detector.cli import AblateOptions, CalibrateOptions, EvaluateOptions
    from services.gateway.store import ExportOptions
    from testing.checkpoints import FixturesOptions
    from tools.bundles import BundlesOptions
    from tools.certs import CertsOptions
    from tools.demo.config import DemoConfig
    from tools.expert.record import DemosOptions, RecordConfig
    from tools.recalibrate import RecalibrateOptions, RecalibrationSettings
    from tools.stack.cli import ServeCommand, StackCommand
    from tools.stack.config import StackConfig
    from tools.tokens import NewToken, TokenFile, TokenName

    run = RunConfig(
        suites=("libero_object", "libero_goal"),
        variants=("base", "swap"),
        episodes=2,
        seeds=3,
        tasks=(0, 4),
        modes=("baseline", "routed"),
        gateway="h:1",
        policy="h:2",
        embedding="h:3",
        workers=0,
        image_size=128,
        max_steps=50,
        settle_steps=0,
        actions_per_chunk=5,
        timeout_s=9.0,
        perturb="move:basket_1:0,0.2@60",
        retry_errored=True,
        frames=FrameEncoding("png", resize_at_client=False),
        progress=False,
        render_every_step=True,
        video_dir="v",
        sync=False,
        chunk_threshold=0.3,
        aggregate="latest",
        rtc=True,
        control_fps=10.0,
    )
    robot = RobotClientConfig(
        hardware=So101HardwareConfig(
            port="/dev/ttyACM0",
            cameras=(CameraSpec.parse("front=0"), CameraSpec.parse("wrist=/dev/video2:320x240@15")),
            robot_id="arm",
            calibration=Path("calibration"),
            run_lerobot_calibration=True,
            disable_torque_on_disconnect=False,
        ),
        instruction="pick up the cube",
        loop=ControlLoopConfig(
            fps=15.0,
            max_steps=100,
            max_joint_step_deg=3.0,
            actions_per_chunk=4,
            dry_run=True,
            disable_torque_on_stop=True,
            confirm_start=False,
            pipelined=True,
            chunk_threshold=0.3,
            aggregate="latest",
            rtc=True,
        ),
        episodes=3,
        gateway="10.0.0.2:50051",
        start_timeout_s=30.0,
        step_timeout_s=2.0,
        image_size=(240, 320),
        frames=FrameEncoding("jpeg", 80, resize_at_client=False),
        tags={"lab": "a", "arm": "b"},
        regime="partial",
        policy="10.0.0.2:50055",
        store=Path("runs/arm"),
        connection=Connection(token="t"),
        metrics_port=0,
    )
    return [
        (
            ["sim"],
            SimCommand(
                report=Path("r"), collect=Path("D.npz"), collect_abstained=True, stack=Path("s"), run=run
            ),
        ),
        (["robot"], robot),
        (
            ["demo"],
            DemoConfig(
                suites=("libero_object", "libero_goal"),
                tasks_per_suite=2,
                unseen_tasks=0,
                unseen_suites=("libero_spatial",),
                init_states=1,
                seeds=1,
                variants=("base",),
                workers=0,
                image_size=64,
                max_steps=-1,
                detector_config="gmm_vision",
                frames=FrameEncoding("jpeg", 75),
                calibration_seed=1,
                decision="mlp",
                alpha=0.3,
                compare_rules=False,
                baselines=(),
                monitor=False,
                monitor_alpha=0.4,
                perturb="none",
                ablate_seeds=1,
                ablate_fractions=(0.5,),
                timeout_s=30.0,
                out="o",
            ),
        ),
        (["robot", "report"], RobotReportOptions(store_dir=Path("runs/arm"), out=Path("o"))),
        (
            ["calibrate"],
            CalibrateOptions(
                dataset=Path("D.npz"),
                out=Path("b"),
                config="gmm_vision",
                seed=2,
                detector=DetectorSettings(pca_dim=8, n_components="auto", shrinkage=0.1, normalisation="l2"),
                decision=DecisionSettings(rule="conformal", alpha=0.2, abstain_alpha=0.05),
                baseline=BaselineSettings(alpha=0.3),
                monitor=True,
                monitor_settings=MonitorSettings(alpha=0.2, progress_bins=2, probe=False),
            ),
        ),
        (
            ["evaluate"],
            EvaluateOptions(
                bundle=Path("b"),
                dataset=(("LIBERO", Path("D.npz")), ("LIBERO-PRO", Path("pro.npz"))),
                report=Path("r"),
                monitor=True,
            ),
        ),
        (
            ["ablate"],
            AblateOptions(
                dataset=Path("D.npz"),
                report=Path("r"),
                seeds=2,
                fractions=(0.1, 0.5),
                baselines=(),
                baseline=BaselineSettings(alpha=0.3),
                normalisations=("l2",),
            ),
        ),
        (
            ["stack"],
            StackCommand(
                action="restart",
                name="policy-2",
                stack=StackConfig(
                    run_dir="r",
                    host="0.0.0.0",
                    ports={"gateway": 6001, "policy": 0},
                    metrics_ports={"router": 0},
                    bootstrap=True,
                    bundle_root="reg",
                    device="cuda",
                    cpu_threads=2,
                    startup_timeout_s=30.0,
                    stop_grace_s=5.0,
                    extra_args={"gateway": ["--episode-ttl-s=60", "--route-in-process"], "policy": ["--x"]},
                    topology="separate",
                    replicas={"policy": 2, "embedding": 3},
                ),
            ),
        ),
        (
            ["serve"],
            ServeCommand(name="gateway", defaults=False, args=("--route-in-process", "--bundle", "b")),
        ),
        (["certs"], CertsOptions(out="tls", hosts=("10.0.0.1", "lab"), days=30, force=True)),
        (["tokens", "add"], NewToken(file="t.json", name="arm-1", role="robot")),
        (["tokens", "list"], TokenFile(file="t.json")),
        (["tokens", "remove"], TokenName(file="t.json", name="arm-1")),
        (["episodes", "export"], ExportOptions(store="s", out="d.npz", backbone_id="bb:1")),
        (["fixtures"], FixturesOptions(kinds=("tiny_pi0", "tiny_smolvla"), out="ckpt")),
        (
            ["demos"],
            DemosOptions(
                RecordConfig(
                    root="d",
                    suites=("libero_goal",),
                    variant="swap",
                    task_ids=(0, 1, 2, 5),
                    init_states=(3, 4),
                    image_size=64,
                    seed=2,
                ),
                overwrite=True,
            ),
        ),
        (["bundles"], BundlesOptions(action="promote", bundle="b-1", run_dir="run", root="reg", token="t")),
        (
            ["recalibrate"],
            RecalibrateOptions(
                out="o",
                dataset="D.npz",
                store="s",
                run_dir="r",
                root="reg",
                promote=False,
                shadow=True,
                token="t",
                settings=RecalibrationSettings(holdout_fraction=0.5, margin_roc_auc=0.1, seed=3),
            ),
        ),
    ]


@pytest.mark.parametrize(
    "command, config", _commands(), ids=lambda v: " ".join(v) if isinstance(v, list) else ""
)
def test_every_command_reads_back_what_to_argv_writes(command: list[str], config: Any) -> None:
    argv = to_argv(config)
    assert att_options([*command, *argv], type(config)) == config


SERVICES = {
    "embedding": ("services.embedding.server", "EmbeddingServiceConfig"),
    "policy": ("services.policy.server", "PolicyServiceConfig"),
    "scoring": ("services.scoring.server", "ScoringServiceConfig"),
    "router": ("services.router.server", "RouterServiceConfig"),
    "gateway": ("services.gateway.config", "GatewayServiceConfig"),
}


def _service_configs() -> list[tuple[str, Any]]:
    import dataclasses

    configs = []
    for name, (module, cls_name) in SERVICES.items():
        cls = getattr(importlib.import_module(module), cls_name)
        default = cls()
        server = dataclasses.replace(default.server, port=7001, allow_insecure_network=True, tls_dir="/tls")
        configs.append((name, dataclasses.replace(default, server=server)))
    gateway = configs[-1][1]
    settings = dataclasses.replace(gateway.settings, actions_per_chunk=4, act_with_enriched_instruction=False)
    configs.append(("gateway", dataclasses.replace(gateway, route_in_process=True, settings=settings)))
    return configs


@pytest.mark.parametrize("name, config", _service_configs(), ids=lambda v: v if isinstance(v, str) else "")
def test_every_service_reads_back_what_to_argv_writes(name: str, config: Any) -> None:
    argv = to_argv(config)
    assert "--server-allow-insecure-network" in argv and not any("=true" in a or "=false" in a for a in argv)
    assert parse_config(type(config), argv) == config
    help_text = config_parser(type(config)).format_help()
    assert "--server-allow-insecure-network, --no-server-allow-insecure-network" in help_text


def test_the_gateway_reads_its_old_spellings_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    from services.gateway.config import GatewayServiceConfig

    with caplog.at_level("WARNING", logger="att_wire.options"):
        config = parse_config(
            GatewayServiceConfig, ["--monitor-actions-per-chunk", "4", "--route-in-process", "true"]
        )
    assert config.settings.actions_per_chunk == 4 and config.route_in_process
    assert sorted(caplog.messages) == [
        "--monitor-actions-per-chunk is deprecated and goes in the next release: write --actions-per-chunk",
        "--route-in-process true is deprecated and goes in the next release: write --route-in-process",
    ]


def test_the_embedding_service_reads_its_old_chunk_length_with_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from services.embedding.server import EmbeddingServiceConfig

    with caplog.at_level("WARNING", logger="att_wire.options"):
        config = parse_config(EmbeddingServiceConfig, ["--policy-chunk-length", "4", "--serve-policy"])
    assert config.chunk_length == 4 and config.serve_policy
    assert caplog.messages == [
        "--policy-chunk-length is deprecated and goes in the next release: write --chunk-length"
    ]


def test_the_demos_ranges_read_back(tmp_path: Path) -> None:
    from tools.expert.record import int_ranges, ranges_text

    for values in [(0, 1, 2, 3, 4), (0, 3, 7), (0, 1, 2, 5), (), (9,)]:
        assert int_ranges(ranges_text(values)) == values
    assert ranges_text((0, 1, 2, 3, 4)) == "0-4"


def test_calibrate_the_monitor_alpha_is_the_decision_rules_unless_given() -> None:
    from detector.cli import calibrate_options

    base = ["calibrate", "--dataset", "D.npz", "--out", "b", "--alpha", "0.3"]
    assert calibrate_options(cli._parser("calibrate").parse_args(base)).monitor_settings.alpha == 0.3
    given = cli._parser("calibrate").parse_args([*base, "--monitor-alpha", "0.2"])
    assert calibrate_options(given).monitor_settings.alpha == 0.2


def test_att_stack_reads_its_old_spellings_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from tools.stack.cli import config_from_args

    (tmp_path / "tls").mkdir()
    (tmp_path / "tokens.json").write_text("[]")
    old = ["--timeout", "9", "--grace", "2", "--tls-dir", str(tmp_path / "tls")]
    old += ["--auth-tokens", str(tmp_path / "tokens.json")]
    with caplog.at_level("WARNING", logger="att_wire.options"):
        config = config_from_args(cli._parser("stack").parse_args(["stack", "up", *old]))
    assert (config.startup_timeout_s, config.stop_grace_s) == (9.0, 2.0)
    assert (config.tls_dir, config.auth_tokens) == (str(tmp_path / "tls"), str(tmp_path / "tokens.json"))
    assert sorted(caplog.messages) == [
        "--auth-tokens is deprecated and goes in the next release: write --server-auth-tokens",
        "--grace is deprecated and goes in the next release: write --stop-grace-s",
        "--timeout is deprecated and goes in the next release: write --startup-timeout-s",
        "--tls-dir is deprecated and goes in the next release: write --server-tls-dir",
    ]


def test_att_stack_takes_what_the_environment_sets_unless_an_option_says_otherwise(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from tools.stack.cli import config_from_args

    monkeypatch.setenv("ATT_STACK_HOST", "0.0.0.0")
    monkeypatch.setenv("ATT_STACK_TOPOLOGY", "separate")
    monkeypatch.setenv("ATT_BUNDLE_ROOT", "reg")
    config = config_from_args(cli._parser("stack").parse_args(["stack", "up"]))
    assert (config.host, config.topology, config.bundle_root) == ("0.0.0.0", "separate", "reg")
    config = config_from_args(cli._parser("stack").parse_args(["stack", "up", "--host", "127.0.0.2"]))
    assert config.host == "127.0.0.2"


def test_the_clients_read_their_old_spellings_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    from clients.robot.cli import RobotClientConfig
    from clients.sim.cli import SimCommand

    with caplog.at_level("WARNING", logger="att_wire.options"):
        sim = att_options(["sim", "--report", "r", "--suite", "a,b", "--timeout", "5", "--sync"], SimCommand)
        robot = att_options(
            ["robot", "--port", "p", "--robot-id", "a", "--instruction", "x", "--chunk-steps", "3"],
            RobotClientConfig,
        )
    assert sim.run.suites == ("a", "b") and sim.run.timeout_s == 5.0 and sim.run.sync
    assert robot.loop.actions_per_chunk == 3
    assert sorted(caplog.messages) == [
        "--chunk-steps is deprecated and goes in the next release: write --actions-per-chunk",
        "--suite is deprecated and goes in the next release: write --suites",
        "--sync is deprecated and goes in the next release: write --no-pipelined",
        "--timeout is deprecated and goes in the next release: write --timeout-s",
    ]
    # the robot's old switches keep their names: --no-confirm, --keep-torque-on-exit
    base = ["robot", "--port", "p", "--robot-id", "a", "--instruction", "x"]
    robot = att_options([*base, "--no-confirm", "--keep-torque-on-exit"], RobotClientConfig)
    assert not robot.loop.confirm_start and not robot.hardware.disable_torque_on_disconnect


def test_att_robot_jpeg_quality_alone_still_sends_jpeg_with_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from att_wire.frames import FrameEncoding
    from clients.robot.cli import config_from_args

    base = ["robot", "--port", "p", "--robot-id", "a", "--instruction", "x"]
    with caplog.at_level("WARNING", logger="att_wire.options"):
        old = config_from_args(cli._parser("robot").parse_args([*base, "--jpeg-quality", "70"]))
    assert old.frames == FrameEncoding("jpeg", 70)
    assert caplog.messages == [
        "--jpeg-quality 70 alone is deprecated and goes in the next release: write --image-encoding jpeg "
        "--jpeg-quality N"
    ]
    caplog.clear()
    with caplog.at_level("WARNING", logger="att_wire.options"):
        new = config_from_args(
            cli._parser("robot").parse_args([*base, "--image-encoding", "png", "--jpeg-quality", "70"])
        )
    assert new.frames == FrameEncoding("png", 70) and not caplog.messages
    assert config_from_args(cli._parser("robot").parse_args(base)).frames == FrameEncoding()


def test_att_sim_still_needs_its_suites(capsys: pytest.CaptureFixture[str]) -> None:
    from clients.sim import cli as sim_cli

    args = cli._parser("sim").parse_args(["sim", "--report", "r"])
    assert sim_cli.main(args) == 2
    assert "help" not in capsys.readouterr().out
    with pytest.raises(Exception, match="the following arguments are required: --suites"):
        sim_cli.sim_command(args)


def test_att_demo_reads_its_old_switches_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    from tools.demo.config import DemoConfig

    with caplog.at_level("WARNING", logger="att_wire.options"):
        config = att_options(["demo", "--compare-rules", "false", "--monitor=no"], DemoConfig)
    assert not config.compare_rules and not config.monitor
    assert caplog.messages == [
        "--compare-rules false is deprecated and goes in the next release: write --no-compare-rules",
        "--monitor no is deprecated and goes in the next release: write --no-monitor",
    ]
    # the rerun command of the index page: what differs from the defaults, the output folder resolved
    assert DemoConfig(seeds=1, out="o").argv() == ["--seeds=1", "--out=o"]
