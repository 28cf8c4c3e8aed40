"""The checked-in ctdg_pb2.py must be what protoc makes of proto/ctdg.proto (the one source of truth)."""

import ast
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2

from ctdg_train import ctdg_pb2
from ctdg_train.dataset import schema_data

PROTO = Path(__file__).resolve().parents[2] / "proto" / "ctdg.proto"


def serialized_file_of(module_source: str) -> bytes:
    """The FileDescriptorProto bytes a generated module hands to AddSerializedFile."""
    for node in ast.walk(ast.parse(module_source)):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "AddSerializedFile":
            return node.args[0].value
    raise AssertionError("no AddSerializedFile call in the generated module")


def test_checked_in_module_matches_proto(tmp_path):
    protoc = pytest.importorskip("grpc_tools.protoc", reason="grpc_tools (pip install grpcio-tools) "
                                 "is needed to regenerate ctdg_pb2.py from proto/ctdg.proto")
    rc = protoc.main(["protoc", f"-I{PROTO.parent}", f"--python_out={tmp_path}",
                      PROTO.name])
    assert rc == 0
    regenerated = serialized_file_of((tmp_path / "ctdg_pb2.py").read_text())
    assert regenerated == ctdg_pb2.DESCRIPTOR.serialized_pb, \
        "ctdg_pb2.py is stale: regenerate it (see python_train/README.md)"


def test_schema_data_is_self_contained_descriptor_set():
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data())
    assert [f.name for f in fds.file] == ["ctdg.proto"]
    assert list(fds.file[0].dependency) == []
    assert fds.file[0].package == "ctdg"
    assert {m.name for m in fds.file[0].message_type} == {"Transition", "Outcome"}
    assert fds.file[0].SerializeToString() == ctdg_pb2.DESCRIPTOR.serialized_pb
