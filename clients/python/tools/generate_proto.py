#!/usr/bin/env python3
"""Regenerates the committed gRPC code of `lanet_client` from the repository's `proto/`.

    python clients/python/tools/generate_proto.py          # rewrite src/lanet_client/_proto/
    python clients/python/tools/generate_proto.py --check  # fail if the committed code is stale

Needs the grpcio-tools version pinned in `requirements-dev.txt`: the generated code records the
protobuf and grpcio versions that made it, so another version gives another (equally valid) text.
The generated modules import each other as `lanet.v1.…`; they are rewritten to import from inside
the package, so that installing `lanet-client` adds no top-level `lanet` module.
"""

from __future__ import annotations

import argparse
import difflib
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PACKAGE = HERE.parent / "src" / "lanet_client"
OUT = PACKAGE / "_proto"
PROTO_ROOT = HERE.parents[2] / "proto"
PROTOS = ["lanet/v1/scene.proto", "lanet/v1/predictor.proto"]
MODULES = ["scene_pb2", "predictor_pb2"]


def generate(into: Path) -> None:
    from grpc_tools import protoc  # imported here: only needed to regenerate

    into.mkdir(parents=True, exist_ok=True)
    args = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"--python_out={into}",
        f"--pyi_out={into}",
        f"--grpc_python_out={into}",
        *PROTOS,
    ]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed")
    v1 = into / "lanet" / "v1"
    for path in sorted(v1.iterdir()):
        if path.suffix not in (".py", ".pyi"):
            continue
        text = path.read_text()
        for module in MODULES:
            text = text.replace(
                f"from lanet.v1 import {module}",
                f"from lanet_client._proto.lanet.v1 import {module}",
            )
        path.write_text(text)
    for package in (into, into / "lanet", v1):
        (package / "__init__.py").write_text("")


def files(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): p.read_text()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.suffix in (".py", ".pyi")
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare instead of writing")
    args = parser.parse_args()
    if not args.check:
        if OUT.exists():
            shutil.rmtree(OUT)
        generate(OUT)
        print(f"wrote {OUT}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        fresh = Path(tmp) / "_proto"
        generate(fresh)
        want, have = files(fresh), files(OUT)
    stale = False
    for name in sorted(set(want) | set(have)):
        if want.get(name) != have.get(name):
            stale = True
            sys.stdout.writelines(
                difflib.unified_diff(
                    have.get(name, "").splitlines(keepends=True),
                    want.get(name, "").splitlines(keepends=True),
                    f"committed/{name}",
                    f"generated/{name}",
                )
            )
    if stale:
        print(
            "the committed gRPC code does not match proto/: run "
            "clients/python/tools/generate_proto.py",
            file=sys.stderr,
        )
        return 1
    print("generated gRPC code matches proto/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
