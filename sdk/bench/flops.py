"""FLOPs of an ONNX graph at a given input shape, and the arithmetic of a GEMM's rate.

Counted: Conv, ConvTranspose, MatMul and Gemm, as 2 FLOPs per multiply-accumulate (bias adds,
activations, normalisation and resizing are left out: they are a few percent of a conv
net's work and not what a GEMM peak measures). Shapes come from ``onnx.shape_inference`` on
a copy of the graph whose inputs are fixed to the actual shape. ``onnx`` is imported lazily.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FlopCount", "count_flops", "gemm_gflops", "matmul_model", "measure_gemm_peak"]

COUNTED_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")


@dataclass
class FlopCount:
    """total: FLOPs of the counted nodes; by_op: FLOPs per operator type; uncounted: counted-op
    nodes whose shapes inference could not give (their FLOPs are missing from total)."""

    total: int = 0
    by_op: dict[str, int] = field(default_factory=dict)
    uncounted: list[str] = field(default_factory=list)

    def add(self, op: str, flops: int) -> None:
        self.total += int(flops)
        self.by_op[op] = self.by_op.get(op, 0) + int(flops)


def _attr(node: Any, name: str, default: Any) -> Any:
    import onnx

    for a in node.attribute:
        if a.name == name:
            return onnx.helper.get_attribute_value(a)
    return default


def _shapes(model: Any) -> dict[str, tuple[int, ...] | None]:
    """Static shapes of every value of an inferred model (None where a dim is unknown)."""
    g = model.graph
    out: dict[str, tuple[int, ...] | None] = {}
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        dims = vi.type.tensor_type.shape.dim
        shape = tuple(int(d.dim_value) if d.HasField("dim_value") else -1 for d in dims)
        out[vi.name] = None if any(d < 0 for d in shape) else shape
    for init in g.initializer:
        out[init.name] = tuple(int(d) for d in init.dims)
    return out


def count_flops(model: str | Path | Any, input_shapes: Mapping[str, Sequence[int]]) -> FlopCount:
    """FLOPs of one run of ``model`` (a path or an onnx.ModelProto) on inputs of the given
    shapes ({input name: shape}; inputs not named keep their declared shape).

    Conv: 2 * N * C_out * prod(out spatial) * (C_in / group) * prod(kernel); ConvTranspose:
    2 * N * C_in * prod(in spatial) * (C_out / group) * prod(kernel); MatMul: 2 * prod(batch)
    * M * K * N (numpy broadcasting); Gemm: 2 * M * K * N.
    """
    import onnx

    proto = onnx.load(str(model)) if isinstance(model, (str, Path)) else model
    proto = onnx.ModelProto.FromString(proto.SerializeToString())  # a copy to fix shapes on
    for inp in proto.graph.input:
        if inp.name in input_shapes:
            shape = [int(d) for d in input_shapes[inp.name]]
            dims = inp.type.tensor_type.shape.dim
            if len(dims) != len(shape):
                raise ValueError(f"input {inp.name!r} has rank {len(dims)}, got shape {shape}")
            for d, v in zip(dims, shape):
                d.ClearField("dim_param")
                d.dim_value = v
    inferred = onnx.shape_inference.infer_shapes(proto, data_prop=True)
    shapes = _shapes(inferred)
    count = FlopCount()
    for node in inferred.graph.node:
        if node.op_type not in COUNTED_OPS:
            continue
        ins = [shapes.get(n) for n in node.input[:2]]
        outs = [shapes.get(n) for n in node.output[:1]]
        if any(s is None for s in ins + outs):
            count.uncounted.append(node.name or node.op_type)
            continue
        a, b = ins[0], ins[1]
        y = outs[0]
        assert a is not None and b is not None and y is not None  # for the type checker
        if node.op_type == "Conv":
            group = int(_attr(node, "group", 1))
            flops = 2 * y[0] * y[1] * int(np.prod(y[2:])) * (a[1] // group) * int(np.prod(b[2:]))
        elif node.op_type == "ConvTranspose":
            group = int(_attr(node, "group", 1))
            flops = 2 * a[0] * a[1] * int(np.prod(a[2:])) * (y[1] // group) * int(np.prod(b[2:]))
        elif node.op_type == "MatMul":
            k = a[-1]
            flops = 2 * int(np.prod(y)) * k
        else:  # Gemm
            k = a[0] if int(_attr(node, "transA", 0)) else a[1]
            flops = 2 * int(np.prod(y)) * k
        count.add(node.op_type, int(flops))
    return count


def gemm_gflops(m: int, k: int, n: int, seconds: float) -> float:
    """GFLOP/s of an (m, k) x (k, n) matrix product that took ``seconds``: 2 m k n / s / 1e9."""
    if seconds <= 0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    return 2.0 * m * k * n / seconds / 1e9


def measure_gemm_peak(matmul: Callable[[], Any], m: int, k: int, n: int, repeats: int,
                      clock: Callable[[], float] = time.perf_counter) -> dict[str, float]:
    """Best and median GFLOP/s of ``repeats`` calls of ``matmul`` (an (m, k) x (k, n) product),
    after one warm-up call. Best is the peak: the machine's limit is what it can reach."""
    matmul()
    rates = []
    for _ in range(max(1, repeats)):
        t0 = clock()
        matmul()
        rates.append(gemm_gflops(m, k, n, clock() - t0))
    return {"best_gflops": float(max(rates)), "median_gflops": float(np.median(rates)),
            "m": float(m), "k": float(k), "n": float(n)}


def matmul_model(n: int) -> Any:
    """An onnx.ModelProto of one float32 MatMul of two (n, n) inputs ``a`` and ``b``."""
    import onnx
    from onnx import TensorProto, helper

    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])
    b = helper.make_tensor_value_info("b", TensorProto.FLOAT, [n, n])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [n, n])
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["y"])], "gemm", [a, b], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 9)
    onnx.checker.check_model(model)
    return model
