"""FLOPs of an ONNX graph at a given input shape, and the arithmetic of a GEMM's rate.

Counted: Conv, ConvTranspose, MatMul and Gemm, as 2 FLOPs per multiply-accumulate (bias adds,
activations, normalisation and resizing are left out: they are a few percent of a conv
net's work and not what a GEMM peak measures). Shapes come from ``onnx.shape_inference`` on
a copy of the graph whose inputs are fixed to the actual shape. ``onnx`` is imported lazily.

:func:`count_work` counts a whole graph for the roofline of a stage that is not a conv net
(point_features): every node's FLOPs (the ops above as before, 1 per output element of an
elementwise op, 1 per input element of a reduction, 7 per output element of a bilinear
GridSample: 4 multiplies and 3 adds per channel) and the bytes its tensors move through memory
when nothing is fused and no cache is reused (inputs read, outputs written; a Gather reads its
indices and the rows it gathers, a GridSample its grid and 4 corners per output element).
Given the actual inputs, it also counts the nodes after a data-dependent shape (the point
stage's NonZero over the pairs in view): their shapes come from one onnxruntime run of the graph
with every value as an output.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["FlopCount", "WorkCount", "count_flops", "count_work", "gemm_gflops", "matmul_model",
           "measure_copy_bandwidth", "measure_gemm_peak"]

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


def _fixed_shapes(model: str | Path | Any,
                  input_shapes: Mapping[str, Sequence[int]]) -> tuple[Any, dict[str, Any]]:
    """The inferred copy of ``model`` with its inputs fixed to ``input_shapes``, and the static
    shape of every value (None where inference could not give one)."""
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
    return inferred, _shapes(inferred)


def _gemm_flops(node: Any, shapes: Mapping[str, Any]) -> int | None:
    """FLOPs of one Conv / ConvTranspose / MatMul / Gemm node; None when a shape is unknown."""
    a, b = (shapes.get(n) for n in node.input[:2])
    y = shapes.get(node.output[0])
    if a is None or b is None or y is None:
        return None
    if node.op_type == "Conv":
        group = int(_attr(node, "group", 1))
        return 2 * y[0] * y[1] * int(np.prod(y[2:])) * (a[1] // group) * int(np.prod(b[2:]))
    if node.op_type == "ConvTranspose":
        group = int(_attr(node, "group", 1))
        return 2 * a[0] * a[1] * int(np.prod(a[2:])) * (y[1] // group) * int(np.prod(b[2:]))
    if node.op_type == "MatMul":
        return 2 * int(np.prod(y)) * a[-1]
    k = a[0] if int(_attr(node, "transA", 0)) else a[1]  # Gemm
    return 2 * int(np.prod(y)) * k


def count_flops(model: str | Path | Any, input_shapes: Mapping[str, Sequence[int]]) -> FlopCount:
    """FLOPs of one run of ``model`` (a path or an onnx.ModelProto) on inputs of the given
    shapes ({input name: shape}; inputs not named keep their declared shape).

    Conv: 2 * N * C_out * prod(out spatial) * (C_in / group) * prod(kernel); ConvTranspose:
    2 * N * C_in * prod(in spatial) * (C_out / group) * prod(kernel); MatMul: 2 * prod(batch)
    * M * K * N (numpy broadcasting); Gemm: 2 * M * K * N.
    """
    inferred, shapes = _fixed_shapes(model, input_shapes)
    count = FlopCount()
    for node in inferred.graph.node:
        if node.op_type not in COUNTED_OPS:
            continue
        flops = _gemm_flops(node, shapes)
        if flops is None:
            count.uncounted.append(node.name or node.op_type)
        else:
            count.add(node.op_type, int(flops))
    return count


ELEMENTWISE_OPS = frozenset({
    "Add", "Sub", "Mul", "Div", "Pow", "Sqrt", "Exp", "Log", "Neg", "Abs", "Reciprocal",
    "Relu", "LeakyRelu", "Sigmoid", "Tanh", "Clip", "Max", "Min", "Where", "Equal", "Less",
    "LessOrEqual", "Greater", "GreaterOrEqual", "And", "Or", "Not", "Floor", "Ceil", "Erf",
    "BatchNormalization", "Softmax"})
REDUCE_OPS = frozenset({"ReduceSum", "ReduceMean", "ReduceMax", "ReduceMin", "ReduceProd",
                        "ReduceSumSquare", "ArgMax", "ArgMin"})
FREE_OPS = frozenset({"Shape", "Constant", "ConstantOfShape", "Size", "Identity"})
"""Ops that move no tensor data worth counting (metadata, constants)."""
GATHER_OPS = frozenset({"Gather", "GatherElements", "GatherND"})
_DTYPE_BYTES = {1: 4, 2: 1, 3: 1, 4: 2, 5: 2, 6: 4, 7: 8, 9: 1, 10: 2, 11: 8, 12: 4, 13: 8,
                16: 2}
"""Bytes per element of the ONNX TensorProto data types (FLOAT, UINT8, INT8, ... BFLOAT16)."""


@dataclass
class WorkCount:
    """flops / bytes: the graph's FLOPs and its tensor traffic (bytes read and written, nothing
    fused, no cache reuse) over the nodes with known shapes; by_op: (FLOPs, bytes) per
    operator type; uncounted: nodes whose shapes inference could not give."""

    flops: int = 0
    bytes: int = 0
    by_op: dict[str, list[int]] = field(default_factory=dict)
    uncounted: list[str] = field(default_factory=list)

    def add(self, op: str, flops: int, nbytes: int) -> None:
        self.flops += int(flops)
        self.bytes += int(nbytes)
        row = self.by_op.setdefault(op, [0, 0])
        row[0] += int(flops)
        row[1] += int(nbytes)


def _dtypes(model: Any) -> dict[str, int]:
    g = model.graph
    out = {vi.name: vi.type.tensor_type.elem_type
           for vi in list(g.input) + list(g.value_info) + list(g.output)}
    out.update({init.name: init.data_type for init in g.initializer})
    return out


def _run_shapes(model: Any, inputs: Mapping[str, np.ndarray]) -> dict[str, tuple[int, ...]]:
    """The shape of every node output in one onnxruntime run of ``model`` on ``inputs``."""
    import onnx
    import onnxruntime as ort

    proto = onnx.ModelProto.FromString(model.SerializeToString())
    have = {o.name for o in proto.graph.output}
    names = [o for n in proto.graph.node for o in n.output if o and o not in have]
    proto.graph.output.extend(onnx.ValueInfoProto(name=n) for n in names)
    sess = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    outs = [o.name for o in sess.get_outputs()]
    return {n: tuple(int(d) for d in np.shape(v)) for n, v in zip(outs, sess.run(outs, inputs))}


def count_work(model: str | Path | Any, input_shapes: Mapping[str, Sequence[int]],
               inputs: Mapping[str, np.ndarray] | None = None) -> WorkCount:
    """FLOPs and tensor traffic of one run of ``model`` on inputs of the given shapes (the
    rules are in the module docstring); ops outside them count their traffic and no FLOPs.
    inputs: the actual arrays, for graphs whose shapes depend on the data (NonZero): the
    values that shape inference leaves open take their shapes from a run on them."""
    inferred, shapes = _fixed_shapes(model, input_shapes)
    if inputs is not None and any(v is None for v in shapes.values()):
        run = _run_shapes(inferred, inputs)
        shapes = {k: (run.get(k) if v is None else v) for k, v in shapes.items()}
        shapes.update({k: v for k, v in run.items() if k not in shapes})
    dtypes = _dtypes(inferred)

    def nbytes(name: str) -> int | None:
        if not name:
            return 0
        shape = shapes.get(name)
        if shape is None:
            return None
        return int(np.prod(shape)) * _DTYPE_BYTES.get(dtypes.get(name, 1), 4)

    count = WorkCount()
    for node in inferred.graph.node:
        op = node.op_type
        if op in FREE_OPS:
            continue
        ins = [nbytes(n) for n in node.input]
        outs = [nbytes(n) for n in node.output]
        out_shape = shapes.get(node.output[0]) if node.output else None
        if any(b is None for b in ins + outs) or out_shape is None:
            count.uncounted.append(node.name or op)
            continue
        out_elems = int(np.prod(out_shape))
        moved = sum(ins) + sum(outs)  # type: ignore[arg-type]
        flops = 0
        if op in COUNTED_OPS:
            flops = int(_gemm_flops(node, shapes) or 0)
        elif op in ELEMENTWISE_OPS:
            flops = out_elems
        elif op in REDUCE_OPS:
            in_shape = shapes.get(node.input[0])
            flops = int(np.prod(in_shape)) if in_shape is not None else 0
        elif op == "GridSample":
            flops = 7 * out_elems
            moved = ins[1] + 5 * outs[0]  # type: ignore[operator]  # grid, 4 corners, write
        elif op == "Einsum":
            flops = 2 * out_elems * _einsum_contracted(node, shapes)
        if op in GATHER_OPS:
            moved = ins[1] + 2 * outs[0]  # type: ignore[operator]  # indices, rows, write
        count.add(op, flops, moved)
    return count


def _einsum_contracted(node: Any, shapes: Mapping[str, Any]) -> int:
    """The product of the sizes of the indices an Einsum sums over (1 if none)."""
    raw = _attr(node, "equation", b"")
    equation = (raw.decode() if isinstance(raw, bytes) else str(raw)).replace(" ", "")
    lhs, _, rhs = equation.partition("->")
    sizes: dict[str, int] = {}
    for term, name in zip(lhs.split(","), node.input):
        shape = shapes.get(name)
        if shape is None or "." in term:
            return 1
        sizes.update(dict(zip(term, shape)))
    return int(np.prod([v for k, v in sizes.items() if k not in rhs] or [1]))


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


def measure_copy_bandwidth(nbytes: int, repeats: int,
                           clock: Callable[[], float] = time.perf_counter) -> dict[str, float]:
    """Best and median GB/s of copying ``nbytes`` of float32 from one array into another with
    numpy (each copy reads and writes ``nbytes``: 2 * nbytes moved), after one warm-up copy
    that also faults the pages in. Best is the limit, as for the GEMM peak."""
    n = max(1, int(nbytes) // 4)
    src = np.ones(n, dtype=np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    rates = []
    for _ in range(max(1, repeats)):
        t0 = clock()
        np.copyto(dst, src)
        rates.append(2.0 * src.nbytes / max(clock() - t0, 1e-12) / 1e9)
    return {"best_gbps": float(max(rates)), "median_gbps": float(np.median(rates)),
            "bytes": float(src.nbytes)}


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
