"""Regenerate the Python stubs of the wire contract (``proto/crt6d/v1/*.proto``).

    python proto/generate.py            # rewrite proto/crt6d/v1/*_pb2*.py(i) in place
    python -m crt6d.proto.generate      # the same, from an installed tree

``grpc_tools.protoc`` writes absolute imports rooted at the proto include path (``from crt6d.v1 import
pose_pb2``); the package is installed as ``crt6d.proto.crt6d.v1``, so :func:`fix_imports` rewrites them.
``tests/test_proto_stubs.py`` regenerates into a temporary folder and fails when the committed stubs are stale.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

PROTO_ROOT = Path(__file__).resolve().parent  # holds crt6d/v1/*.proto
PACKAGE_PREFIX = "crt6d.proto"  # import name of PROTO_ROOT
STUB_SUFFIXES = ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")

_IMPORT = re.compile(r"^(\s*)from crt6d\.v1 import ", re.MULTILINE)


def proto_files(root: Path = PROTO_ROOT) -> list[Path]:
    return sorted((root / "crt6d" / "v1").glob("*.proto"))


def fix_imports(text: str) -> str:
    """``from crt6d.v1 import x_pb2`` -> ``from crt6d.proto.crt6d.v1 import x_pb2``."""
    return _IMPORT.sub(rf"\1from {PACKAGE_PREFIX}.crt6d.v1 import ", text)


def generate(out_dir: Path, root: Path = PROTO_ROOT) -> list[Path]:
    """Run protoc on every ``.proto`` under ``root/crt6d/v1`` into ``out_dir`` (same layout); return the stubs."""
    from grpc_tools import protoc  # dev dependency (grpcio-tools)

    import grpc_tools

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    well_known = Path(grpc_tools.__file__).resolve().parent / "_proto"
    files = [str(p.relative_to(root)) for p in proto_files(root)]
    args = [
        "grpc_tools.protoc",
        f"-I{root}",
        f"-I{well_known}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *files,
    ]
    rc = protoc.main(args)
    if rc != 0:
        raise RuntimeError(f"protoc failed with exit code {rc}: {' '.join(args)}")
    stubs = sorted(p for p in (out_dir / "crt6d" / "v1").iterdir() if p.name.endswith(STUB_SUFFIXES))
    for path in stubs:
        path.write_text(fix_imports(path.read_text()))
    return stubs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=PROTO_ROOT, help="output root (default: in place)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
