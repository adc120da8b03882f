"""att_wire.options: command-line options from configuration dataclasses (parse, defaults, --help, to_argv), the
switches' one spelling, the old spellings that still work with a warning, and bad values named in the error."""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from att_wire.options import (
    ConfigError,
    OptionParser,
    add_dataclass_arguments,
    comma_list,
    config_parser,
    dataclass_from_args,
    parse_config,
    to_argv,
)


@dataclass(frozen=True)
class Settings:
    """A library's settings: more fields than a command offers."""

    alpha: float = field(default=0.1, metadata={"help": "a share"})
    bins: int = field(default=4, metadata={"help": "how many bins"})
    probe: bool = field(default=True, metadata={"help": "also fit the probe"})
    epochs: int = field(default=100, metadata={"help": "not on the command line"})


def _pair(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep:
        raise ValueError(f"expected NAME=PATH, got {text!r}")
    return name, Path(path)


@dataclass(frozen=True)
class Command:
    """A command: positionals, a list in one token, a repeated option, a renamed flag, library settings."""

    action: str = field(metadata={"help": "what to do", "positional": True, "choices": ("up", "down")})
    target: str = field(default="", metadata={"help": "which one", "positional": True})
    suites: tuple[str, ...] = field(
        default=("a",), metadata={"help": "suites", "aliases": ("suite",), **comma_list()}
    )
    dataset: tuple[tuple[str, Path], ...] = field(
        default=(),
        metadata={
            "help": "NAME=PATH, repeatable",
            "append": True,
            "parse": _pair,
            "format": lambda p: f"{p[0]}={p[1]}",
        },
    )
    timeout_s: float = field(default=60.0, metadata={"help": "deadline", "aliases": ("timeout",)})
    sync: bool = field(
        default=True,
        metadata={
            "help": "ask in the background",
            "flag": "pipelined",
            "invert": True,
            "negative_aliases": ("sync",),
        },
    )
    dry_run: bool = field(default=False, metadata={"help": "print, do not move"})
    token: str | None = field(default=None, metadata={"help": "a bearer token", "env": "OPTIONS_TEST_TOKEN"})
    ports: dict[str, int] = field(
        default_factory=dict,
        metadata={"keys": ("gateway", "router"), "flag": "{key}-port", "key_help": lambda k: f"{k} port"},
    )
    extra: dict[str, list[str]] = field(
        default_factory=dict, metadata={"help": "NAME=FLAG", "append": True, "flag": "service-arg"}
    )
    settings: Settings = field(
        default_factory=Settings,
        metadata={
            "prefix": "monitor",
            "group": "the monitor",
            "fields": {"alpha": {"default_text": "--alpha"}, "bins": {}, "probe": {}},
        },
    )
    derived: str = field(default="", metadata={"option": False})


def parser_for(cls: type) -> argparse.ArgumentParser:
    parser = OptionParser(prog="cmd")
    add_dataclass_arguments(parser, cls)
    return parser


def parse(argv: list[str]) -> Command:
    return dataclass_from_args(Command, parser_for(Command).parse_args(argv))


def test_defaults_and_every_kind_of_option():
    assert parse(["up"]) == Command(action="up")
    cmd = parse(
        [
            "--suites", "x,y", "--dataset", "L=a.npz", "--dataset", "P=b.npz", "--timeout-s", "5",
            "--pipelined", "--dry-run", "--gateway-port", "7", "--service-arg", "gateway=--x=1",
            "--service-arg", "gateway=--y", "--service-arg", "router=--z", "--monitor-alpha", "0.3",
            "--no-monitor-probe", "down", "one",
        ]
    )  # fmt: skip
    assert (cmd.action, cmd.target, cmd.suites) == ("down", "one", ("x", "y"))
    assert cmd.dataset == (("L", Path("a.npz")), ("P", Path("b.npz")))
    assert cmd.timeout_s == 5.0 and cmd.sync is False and cmd.dry_run is True
    assert cmd.ports == {"gateway": 7}
    assert cmd.extra == {"gateway": ["--x=1", "--y"], "router": ["--z"]}
    assert cmd.settings == Settings(alpha=0.3, probe=False)  # epochs is no option: its default


def test_only_the_options_given_land_in_the_namespace_and_values_fill_the_rest():
    args = parser_for(Command).parse_args(["up", "--monitor-bins", "9"])
    assert vars(args) == {"action": "up", "target": None, "monitor_bins": 9}
    built = dataclass_from_args(
        Command, args, values={"timeout_s": 3.0, "settings": {"alpha": 0.5}, "derived": "wired"}
    )
    assert (
        built.timeout_s == 3.0 and built.settings == Settings(alpha=0.5, bins=9) and built.derived == "wired"
    )
    # the options given win over the tool's values
    args = parser_for(Command).parse_args(["up", "--timeout-s", "1"])
    assert dataclass_from_args(Command, args, values={"timeout_s": 3.0}).timeout_s == 1.0


def test_a_switch_is_spelled_x_or_no_x_and_invert_says_the_opposite_of_the_field():
    assert parse(["up", "--dry-run"]).dry_run and not parse(["up", "--no-dry-run"]).dry_run
    assert parse(["up", "--no-pipelined"]).sync and not parse(["up", "--pipelined"]).sync
    assert parse(["up", "--dry-run", "--no-dry-run"]).dry_run is False  # the last one wins


def test_help_shows_each_option_its_default_and_group():
    text = parser_for(Command).format_help()
    assert "[--pipelined | --no-pipelined]" in text and "--dry-run, --no-dry-run" in text
    assert "suites (default: a)" in text and "deadline (default: 60.0)" in text
    assert "a share (default: --alpha)" in text and "the monitor:" in text
    assert "--gateway-port GATEWAY_PORT" in text and "gateway port" in text
    assert "--monitor-epochs" not in text and "--derived" not in text
    assert "--suite " not in text and "--timeout " not in text and "--sync" not in text  # old names: hidden
    assert "ask in the background (default: False)" in text  # --pipelined is off by default


def test_to_argv_round_trips_and_writes_only_what_differs():
    assert to_argv(Command(action="up")) == ["up"]
    cmd = Command(
        action="down",
        target="one",
        suites=("x", "y"),
        dataset=(("L", Path("a.npz")),),
        timeout_s=5.0,
        sync=False,
        dry_run=True,
        token="t",
        ports={"router": 9},
        extra={"gateway": ["--x=1", "--y"]},
        settings=Settings(alpha=0.3, bins=2, probe=False),
    )
    argv = to_argv(cmd)
    assert argv == [
        "--suites=x,y", "--dataset=L=a.npz", "--timeout-s=5.0", "--pipelined", "--dry-run", "--token=t",
        "--router-port=9", "--service-arg=gateway=--x=1", "--service-arg=gateway=--y", "--monitor-alpha=0.3",
        "--monitor-bins=2", "--no-monitor-probe", "down", "one",
    ]  # fmt: skip
    assert parse(argv) == cmd
    # a positional after a default one: both are written
    assert to_argv(Command(action="up", target="t")) == ["up", "t"]


def test_to_argv_refuses_what_would_read_back_otherwise():
    with pytest.raises(ValueError, match="--token: '' would be read back as None"):
        to_argv(Command(action="up", token=""))
    with pytest.raises(ValueError, match="target: '-x' would be read as an option"):
        to_argv(Command(action="up", target="-x"))
    with pytest.raises(ValueError, match="keys \\['policy'\\] cannot be written"):
        to_argv(Command(action="up", ports={"policy": 1}))


def test_old_names_still_work_with_a_warning_naming_the_new_one(caplog: pytest.LogCaptureFixture):
    with caplog.at_level(logging.WARNING, logger="att_wire.options"):
        cmd = parse(["up", "--suite", "x,y", "--timeout", "2", "--sync"])
    assert cmd.suites == ("x", "y") and cmd.timeout_s == 2.0 and cmd.sync is True
    said = caplog.messages
    assert "--suite is deprecated and goes in the next release: write --suites" in said
    assert "--timeout is deprecated and goes in the next release: write --timeout-s" in said
    assert "--sync is deprecated and goes in the next release: write --no-pipelined" in said


def test_the_older_value_form_of_a_switch_still_works(caplog: pytest.LogCaptureFixture):
    with caplog.at_level(logging.WARNING, logger="att_wire.options"):
        assert parse(["up", "--dry-run", "yes"]).dry_run
        assert not parse(["up", "--dry-run=off"]).dry_run
        assert parse(["up", "--pipelined", "true"]).sync is False
    assert caplog.messages == [
        "--dry-run yes is deprecated and goes in the next release: write --dry-run",
        "--dry-run off is deprecated and goes in the next release: write --no-dry-run",
        "--pipelined true is deprecated and goes in the next release: write --pipelined",
    ]
    caplog.clear()
    # --x=true / --x=false: what a deployment template substitutes; kept, no warning
    with caplog.at_level(logging.WARNING, logger="att_wire.options"):
        assert parse(["up", "--dry-run=true"]).dry_run and not parse(["up", "--dry-run=false"]).dry_run
    assert caplog.messages == []
    # a positional after a switch is not taken for its value
    assert parse(["--dry-run", "down"]) == Command(action="down", dry_run=True)


def test_the_warning_reaches_stderr_without_any_logging_set_up(tmp_path: Path):
    import subprocess
    import sys

    script = (
        "from dataclasses import dataclass, field\n"
        "from att_wire.options import parse_config\n"
        "@dataclass\n"
        "class C:\n"
        "    on: bool = field(default=False, metadata={'help': 'x'})\n"
        "print(parse_config(C, ['--on', 'true']))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True
    )
    assert done.stdout.strip() == "C(on=True)"
    assert "--on true is deprecated and goes in the next release: write --on" in done.stderr


def test_bad_values_are_named_in_the_error():
    def error(argv: list[str]) -> str:
        with pytest.raises(ConfigError) as err:
            dataclass_from_args(Command, config_parser(Command, exit_on_error=False).parse_args(argv))
        return str(err.value)

    assert "argument --timeout-s: --timeout-s: could not convert string to float: 'soon'" in error(
        ["up", "--timeout-s", "soon"]
    )
    assert "argument --dataset: --dataset: expected NAME=PATH, got 'x'" in error(["up", "--dataset", "x"])
    assert "argument action: invalid choice: 'sideways'" in error(["sideways"])
    assert "argument --dry-run: --dry-run: expected true/false" in error(["up", "--dry-run=maybe"])
    assert "argument --gateway-port: --gateway-port: invalid literal for int()" in error(
        ["up", "--gateway-port=x"]
    )
    assert "argument --service-arg: --service-arg: expected KEY=VALUE, got 'gateway'" in error(
        ["up", "--service-arg", "gateway"]
    )
    assert "the following arguments are required: action" in error([])


def test_env_fills_an_option_not_given(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("OPTIONS_TEST_TOKEN", " from-env ")
    assert parse(["up"]).token == "from-env"
    assert parse(["up", "--token", "given"]).token == "given"
    monkeypatch.setenv("OPTIONS_TEST_TOKEN", "")
    assert parse(["up"]).token is None


@dataclass(frozen=True)
class Required:
    port: str = field(metadata={"help": "serial port", "required": False})
    instruction: str = field(metadata={"help": "the task", "required": False})
    episodes: int = field(default=1, metadata={"help": "how many"})


def test_a_field_nothing_fills_is_named():
    with pytest.raises(ConfigError, match="the following arguments are required: --port, --instruction"):
        dataclass_from_args(Required, parser_for(Required).parse_args([]))
    assert (
        dataclass_from_args(Required, parser_for(Required).parse_args(["--port=p", "--instruction=i"])).port
        == "p"
    )
    # argparse refuses a missing required option itself when it is required there
    with pytest.raises(SystemExit):
        parse_config(Settings, ["--alpha"])


def test_a_check_of_the_dataclass_names_its_field():
    @dataclass
    class Checked:
        n: int = field(default=1, metadata={"help": "at least 1"})

        def __post_init__(self) -> None:
            if self.n < 1:
                raise ValueError(f"n: must be >= 1, got {self.n}")

    with pytest.raises(ConfigError, match="n: must be >= 1, got 0"):
        parse_config(Checked, ["--n", "0"], exit_on_error=False)
