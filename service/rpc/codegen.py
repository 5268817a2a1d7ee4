"""Regenerate the committed gRPC stubs from proto/: ``python -m service.rpc.codegen``.

protoc names modules after the proto's path (``vprloc/v1/localization.proto`` -> ``vprloc.v1``); the
stubs live in ``service/rpc/gen/vprloc/v1/``, so the one absolute import protoc writes into the
``*_pb2_grpc.py`` file is rewritten to the package path. ``tests/rpc/test_rpc.py`` regenerates them into
a temporary folder and fails if the committed stubs differ (stale).
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO / "proto"
PROTOS = ["vprloc/v1/localization.proto"]
GEN = Path(__file__).resolve().parent / "gen"
PACKAGE = "service.rpc.gen"


def generate(out_dir: Path) -> list[Path]:
    """Run protoc into ``out_dir`` (mirroring gen/) and return the written files."""
    from grpc_tools import protoc

    out_dir.mkdir(parents=True, exist_ok=True)
    args = ["protoc", f"-I{PROTO_ROOT}", f"--python_out={out_dir}", f"--pyi_out={out_dir}",
            f"--grpc_python_out={out_dir}", *[str(PROTO_ROOT / p) for p in PROTOS]]
    if protoc.main(args) != 0:
        raise RuntimeError("protoc failed")
    written = []
    for path in sorted(out_dir.rglob("*.py*")):
        text = path.read_text()
        fixed = text.replace("from vprloc.v1 import", f"from {PACKAGE}.vprloc.v1 import")
        path.write_text(fixed)
        written.append(path)
    for pkg in {p.parent for p in written} | {out_dir, out_dir / "vprloc"}:
        (pkg / "__init__.py").touch()
    return written


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        files = generate(Path(tmp))
        for path in files:
            target = GEN / path.relative_to(tmp)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_text(path.read_text())
        for pkg in [GEN, GEN / "vprloc", GEN / "vprloc" / "v1"]:
            (pkg / "__init__.py").touch()
    print(f"regenerated {len(files)} files under {GEN.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
