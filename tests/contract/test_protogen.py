"""The stubs are build output: generated from proto/ into a fresh directory, importable as the package."""

from __future__ import annotations

import os

from service.contract import protogen


def test_generate_into_a_fresh_directory(tmp_path) -> None:
    out = tmp_path / "_proto"
    assert protogen.stale(out)  # nothing there yet: a fresh clone
    protogen.generate(out)
    grpc_module = (out / "pora" / "v1" / "pora_pb2_grpc.py").read_text()
    assert "from service.contract._proto.pora.v1 import pora_pb2" in grpc_module  # the import protoc writes, rewritten
    assert (out / "pora" / "v1" / "pora_pb2.py").exists() and (out / "pora" / "v1" / "__init__.py").exists()
    assert not protogen.stale(out)
    # A stub older than its .proto is stale again (the .proto was edited after the build).
    old = min(p.stat().st_mtime for p in protogen.PROTO_FILES) - 60  # relative to the .proto, however old it is
    os.utime(out / "pora" / "v1" / "pora_pb2.py", (old, old))
    assert protogen.stale(out)


def test_the_generated_stubs_are_ignored_by_git() -> None:
    ignored = (protogen.REPO / ".gitignore").read_text().splitlines()
    assert "service/contract/_proto/" in ignored
