"""Generate Python code and type stubs for proto/att/v1 into wire/att_wire/pb.

protoc names generated modules after the .proto path (``att.v1.tensor_pb2``); we keep the files flat inside
the wire package and rewrite those imports so the package works wherever it is installed.
Only rewrites files when their content changes, so `make proto` is idempotent and cheap.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from pathlib import Path

from grpc_tools import protoc

ROOT = Path(__file__).resolve().parents[1]
PROTO_ROOT = ROOT / "proto"
OUT = ROOT / "wire" / "att_wire" / "pb"
PACKAGE = "att_wire.pb"

_IMPORT = re.compile(r"^from att\.v1 import ", re.MULTILINE)
_IMPORT_BARE = re.compile(r"^import att\.v1\.(\w+)", re.MULTILINE)


def main() -> int:
    protos = sorted(str(p.relative_to(PROTO_ROOT)) for p in (PROTO_ROOT / "att" / "v1").glob("*.proto"))
    if not protos:
        print("no .proto files under proto/att/v1", file=sys.stderr)
        return 1
    grpc_include = Path(protoc.__file__).parent / "_proto"
    # mypy-protobuf's protoc plugins live beside this interpreter (the venv's bin/).
    os.environ["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{grpc_include}",
            f"--python_out={tmp}",
            f"--grpc_python_out={tmp}",
            f"--mypy_out={tmp}",
            f"--mypy_grpc_out={tmp}",
            *protos,
        ]
        if protoc.main(args) != 0:
            print("protoc failed", file=sys.stderr)
            return 1
        OUT.mkdir(parents=True, exist_ok=True)
        written = set()
        for src in sorted((Path(tmp) / "att" / "v1").iterdir()):
            if not src.name.endswith((".py", ".pyi")):
                continue
            text = _IMPORT.sub(f"from {PACKAGE} import ", src.read_text())
            text = _IMPORT_BARE.sub(rf"import {PACKAGE}.\1", text)
            text = text.replace("att.v1.", f"{PACKAGE}.") if src.suffix == ".pyi" else text
            dst = OUT / src.name
            written.add(dst.name)
            if not dst.exists() or dst.read_text() != text:
                dst.write_text(text)
        for stale in OUT.glob("*_pb2*.py*"):
            if stale.name not in written:
                stale.unlink()
        init = OUT / "__init__.py"
        if not init.exists():
            init.write_text('"""Generated protobuf and gRPC code for att.v1 (see proto/). Do not edit."""\n')
    print(f"generated {len(written)} files for {len(protos)} protos into {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
