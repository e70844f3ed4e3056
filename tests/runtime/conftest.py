"""Fixtures of the runtime tests: a hand-made bundle of tiny onnx graphs (onnx.helper, no
torch), so that the bundle's tests exercise runtime/bundle.py alone; tests/export covers real
exported bundles."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pytest

from runtime.bundle import FORMAT_VERSION, STAGES, config_sha256, file_sha256
from runtime.glue import GlueParams

INPUTS = [
    {"name": "x", "dtype": "float32", "shape": ["points", 3], "dynamic_axes": {"0": "points"}},
    {"name": "idx", "dtype": "int64", "shape": ["points"], "dynamic_axes": {"0": "points"}},
]
OUTPUTS = [{"name": "y", "dtype": "float32", "shape": ["points"], "dynamic_axes": {"0": "points"}}]


def write_tiny_graph(path: Path, config_sha: str, input_names: Sequence[str] = ("x", "idx")
                     ) -> Path:
    """y = sum(x, axis=1) + float(idx), with the metadata an export writes; ``input_names``
    renames the graph's two inputs (x: (points, 3) float32, idx: (points,) int64)."""
    onnx = pytest.importorskip("onnx")
    helper = onnx.helper
    x_name, idx_name = input_names
    x = helper.make_tensor_value_info(x_name, onnx.TensorProto.FLOAT, ["points", 3])
    idx = helper.make_tensor_value_info(idx_name, onnx.TensorProto.INT64, ["points"])
    y = helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, ["points"])
    axes = helper.make_tensor("axes", onnx.TensorProto.INT64, [1], [1])
    nodes = [
        helper.make_node("ReduceSum", [x_name, "axes"], ["s"], keepdims=0),
        helper.make_node("Cast", [idx_name], ["f"], to=onnx.TensorProto.FLOAT),
        helper.make_node("Add", ["s", "f"], ["y"]),
    ]
    graph = helper.make_graph(nodes, "tiny", [x, idx], [y], initializer=[axes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 10
    helper.set_model_props(model, {"format_version": FORMAT_VERSION,
                                   "config_sha256": config_sha})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def write_tiny_bundle(root: Path) -> Path:
    """A bundle in ``root``: the four stages as :func:`write_tiny_graph`, each with the inputs
    INPUTS and outputs OUTPUTS, and the manifest of a ModelConfig with 64x48 images."""
    from train.config import ModelConfig

    cfg = json.loads(json.dumps(ModelConfig(image_size=(64, 48)).to_dict()))
    sha = config_sha256(cfg)
    glue = GlueParams.from_config(cfg)
    stages = {}
    for stage in STAGES:
        write_tiny_graph(root / f"{stage}.onnx", sha)
        stages[stage] = {"file": f"{stage}.onnx",
                         "sha256": file_sha256(root / f"{stage}.onnx"),
                         "inputs": INPUTS, "outputs": OUTPUTS}
    glue_section = {k: (list(v) if isinstance(v, tuple) else v)
                    for k, v in glue.__dict__.items()}
    manifest = {"format_version": FORMAT_VERSION, "model_config": cfg, "config_sha256": sha,
                "glue": glue_section, "classes": cfg["classes"], "stages": stages}
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return root


@pytest.fixture()
def bundle_dir(tmp_path: Path) -> Path:
    """A fresh :func:`write_tiny_bundle` directory."""
    return write_tiny_bundle(tmp_path)


@pytest.fixture(scope="session")
def tiny_graph():
    """:func:`write_tiny_graph` (path, config_sha, input_names=("x", "idx"))."""
    return write_tiny_graph


@pytest.fixture(scope="session")
def tiny_bundle_writer():
    """:func:`write_tiny_bundle` (root)."""
    return write_tiny_bundle
