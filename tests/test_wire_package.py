"""The wire package on its own, as the robot side installs it: its wheel carries the generated code, the stubs
and py.typed, and a fresh venv holding only it and its three dependencies (at the pins of constraints.txt), with
no torch, no lerobot and none of the project's packages, drives a gateway running in this test process."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from detector import CalibrationBundle
from services.common.config import cache_dir
from testing.synthetic import SyntheticBackbone, cached_synthetic_bundle, embeddings_by_decision, start_chain

ROOT = Path(__file__).resolve().parents[1]
WIRE = ROOT / "wire"
DEPENDENCIES = ("grpcio", "protobuf", "numpy")
ABSENT = (
    "torch",
    "lerobot",
    "transformers",
    "sklearn",
    "prometheus_client",
    "grpc_health",
    "grpc_reflection",
    "grpc_tools",
    "services",
    "detector",
    "backbone",
    "clients",
    "testing",
    "tools",
)

pytestmark = pytest.mark.slow  # builds a venv: pip, even from its cache, takes tens of seconds


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        name, sep, version = line.partition("==")
        if sep and name.strip().lower() in DEPENDENCIES:
            pins[name.strip().lower()] = version.strip()
    assert sorted(pins) == sorted(DEPENDENCIES), pins
    return pins


def _run(args: list[str | Path], cwd: Path) -> str:
    """Runs a command of the fresh venv: none of this process's PYTHON* variables (PYTHONPATH would bring the
    project's sources back), and away from the repository."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    done = subprocess.run(
        [str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, f"{args}\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    return done.stdout


@pytest.fixture(scope="module")
def fresh_venv(tmp_path_factory):
    """(the venv's python, the wheel installed in it): wire/ built into a wheel and installed, nothing else."""
    tmp = tmp_path_factory.mktemp("wire-package")
    # pip builds in the source tree (build/, *.egg-info): build a copy, not the checkout.
    source = tmp / "wire"
    shutil.copytree(WIRE, source, ignore=shutil.ignore_patterns("__pycache__", "build", "*.egg-info"))
    # The project's pip (and its pinned setuptools for the build) does the work: the venv needs no pip of its
    # own. Made from the project's interpreter, the venv has the same base python, without its packages.
    pip = [sys.executable, "-I", "-m", "pip"]
    _run([sys.executable, "-m", "venv", "--without-pip", tmp / "venv"], cwd=tmp)
    python = tmp / "venv" / "bin" / "python"
    _run([*pip, "wheel", "-q", "--no-deps", "--no-build-isolation", source, "-w", tmp / "dist"], cwd=tmp)
    (wheel,) = (tmp / "dist").glob("att_wire-*.whl")
    _run([*pip, "--python", python, "install", "-q", "-c", ROOT / "constraints.txt", wheel], cwd=tmp)
    return python, wheel


def test_wheel_carries_every_module_the_generated_code_its_stubs_and_py_typed(fresh_venv):
    _python, wheel = fresh_venv
    names = set(zipfile.ZipFile(wheel).namelist())
    package = WIRE / "att_wire"
    sources = {
        f"att_wire/{p.relative_to(package).as_posix()}"
        for p in package.rglob("*")
        if p.suffix in (".py", ".pyi") and "__pycache__" not in p.parts
    }
    assert sources <= names, sorted(sources - names)
    for proto in sorted((ROOT / "proto" / "att" / "v1").glob("*.proto")):
        for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py", "_pb2_grpc.pyi"):
            assert f"att_wire/pb/{proto.stem}{suffix}" in names, (proto.stem, suffix)
    assert "att_wire/py.typed" in names
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA")))
    requires = re.findall(r"^Requires-Dist: (.+)$", metadata.decode(), re.MULTILINE)
    assert {r for r in requires if ";" not in r} == set(DEPENDENCIES)
    # the codecs are the images extra only: a robot sending raw frames installs neither
    extra = {r.split(";")[0].strip() for r in requires if "extra ==" in r and "images" in r}
    assert extra == {"pillow", "opencv-python-headless"} and len(requires) == len(DEPENDENCIES) + len(extra)


CHECK_IMPORTS = """
import importlib.metadata, importlib.util, json, sys
import att_wire.client
print(json.dumps({
    "att_wire": att_wire.client.__file__,
    "versions": {name: importlib.metadata.version(name) for name in sys.argv[2].split(",")},
    "importable": [name for name in sys.argv[1].split(",") if importlib.util.find_spec(name) is not None],
}))
"""


def test_fresh_venv_has_the_wire_package_and_its_pinned_dependencies_only(fresh_venv, tmp_path):
    python, _wheel = fresh_venv
    script = tmp_path / "check_imports.py"
    script.write_text(CHECK_IMPORTS)
    found = json.loads(_run([python, "-I", script, ",".join(ABSENT), ",".join(DEPENDENCIES)], cwd=tmp_path))
    assert Path(found["att_wire"]).is_relative_to(python.parent.parent / "lib"), found["att_wire"]
    assert found["versions"] == _pins()
    assert found["importable"] == []


DRIVE_GATEWAY = """
import json, sys
import grpc
import numpy as np
from att_wire.client import GatewayClient

target, instruction = sys.argv[1:3]
with GatewayClient(target, timeout_s=30) as client:
    info = client.backbone_info()
    h, w = info["image_height"], info["image_width"]
    obs = {
        "images": {camera: np.full((h, w, 3), 7, np.uint8) for camera in info["cameras"]},
        "state": np.zeros(info["state_dim"], np.float32),
        "instruction": instruction,
    }
    start = client.start_episode(obs, tags={"client": "fresh venv"})
    chunk = client.step(start.episode_id, obs)
    try:
        client.step(start.episode_id, {**obs, "state": np.zeros(info["state_dim"] + 1, np.float32)})
        refused = None
    except grpc.RpcError as exc:
        refused = [exc.code().name, exc.details()]
    end = client.end_episode(start.episode_id, True)
print(json.dumps({
    "info": {k: list(v) if isinstance(v, tuple) else v for k, v in info.items()},
    "decision": start.decision,
    "first_chunk": list(start.first_chunk.shape),
    "chunk": [list(chunk.shape), str(chunk.dtype)],
    "refused": refused,
    "end": [end.recorded, end.steps],
}))
"""


def test_fresh_venv_drives_a_running_gateway(fresh_venv, tmp_path):
    python, _wheel = fresh_venv
    backbone = SyntheticBackbone()
    path = cached_synthetic_bundle(cache_dir(), backbone)
    backbone.embeddings["act task"] = embeddings_by_decision(CalibrationBundle.load(path), backbone)[0]
    chain = start_chain(backbone, path, episode_store=tmp_path / "episodes")
    try:
        script = tmp_path / "drive_gateway.py"
        script.write_text(DRIVE_GATEWAY)
        out = json.loads(_run([python, "-I", script, chain.target, "act task"], cwd=tmp_path))
    finally:
        chain.stop()
    assert out["info"]["backbone_id"] == backbone.backbone_id
    assert out["info"]["cameras"] == list(backbone.cameras)
    assert out["decision"] == "act"
    assert out["first_chunk"] == [backbone.chunk_length, backbone.action_dim]
    assert out["chunk"] == [[backbone.chunk_length, backbone.action_dim], "float32"]
    code, details = out["refused"]
    assert code == "INVALID_ARGUMENT" and details.startswith("observation.state"), details
    assert out["end"] == [True, 1]
