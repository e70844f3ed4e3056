"""Export one learned stage to ONNX, check the graph, and hold onnxruntime equal to PyTorch.

``export_stage`` traces the stage's export wrapper (``export.wrappers``) with
``torch.onnx.export(dynamo=True)`` (the torch.export-based exporter: named dynamic dimensions
shared across inputs, no Python-side control flow left in the graph). Should that exporter
fail on a stage, or its graph fail any check below, the TorchScript exporter
(``dynamo=False``, ``dynamic_axes``) is tried instead, with a warning; the exporter that
produced each graph is recorded in the file's metadata and the manifest. The checks:

1. ``onnx.checker.check_model(full_check=True)`` (with shape inference);
2. the graph's inputs and outputs must carry the wrapper's names, dtypes and shapes, with the
   dynamic axes named as the specs name them (frames, points, voxels_l, votes, proposals);
3. onnxruntime (CPU, ORT_ENABLE_ALL, as the runtime builds it) runs the wrapper's example
   inputs and a second set of different sizes (more frames, points, voxels on every level,
   votes and a different proposal count), plus any caller-given cases, and every output is
   compared with eager PyTorch.

Parity figures (per output, then the maximum over a stage's outputs):

    max_abs = max |onnx - torch|
    max_rel = max |onnx - torch| / max(max |torch|, 1e-6)

i.e. the worst absolute error in units of the output's own scale (its largest magnitude),
which stays meaningful for outputs with zeros and near-zeros where an element-wise ratio
explodes. A stage whose max_rel exceeds ``rtol`` (default 1e-4) raises :class:`ParityError`.

Opset 18: NonZero, Gather, CumSum (the point stage's pairs in view and their per-point sums as
differences of running sums) and ScatterElements(reduction=add) (the backbone's voxel means)
are stock operators there, with no custom domains. No graph uses ScatterND(reduction=add):
onnxruntime's CPU kernel races on repeated indices with more than one thread (train/rows.py).
"""

from __future__ import annotations

import inspect
import logging
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from export.wrappers import make_wrapper, wrapper_class
from runtime.bundle import StageSpec, TensorSpec, file_sha256
from train.model import ScatterDet

__all__ = [
    "EXPORTERS",
    "OPSET",
    "PARITY_RTOL",
    "ExportError",
    "ExportedStage",
    "OutputParity",
    "ParityError",
    "StageParity",
    "compare_outputs",
    "eval_mode",
    "export_stage",
    "export_stages",
    "export_wrapper",
    "ort_session",
    "relative_error",
    "run_torch",
    "stage_spec",
    "store_weights_fp16",
]

OPSET = 18
PARITY_RTOL = 1e-4
EXPORTERS = ("dynamo", "torchscript")

_ONNX_DTYPES = {onnx.TensorProto.FLOAT: "float32", onnx.TensorProto.INT64: "int64"}

Arrays = dict[str, np.ndarray]


class ParityError(RuntimeError):
    """onnxruntime does not reproduce PyTorch on an exported stage within the tolerance."""


class ExportError(RuntimeError):
    """No exporter produced a valid graph of a stage; the message holds every attempt."""


def relative_error(got: np.ndarray, ref: np.ndarray) -> float:
    """max |got - ref| / max(max |ref|, 1e-6); 0 for empty arrays (see the module docstring)."""
    if ref.size == 0:
        return 0.0
    diff = np.abs(got.astype(np.float64) - ref.astype(np.float64)).max()
    return float(diff / max(float(np.abs(ref).max()), 1e-6))


@dataclass(frozen=True)
class OutputParity:
    """One output of one case: its shape and errors (see :func:`relative_error`).

    flips: elements of a count-decoded output (the DORN depth: a count of ordinal logits
    above 0) that moved by whole decoding steps because a logit sits within float rounding
    of 0; they are left out of max_abs / max_rel and may be at most FLIP_FRACTION of it.
    """

    name: str
    shape: tuple[int, ...]
    max_abs: float
    max_rel: float
    flips: int = 0


FLIP_FRACTION = 1e-3
"""Largest share of a count-decoded output's elements allowed to differ by whole steps."""


def discrete_steps(stage: str, cfg: Any) -> dict[str, float]:
    """Outputs of ``stage`` decoded from a count, with the size of one step: the depth is
    ``depth_min + (count + 0.5) * bin_width + residual`` (train/depth.py)."""
    if stage == "image_encoder":
        return {"depth": (cfg.depth_max - cfg.depth_min) / cfg.depth_bins}
    return {}


@dataclass(frozen=True)
class StageParity:
    """onnxruntime vs PyTorch on one input case of a stage.

    case: "dummy", "dummy_resized" or a caller's name (e.g. "scene"); sizes: the size of every
    dynamic axis in this case ({"frames": 3, "points": 157, ...}).
    """

    stage: str
    case: str
    sizes: dict[str, int]
    outputs: tuple[OutputParity, ...]

    @property
    def max_abs(self) -> float:
        return max((o.max_abs for o in self.outputs), default=0.0)

    @property
    def max_rel(self) -> float:
        return max((o.max_rel for o in self.outputs), default=0.0)

    def to_dict(self) -> dict[str, Any]:
        return {
            "case": self.case,
            "sizes": dict(self.sizes),
            "max_abs": self.max_abs,
            "max_rel": self.max_rel,
            "outputs": {o.name: {"shape": list(o.shape), "max_abs": o.max_abs,
                                 "max_rel": o.max_rel, "flips": o.flips}
                        for o in self.outputs},
        }


@dataclass(frozen=True)
class ExportedStage:
    """A stage written to ``path`` and verified: its spec (sha256 of the final file), the
    exporter that produced it, the opset and the parity of every case."""

    spec: StageSpec
    path: Path
    exporter: str
    opset: int
    parity: tuple[StageParity, ...] = field(default=())

    @property
    def max_rel(self) -> float:
        return max((p.max_rel for p in self.parity), default=0.0)

    @property
    def max_abs(self) -> float:
        return max((p.max_abs for p in self.parity), default=0.0)

    def parity_dict(self, rtol: float) -> dict[str, Any]:
        return {"exporter": self.exporter, "rtol": rtol, "max_abs": self.max_abs,
                "max_rel": self.max_rel, "cases": [p.to_dict() for p in self.parity]}


def stage_spec(model_cfg: Any, stage: str, file: str = "", sha256: str = "") -> StageSpec:
    """The typed interface of a stage (from its wrapper) as a runtime StageSpec."""
    w = wrapper_class(stage)
    return StageSpec(name=stage, file=file, sha256=sha256, inputs=w.input_specs(model_cfg),
                     outputs=w.output_specs(model_cfg))


@contextmanager
def eval_mode(model: nn.Module) -> Iterator[None]:
    """Put ``model`` in eval mode (BatchNorm on running statistics) and restore every
    submodule's training flag afterwards."""
    flags = {m: m.training for m in model.modules()}
    model.eval()
    try:
        yield
    finally:
        for m, t in flags.items():
            m.training = t


def _sizes(specs: Sequence[TensorSpec], arrays: Mapping[str, np.ndarray]) -> dict[str, int]:
    out: dict[str, int] = {}
    for t in specs:
        for i, d in t.dynamic_axes.items():
            out.setdefault(d, int(arrays[t.name].shape[i]))
    return out


def _torch_args(specs: Sequence[TensorSpec], arrays: Mapping[str, np.ndarray]
                ) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(np.ascontiguousarray(arrays[t.name])) for t in specs)


def run_torch(wrapper: nn.Module, spec: StageSpec, arrays: Mapping[str, np.ndarray]) -> Arrays:
    """Eager PyTorch outputs of a wrapper, {output name: array}."""
    with torch.inference_mode():
        outs = wrapper(*_torch_args(spec.inputs, arrays))
    return {t.name: o.detach().cpu().numpy() for t, o in zip(spec.outputs, outs)}


def compare_outputs(stage: str, case: str, sizes: dict[str, int], got: Mapping[str, np.ndarray],
                    ref: Mapping[str, np.ndarray],
                    steps: Mapping[str, float] | None = None) -> StageParity:
    """Per-output errors of ``got`` against ``ref`` (shapes must agree).

    steps: outputs decoded from a count and their step size (see :func:`discrete_steps`);
    their elements that differ by one or more whole steps are counted as flips instead.
    """
    outs = []
    for name, r in ref.items():
        g = got[name]
        if g.shape != r.shape:
            raise ParityError(f"stage {stage!r} case {case!r}: output {name!r} has shape "
                              f"{g.shape} in onnxruntime, {r.shape} in PyTorch")
        flips = 0
        step = (steps or {}).get(name)
        if step and r.size:
            d = g.astype(np.float64) - r
            flipped = np.abs(d) > 0.5 * step
            flips = int(flipped.sum())
            if flips > FLIP_FRACTION * r.size:
                raise ParityError(f"stage {stage!r} case {case!r}: output {name!r} has {flips} "
                                  f"of {r.size} elements a whole step apart (more than "
                                  f"{FLIP_FRACTION:.1%})")
            g = np.where(flipped, r, g)
        diff = 0.0 if r.size == 0 else float(np.abs(g.astype(np.float64) - r).max())
        outs.append(OutputParity(name=name, shape=tuple(r.shape), max_abs=diff,
                                 max_rel=relative_error(g, r), flips=flips))
    return StageParity(stage=stage, case=case, sizes=sizes, outputs=tuple(outs))


# --------------------------------------------------------------------------------------------
# Exporters


def _dynamo_shapes(wrapper: nn.Module, specs: Sequence[TensorSpec]) -> tuple[Any, ...]:
    """torch.export dynamic_shapes: one shared ``Dim`` per axis name, grouped like the
    wrapper's forward signature (a trailing ``*args`` takes one nested tuple)."""
    dims: dict[str, Any] = {}
    per_input = [
        {i: dims.setdefault(d, torch.export.Dim(d)) for i, d in t.dynamic_axes.items()} or None
        for t in specs
    ]
    params = list(inspect.signature(wrapper.forward).parameters.values())
    fixed = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if any(p.kind == p.VAR_POSITIONAL for p in params):
        n = len(fixed)
        return (*per_input[:n], tuple(per_input[n:]))
    return tuple(per_input)


def _export_dynamo(wrapper: nn.Module, spec: StageSpec, args: tuple[torch.Tensor, ...],
                   path: Path, opset: int) -> None:
    with warnings.catch_warnings(), _quiet_logs():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper, args, str(path), dynamo=True, opset_version=opset,
            input_names=list(spec.input_names), output_names=list(spec.output_names),
            dynamic_shapes=_dynamo_shapes(wrapper, spec.inputs), external_data=False,
            optimize=True, verbose=False,
        )


def _export_torchscript(wrapper: nn.Module, spec: StageSpec, args: tuple[torch.Tensor, ...],
                        path: Path, opset: int) -> None:
    axes = {t.name: t.dynamic_axes for t in (*spec.inputs, *spec.outputs) if t.dynamic_axes}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper, args, str(path), dynamo=False, opset_version=opset,
            input_names=list(spec.input_names), output_names=list(spec.output_names),
            dynamic_axes=axes, do_constant_folding=True,
        )


_EXPORT_FNS: dict[str, Callable[..., None]] = {
    "dynamo": _export_dynamo,
    "torchscript": _export_torchscript,
}


@contextmanager
def _quiet_logs() -> Iterator[None]:
    """The dynamo exporter logs a warning per missing optional library (torchvision ops)."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def _dims(value: onnx.ValueInfoProto) -> tuple[int | str, ...]:
    return tuple(d.dim_param if d.HasField("dim_param") else
                 (d.dim_value if d.HasField("dim_value") else "?")
                 for d in value.type.tensor_type.shape.dim)


def _check_interface(model: onnx.ModelProto, spec: StageSpec) -> None:
    """Graph inputs and outputs must be the spec's, in order, with its dtypes and ranks.

    Inputs must also carry exactly the spec's shapes (static sizes, dynamic axis names).
    Outputs are normalised to the spec's shapes: the TorchScript exporter leaves some static
    output sizes symbolic; a static size that contradicts the spec is an error.
    """
    for kind, values, specs in (("input", model.graph.input, spec.inputs),
                                ("output", model.graph.output, spec.outputs)):
        names = [v.name for v in values]
        if names != [t.name for t in specs]:
            raise ExportError(f"stage {spec.name!r}: graph {kind}s {names} differ from "
                              f"{[t.name for t in specs]}")
        for v, t in zip(values, specs):
            tt = v.type.tensor_type
            dtype = _ONNX_DTYPES.get(tt.elem_type, str(tt.elem_type))
            shape = _dims(v)
            wrong = dtype != t.dtype or len(shape) != t.rank
            if kind == "input":
                wrong = wrong or shape != t.shape
            else:
                wrong = wrong or any(isinstance(g, int) and g != d
                                     for g, d in zip(shape, t.shape))
            if wrong:
                raise ExportError(f"stage {spec.name!r}: graph {kind} {t.name!r} is {dtype} "
                                  f"{shape}, expected {t.dtype} {t.shape}")
            if kind == "output":
                for dim, d in zip(tt.shape.dim, t.shape):
                    if isinstance(d, int):
                        dim.dim_value = d
                    else:
                        dim.dim_param = d


def _set_metadata(model: onnx.ModelProto, metadata: Mapping[str, str]) -> None:
    keep = [p for p in model.metadata_props if p.key not in metadata]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    for k, v in metadata.items():
        model.metadata_props.add(key=str(k), value=str(v))


FP16_MIN_ELEMENTS = 256
"""Initializers smaller than this stay float32 in :func:`store_weights_fp16` (biases, norms:
they weigh nothing, and a Cast node each would only add nodes)."""


def store_weights_fp16(model: onnx.ModelProto, min_elements: int = FP16_MIN_ELEMENTS) -> int:
    """Store ``model``'s float32 initializers in float16 where that loses nothing: each one of
    at least ``min_elements`` values, every value exactly a float16 (weights rounded to
    float16 beforehand, as ``export.no_box`` stores them), becomes a float16 initializer and a
    Cast to float32 at the head of the graph, under the original name. The graph computes
    exactly what it did (onnxruntime folds the Casts when the session is built); the file
    holds half the bytes. Returns the number of initializers converted."""
    from onnx import numpy_helper

    graph = model.graph
    kept: list[onnx.TensorProto] = []
    casts: list[onnx.NodeProto] = []
    for init in graph.initializer:
        if init.data_type == onnx.TensorProto.FLOAT and int(np.prod(init.dims)) >= min_elements:
            values = numpy_helper.to_array(init)
            half = values.astype(np.float16)
            if np.array_equal(half.astype(np.float32), values):
                kept.append(numpy_helper.from_array(half, f"{init.name}__fp16"))
                casts.append(onnx.helper.make_node(
                    "Cast", [f"{init.name}__fp16"], [init.name], to=onnx.TensorProto.FLOAT,
                    name=f"{init.name}__widen"))
                continue
        kept.append(init)
    del graph.initializer[:]
    graph.initializer.extend(kept)
    nodes = list(graph.node)
    del graph.node[:]
    graph.node.extend([*casts, *nodes])
    return len(casts)


def ort_session(path: str | Path, threads: int | None = None) -> ort.InferenceSession:
    """A CPU session built as the runtime builds it (ORT_ENABLE_ALL)."""
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads is not None:
        opts.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def _parity(wrapper: nn.Module, spec: StageSpec, path: Path,
            cases: Sequence[tuple[str, Mapping[str, np.ndarray]]]) -> list[StageParity]:
    """onnxruntime vs eager PyTorch on every case."""
    sess = ort_session(path)
    parity = []
    for case, arrays in cases:
        feed = {t.name: np.ascontiguousarray(arrays[t.name]) for t in spec.inputs}
        ref = run_torch(wrapper, spec, feed)
        got = dict(zip(spec.output_names, sess.run(list(spec.output_names), feed)))
        cfg = getattr(wrapper, "cfg", None)
        steps = discrete_steps(spec.name, cfg) if cfg is not None else {}
        parity.append(compare_outputs(spec.name, case, _sizes(spec.inputs, feed), got, ref,
                                      steps))
    return parity


def export_stage(
    model: ScatterDet,
    stage: str,
    path: str | Path,
    *,
    opset: int = OPSET,
    metadata: Mapping[str, str] | None = None,
    extra_cases: Sequence[tuple[str, Mapping[str, np.ndarray]]] = (),
    rtol: float = PARITY_RTOL,
    exporters: Sequence[str] = EXPORTERS,
    name: str | None = None,
    weights_fp16: bool = False,
) -> ExportedStage:
    """Export one stage of ``model`` (in eval mode) to ``path`` and verify it.

    name: the stage's name in the bundle when it differs from ``stage`` (the no-box
    detector's ``backbone_no_box`` is a ``backbone`` stage of another model); weights_fp16:
    store the exactly-float16 weights in float16 (:func:`store_weights_fp16`) before the
    checks, which then hold the stored graph to PyTorch.

    metadata: key/value strings written into the file's metadata_props. extra_cases: further
    (name, inputs) cases for the parity check, e.g. a real scene's stage inputs. exporters:
    tried in order ("dynamo", then "torchscript"); the first whose graph passes the checker,
    the interface check and the parity check is kept (a fallback warns with the reason).
    Raises ParityError when every exporter's graph differs from PyTorch by more than
    ``rtol`` (relative, see the module doc) on some case, ExportError when none even gave a
    valid graph; the message holds every attempt.
    """
    cls = wrapper_class(stage)
    unknown = [e for e in exporters if e not in _EXPORT_FNS]
    if unknown or not exporters:
        raise ValueError(f"exporters must be a non-empty subset of {EXPORTERS}, got "
                         f"{list(exporters)}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    cfg = model.cfg
    spec = stage_spec(cfg, stage, file=out.name)
    label = name or stage
    cases: list[tuple[str, Mapping[str, np.ndarray]]] = [
        ("dummy", cls.dummy_inputs(cfg, scale=1, seed=0)),
        ("dummy_resized", cls.dummy_inputs(cfg, scale=2, seed=1)),
        *extra_cases,
    ]
    with eval_mode(model):
        return export_wrapper(make_wrapper(model, stage), spec, cases, out, label=label,
                              opset=opset, metadata=metadata, rtol=rtol, exporters=exporters,
                              weights_fp16=weights_fp16)


def export_wrapper(
    wrapper: nn.Module,
    spec: StageSpec,
    cases: Sequence[tuple[str, Mapping[str, np.ndarray]]],
    out: Path,
    *,
    label: str,
    opset: int = OPSET,
    metadata: Mapping[str, str] | None = None,
    rtol: float = PARITY_RTOL,
    exporters: Sequence[str] = EXPORTERS,
    weights_fp16: bool = False,
) -> ExportedStage:
    """Export an eval-mode export wrapper of the interface ``spec`` to ``out`` and verify it
    on ``cases`` (the first one is traced): :func:`export_stage`'s exporters, checks and
    parity, for a stage of any module (e.g. the 2D detector, ``export.detector2d``)."""
    failures: list[str] = []
    parity_failed = False
    used = ""
    parity: list[StageParity] = []
    for exporter in exporters:
        try:
            _EXPORT_FNS[exporter](wrapper, spec, _torch_args(spec.inputs, cases[0][1]), out,
                              opset)
            graph = onnx.load(str(out))
            _check_interface(graph, spec)
            _set_metadata(graph, {"stage": label, "exporter": exporter,
                                  **(metadata or {})})
            if weights_fp16:
                store_weights_fp16(graph)
            onnx.save(graph, str(out))
            onnx.checker.check_model(str(out), full_check=True)
            parity = _parity(wrapper, spec, out, cases)
        except Exception as e:  # every failure is reported below
            failures.append(f"{exporter}: {type(e).__name__}: {str(e)[:2000]}")
            continue
        bad = [p for p in parity if p.max_rel > rtol]
        if bad:
            parity_failed = True
            failures.append(f"{exporter}: onnxruntime differs from PyTorch by more than "
                            f"rtol={rtol:g}:\n" + "\n".join(
                                f"  case {p.case!r} {p.sizes}: " + ", ".join(
                                    f"{o.name} max_rel={o.max_rel:.3g} "
                                    f"max_abs={o.max_abs:.3g}"
                                    for o in p.outputs if o.max_rel > rtol)
                                for p in bad))
            continue
        used = exporter
        break
    if not used:
        error = ParityError if parity_failed else ExportError
        raise error(f"stage {label!r}: no exporter produced a graph that passes:\n"
                    + "\n".join(failures))
    if failures:
        warnings.warn(f"stage {label!r}: exported with {used!r} after {'; '.join(failures)}",
                      RuntimeWarning, stacklevel=2)
    final = StageSpec(name=label, file=out.name, sha256=file_sha256(out), inputs=spec.inputs,
                      outputs=spec.outputs)
    return ExportedStage(spec=final, path=out, exporter=used, opset=opset, parity=tuple(parity))


def export_stages(
    model: ScatterDet,
    out_dir: str | Path,
    *,
    opset: int = OPSET,
    metadata: Mapping[str, str] | None = None,
    extra_cases: Mapping[str, Sequence[tuple[str, Mapping[str, np.ndarray]]]] | None = None,
    rtol: float = PARITY_RTOL,
    exporters: Sequence[str] = EXPORTERS,
) -> dict[str, ExportedStage]:
    """All four stages (and the reconstruction ones when the model has them) as
    ``<out_dir>/<stage>.onnx`` (see :func:`export_stage`)."""
    from export.wrappers import model_stages

    root = Path(out_dir)
    return {
        stage: export_stage(model, stage, root / f"{stage}.onnx", opset=opset, metadata=metadata,
                            extra_cases=(extra_cases or {}).get(stage, ()), rtol=rtol,
                            exporters=exporters)
        for stage in model_stages(model.cfg)
    }
