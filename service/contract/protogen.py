"""Generate the gRPC stubs from `proto/pora/v1/*.proto` into `service/contract/_proto/` (gitignored).

Stubs are build output, never committed. `ensure_stubs()` runs on first import of
`service.contract.grpc_stubs` and regenerates when a stub is missing or older than its .proto,
so a fresh clone works with no extra step; `python -m service.contract.protogen` is the explicit
build step (the Dockerfile and README call it).

protoc writes `from pora.v1 import pora_pb2` into the grpc module (it assumes the proto root
is on sys.path); we rewrite that one import to the package path so nothing touches sys.path.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import threading
from pathlib import Path

__all__ = ["OUT_DIR", "PROTO_FILES", "PROTO_ROOT", "ensure_stubs", "generate", "stale"]

REPO = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO / "proto"
PROTO_FILES = sorted(PROTO_ROOT.glob("pora/v1/*.proto"))
OUT_DIR = Path(__file__).resolve().parent / "_proto"
_PACKAGE = "service.contract._proto"
_lock = threading.Lock()


def _outputs(proto: Path, out_dir: Path) -> list[Path]:
    rel = proto.relative_to(PROTO_ROOT).with_suffix("")
    return [out_dir / f"{rel}_pb2.py", out_dir / f"{rel}_pb2_grpc.py", out_dir / f"{rel}_pb2.pyi"]


def stale(out_dir: Path = OUT_DIR) -> bool:
    """Whether any stub is missing or older than its .proto."""
    for proto in PROTO_FILES:
        mtime = proto.stat().st_mtime
        for out in _outputs(proto, out_dir):
            if not out.exists() or out.stat().st_mtime < mtime:
                return True
    return False


def generate(out_dir: Path = OUT_DIR) -> None:
    """Run grpc_tools.protoc on every .proto; write atomically (a temp dir, then rename files)."""
    import grpc_tools
    from grpc_tools import protoc  # build-time dependency, imported only when generating

    include = str(Path(grpc_tools.__file__).parent / "_proto")
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir.parent, prefix="._proto_tmp") as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{include}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *[str(p) for p in PROTO_FILES],
        ]
        code = protoc.main(args)
        if code != 0:
            raise RuntimeError(f"protoc failed with exit code {code} for {PROTO_FILES}")
        tmp_root = Path(tmp)
        for src in sorted(tmp_root.rglob("*.py*")):
            rel = src.relative_to(tmp_root)
            text = src.read_text()
            # `from pora.v1 import pora_pb2` -> `from service.contract._proto.pora.v1 import pora_pb2`
            text = re.sub(r"^from (pora\.\S+) import", rf"from {_PACKAGE}.\1 import", text, flags=re.M)
            dest = out_dir / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            part = dest.with_suffix(dest.suffix + ".part")
            part.write_text(text)
            os.replace(part, dest)
        # Package markers, so the stubs import as service.contract._proto.pora.v1.*
        for d in [out_dir, *[p for p in out_dir.rglob("*") if p.is_dir()]]:
            (d / "__init__.py").touch()


def ensure_stubs() -> None:
    """Generate the stubs if missing or older than the .proto (safe under concurrent imports)."""
    if not stale():
        return
    with _lock:
        if stale():
            generate()


if __name__ == "__main__":
    generate()
    print(f"generated stubs for {[str(p.relative_to(REPO)) for p in PROTO_FILES]} into {OUT_DIR.relative_to(REPO)}")
    sys.exit(0)
