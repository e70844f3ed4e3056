"""`scatterdet bench`: the quick run writes a complete report, and the arithmetic it rests on
(FLOPs from an ONNX graph, GEMM rates, growth slopes, extrapolation) is right."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench.context import SECTIONS
from bench.dense import ablation_ap, ablation_budget, extrapolate, linear_fit
from bench.flops import (
    count_flops,
    count_work,
    gemm_gflops,
    measure_copy_bandwidth,
    measure_gemm_peak,
)
from bench.scaling import classify_growth, loglog_slope

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STATUSES = {"met", "not met", "not measured"}
TARGETS = {"onnxruntime vs eager", "glue share", "points vs grid", "encoder vs GEMM peak",
           "HTTP overhead", "select_detections", "meshes", "service memory",
           "point_features roofline", "point_features vs eager", "detect p50"}


def _numbers(obj, path=""):
    """(path, value) of every int / float in a JSON value (bools left out)."""
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        yield path, obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{path}[{i}]")


@pytest.mark.slow
def test_bench_quick_writes_every_section_with_well_formed_numbers(tmp_path, tiny_scene_dir):
    from sdk.cli import main

    out = tmp_path / "bench"
    rc = main(["bench", "--quick", "--out", str(out), "--scenes", str(tiny_scene_dir),
               "--no-progress"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()

    assert report["machine"]["cpu"] and report["machine"]["versions"]["onnxruntime"]
    assert set(report["sections"]) == set(SECTIONS)
    for key, sec in report["sections"].items():
        assert sec["rows"], f"section {key} has no rows: {sec['missing']}"
        assert f"## {sec['title']}" in md
        failed = [m for m in sec["missing"] if "failed" in m]
        assert not failed, failed
        for row in sec["rows"]:
            assert row["inputs"], f"{key} row {row['name']} does not name its inputs"
            for path, v in _numbers(row):
                assert math.isfinite(v) and v >= 0, f"{key}{path} = {v}"
                if path.endswith(("_ms", "gflops")):
                    assert v > 0, f"{key}{path} = {v}"
        for name in sec["plots"]:
            assert (out / name).read_bytes()[:8] == PNG_MAGIC
            assert f"]({name})" in md
    assert len(list(out.glob("*.png"))) >= 7

    targets = {t["name"]: t for t in report["targets"]}
    assert set(targets) == TARGETS
    for t in targets.values():
        assert t["status"] in STATUSES and t["measured"]
        if t["status"] != "not measured":  # (HTTP overhead may come out below 0 on noise)
            assert math.isfinite(t["value"])
    # every target is measured in a complete quick run, except the AP half of points vs grid
    # where no ablation table exists
    assert targets["onnxruntime vs eager"]["status"] != "not measured"
    assert targets["HTTP overhead"]["status"] != "not measured"
    for name in ("select_detections", "meshes", "service memory", "point_features roofline",
                 "point_features vs eager", "detect p50"):
        assert targets[name]["status"] != "not measured", targets[name]
    stages = report["sections"]["stages"]
    # the child processes of the dense and scaling sections run the bundle's plane sweep too
    for row in report["sections"]["scaling"]["rows"]:
        assert "multiview_depth_ms" in row, f"scaling row {row['name']} has no plane sweep"
    no_box = [r for r in stages["rows"] if r["name"].startswith("detect without 2D boxes")]
    passes = stages["data"]["no_box"]["passes"]
    assert len(no_box) == (2 if passes > 1 else 1) and f"{passes} pass" in no_box[0]["name"]
    memory = report["sections"]["service"]["data"]["memory_load"]
    assert len(memory["after_burst_mib"]) == memory["bursts"] and memory["ok"] > 0
    assert "## Targets" in md and "## What is missing" in md


def _conv_model(group: int = 1):
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.zeros((8, 4 // group, 3, 3), np.float32), "w")
    b = numpy_helper.from_array(np.zeros(8, np.float32), "b")
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["frames", 4, 10, 12])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["frames", 8, 10, 12])
    conv = helper.make_node("Conv", ["x", "w", "b"], ["c"], pads=[1, 1, 1, 1], group=group)
    relu = helper.make_node("Relu", ["c"], ["y"])
    graph = helper.make_graph([conv, relu], "g", [x], [y], initializer=[w, b])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    return model


def _sampling_model():
    """GridSample of (F, 6, 10, 12) maps at (F, 1, P, 2) grid points, then a ReduceSum over
    the frames and a Gather of 5 rows: every count of count_work's rules by hand."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    maps = helper.make_tensor_value_info("maps", TensorProto.FLOAT, ["F", 6, 10, 12])
    grid = helper.make_tensor_value_info("grid", TensorProto.FLOAT, ["F", 1, "P", 2])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [5, 6])
    rows = numpy_helper.from_array(np.arange(5, dtype=np.int64), "rows")
    axes = numpy_helper.from_array(np.array([0, 2], dtype=np.int64), "axes")
    nodes = [helper.make_node("GridSample", ["maps", "grid"], ["s"]),  # (F, 6, 1, P)
             helper.make_node("ReduceSum", ["s", "axes"], ["r"], keepdims=0),  # (6, P)
             helper.make_node("Transpose", ["r"], ["t"], perm=[1, 0]),  # (P, 6)
             helper.make_node("Gather", ["t", "rows"], ["y"], axis=0)]  # (5, 6)
    graph = helper.make_graph(nodes, "g", [maps, grid], [y], initializer=[rows, axes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    onnx.checker.check_model(model)
    return model


def test_count_work_follows_its_rules_for_sampling_reduction_and_gather():
    f, p = 3, 7
    w = count_work(_sampling_model(), {"maps": (f, 6, 10, 12), "grid": (f, 1, p, 2)})
    sampled = f * 6 * p  # GridSample output elements
    assert w.uncounted == []
    assert w.by_op["GridSample"] == [7 * sampled, 4 * (f * p * 2) + 5 * 4 * sampled]
    assert w.by_op["ReduceSum"] == [sampled, 4 * sampled + 8 * 2 + 4 * 6 * p]
    assert w.by_op["Transpose"] == [0, 2 * 4 * 6 * p]
    assert w.by_op["Gather"] == [0, 8 * 5 + 2 * 4 * 5 * 6]
    assert w.flops == 8 * sampled and w.bytes == sum(b for _, b in w.by_op.values())


def test_count_work_takes_data_dependent_shapes_from_a_run():
    """Rows gathered at NonZero's indices: shape inference leaves the row count open, the run
    on the actual inputs gives it."""
    from onnx import TensorProto, helper, numpy_helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N"])
    table = helper.make_tensor_value_info("table", TensorProto.FLOAT, ["N", 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, 4])
    zero = numpy_helper.from_array(np.zeros((), dtype=np.float32), "zero")
    axes = numpy_helper.from_array(np.zeros(1, dtype=np.int64), "axes")
    nodes = [helper.make_node("Greater", ["x", "zero"], ["pos"]),
             helper.make_node("NonZero", ["pos"], ["nz"]),  # (1, Q)
             helper.make_node("Squeeze", ["nz", "axes"], ["idx"]),  # (Q,)
             helper.make_node("Gather", ["table", "idx"], ["y"], axis=0)]  # (Q, 4)
    graph = helper.make_graph(nodes, "g", [x, table], [y], initializer=[zero, axes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    feed = {"x": np.array([1, -1, 2, 0, 3, -5], dtype=np.float32),
            "table": np.ones((6, 4), dtype=np.float32)}
    shapes = {k: v.shape for k, v in feed.items()}
    assert "Gather" in count_work(model, shapes).uncounted  # unnamed nodes go by op
    w = count_work(model, shapes, feed)
    assert w.uncounted == []
    assert w.by_op["Gather"] == [0, 8 * 3 + 2 * 4 * 3 * 4]  # 3 indices, 3 rows of 4 floats
    assert w.by_op["NonZero"] == [0, 6 + 8 * 3]


def test_copy_bandwidth_counts_a_read_and_a_write_per_copy():
    ticks = iter(range(100))
    r = measure_copy_bandwidth(4 << 20, repeats=3, clock=lambda: float(next(ticks)))
    assert r["bytes"] == 4 << 20
    assert r["best_gbps"] == pytest.approx(2 * (4 << 20) / 1.0 / 1e9)  # one tick per copy


def test_count_flops_of_one_conv_at_the_given_batch():
    pytest.importorskip("onnx")
    count = count_flops(_conv_model(), {"x": (2, 4, 10, 12)})
    # 2 FLOPs x N=2 x C_out=8 x 10 x 12 outputs x C_in=4 x 3 x 3 kernel
    assert count.total == 2 * 2 * 8 * 10 * 12 * 4 * 3 * 3 == 138_240
    assert count.by_op == {"Conv": 138_240} and count.uncounted == []
    assert count_flops(_conv_model(), {"x": (5, 4, 10, 12)}).total == 138_240 * 5 // 2


def test_count_flops_of_grouped_conv_and_matmul_and_gemm(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    assert count_flops(_conv_model(group=2), {"x": (1, 4, 10, 12)}).total == \
        2 * 8 * 10 * 12 * 2 * 3 * 3
    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, ["n", 6, 5])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["rows", 3])
    w = numpy_helper.from_array(np.zeros((5, 7), np.float32), "w")
    g = numpy_helper.from_array(np.zeros((3, 7), np.float32), "g")  # Gemm B, transB=1
    nodes = [helper.make_node("MatMul", ["a", "w"], ["m"]),           # (n, 6, 7)
             helper.make_node("Reshape", ["m", "shape"], ["r"]),      # (6n, 7)
             helper.make_node("Gemm", ["r", "g"], ["y"], transB=1)]   # (6n, 3)
    shape = numpy_helper.from_array(np.array([-1, 7], np.int64), "shape")
    graph = helper.make_graph(nodes, "g", [a], [y], initializer=[w, g, shape])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, tmp_path / "m.onnx")
    count = count_flops(tmp_path / "m.onnx", {"a": (4, 6, 5)})
    assert count.by_op == {"MatMul": 2 * 4 * 6 * 5 * 7, "Gemm": 2 * 24 * 7 * 3}


def test_count_flops_rejects_a_shape_of_the_wrong_rank():
    pytest.importorskip("onnx")
    with pytest.raises(ValueError, match="rank"):
        count_flops(_conv_model(), {"x": (2, 4, 10)})


def test_gemm_gflops_is_two_m_k_n_over_seconds():
    assert gemm_gflops(1000, 1000, 1000, 2.0) == pytest.approx(1.0)
    assert gemm_gflops(2048, 2048, 2048, 0.0573) == pytest.approx(2 * 2048**3 / 0.0573 / 1e9)
    with pytest.raises(ValueError, match="seconds"):
        gemm_gflops(1, 1, 1, 0.0)


def test_measure_gemm_peak_takes_the_best_of_the_timed_calls():
    durations = iter([2.0, 1.0, 4.0])  # seconds of the three timed calls
    now = [0.0]
    calls = []

    def clock():
        return now[0]

    def matmul():
        calls.append(1)
        if len(calls) > 1:  # the first call is the untimed warm-up
            now[0] += next(durations)

    out = measure_gemm_peak(matmul, 1000, 1000, 1000, repeats=3, clock=clock)
    assert len(calls) == 4
    assert out["best_gflops"] == pytest.approx(2.0)  # 2e9 FLOPs in 1 s
    assert out["median_gflops"] == pytest.approx(1.0)  # rates 1, 2, 0.5


def test_growth_slopes_tell_linear_from_levelling_off():
    frames = [10, 25, 50, 100, 200]
    assert loglog_slope(frames, [3 * f for f in frames]) == pytest.approx(1.0)
    capped = [min(f, 50) * 10 for f in frames]
    assert loglog_slope(frames[-3:], capped[-3:]) == pytest.approx(0.0, abs=1e-12)
    assert classify_growth(1.0) == "grows linearly"
    assert classify_growth(0.0) == "levels off"
    assert classify_growth(0.5) == "grows sub-linearly"
    assert classify_growth(loglog_slope([10], [1.0])) == "too few points"


def test_the_dense_rows_ap_and_budget_come_from_the_ablation_table(tmp_path):
    def table(name, steps):
        path = tmp_path / name
        path.write_text(json.dumps({"detect_steps": steps, "rows": {
            "ps": {"metrics": {"mean": {"ap@0.25": 0.665, "ap@0.5": 0.211}}},
            "gs": {"metrics": {"mean": {"ap@0.25": 0.501, "ap@0.5": 0.209}}}}}))
        return path

    equal_time, equal_steps = table("eq.json", None), table("steps.json", 500)
    aps, why = ablation_ap(equal_time)
    assert why is None and aps["ps"] == {"ap25": 0.665, "ap50": 0.211}
    assert aps["gs"]["ap25"] == 0.501
    assert "equal detection-stage time" in ablation_budget(equal_time)
    assert ablation_budget(equal_steps) == "500 detection steps per row"
    assert ablation_budget(tmp_path / "absent.json") == "budget unknown"
    assert ablation_ap(tmp_path / "absent.json")[1].endswith("no AP stands beside these rows")


def test_extrapolation_is_linear_and_never_below_the_largest_measurement():
    assert linear_fit([1000, 2000], [15.0, 25.0]) == pytest.approx((5.0, 0.01))
    assert extrapolate([1000, 2000], [15.0, 25.0], 10_000) == pytest.approx(105.0)
    assert extrapolate([1000, 2000], [30.0, 25.0], 10_000) == 25.0  # noisy: falls back
    assert extrapolate([500], [4.0], 2000) == pytest.approx(16.0)  # one crop: through 0


@pytest.mark.slow
def test_bench_without_torch_says_so_in_the_backends_section(tmp_path, tiny_scene_dir):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    code = ("import sys\n"
            "sys.modules['torch'] = None  # any import of torch fails, as in a base install\n"
            "from sdk.cli import main\n"
            "raise SystemExit(main(sys.argv[1:]))\n")
    out = tmp_path / "bench"
    proc = subprocess.run(
        [sys.executable, "-c", code, "bench", "--quick", "--sections", "backends", "--out",
         str(out), "--scenes", str(tiny_scene_dir), "--no-progress"],
        cwd=root, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    sec = json.loads((out / "report.json").read_text())["sections"]["backends"]
    assert any("torch not installed" in m for m in sec["missing"])
    assert sec["rows"][0]["name"] == "end to end" and sec["rows"][0]["onnxruntime_p50_ms"] > 0
    assert "pytorch_p50_ms" not in sec["rows"][0]
    target = {t["name"]: t for t in
              json.loads((out / "report.json").read_text())["targets"]}["onnxruntime vs eager"]
    assert target["status"] == "not measured" and "torch not installed" in target["measured"]
