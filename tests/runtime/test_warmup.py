"""``runtime.warmup``: every compiled kernel of the runtime is warmed (so adding a kernel
without a warm-up step fails here), and what ``detect`` runs afterwards compiles nothing."""

from __future__ import annotations

import ast
import warnings
from pathlib import Path

import numpy as np
import pytest

from runtime import _jit
from runtime.warmup import CACHED, COMPILED, IN_MEMORY, INSIDE, glue_kernels, warm_kernels

RUNTIME = Path(__file__).resolve().parents[2] / "runtime"
JIT_DECORATORS = {"kernel", "njit", "jit", "vectorize", "guvectorize", "cfunc", "stencil"}


def _decorator_name(node: ast.expr) -> str:
    target = node.func if isinstance(node, ast.Call) else node
    if isinstance(target, ast.Attribute):
        return target.attr
    return target.id if isinstance(target, ast.Name) else ""


def compiled_functions_in_source() -> set[str]:
    """``module.function`` of every function in runtime/ under a numba (or _jit) decorator."""
    found = set()
    for path in RUNTIME.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef) and any(
                    _decorator_name(d) in JIT_DECORATORS for d in node.decorator_list):
                found.add(f"{path.stem}.{node.name}")
    return found


def test_warmup_reports_every_compiled_function_of_the_runtime():
    lines: list[str] = []
    report = warm_kernels(lines.append)
    names = [k.name for k in report.kernels]
    assert sorted(names) == sorted(compiled_functions_in_source())
    assert len(names) >= 18 and report.missed == ()
    assert {k.how for k in report.kernels} <= {COMPILED, CACHED, IN_MEMORY, INSIDE}
    assert len(lines) == len(names)  # one progress line per kernel
    assert lines[-1].startswith(f"compiling glue kernels {len(names)}/{len(names)}: ")
    assert report.summary().startswith(f"glue kernels ready: {len(names)} in ")
    for k in report.kernels:
        if k.how == INSIDE:
            assert k.inside in names and k.inside != k.name
    kernels = glue_kernels()
    # after it every kernel has code: a signature of its own, or inside a kernel that has one
    for k in report.kernels:
        host = k.inside if k.how == INSIDE else k.name
        while report.kernels[names.index(host)].how == INSIDE:
            host = report.kernels[names.index(host)].inside
        assert kernels[host].signatures, k.name


def test_every_compiled_function_goes_through_the_runtimes_kernel_decorator():
    """A bare ``numba.njit`` would escape ``_jit.KERNELS`` and with it the warm-up."""
    bare = []
    for path in RUNTIME.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef):
                bare += [f"{path.stem}.{node.name}" for d in node.decorator_list
                         if _decorator_name(d) in JIT_DECORATORS - {"kernel"}]
    assert bare == []


def test_a_second_warmup_in_the_same_process_compiles_nothing():
    warm_kernels()
    again = warm_kernels()
    assert {k.how for k in again.kernels} <= {IN_MEMORY, INSIDE}
    assert again.count(COMPILED) == 0


def test_kernel_compiles_uncached_with_a_warning_where_numba_cannot_cache(monkeypatch):
    """numba finds no cache folder for a function without a source file, as for a read-only
    package with a read-only home: it refuses ``cache=True`` then, and the kernel compiles
    without it."""
    monkeypatch.setattr(_jit, "KERNELS", [])
    monkeypatch.setattr(_jit, "_uncached", [])
    scope: dict = {"__name__": "nowhere"}
    exec(compile("def twice(x):\n    return 2 * x\n", "<no file>", "exec"), scope)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        twice = _jit.kernel(scope["twice"])
    assert any("cannot cache" in str(w.message) and w.category is RuntimeWarning
               for w in caught)
    assert twice(np.float64(3.5)) == 7.0
    assert _jit.KERNELS == [twice] and _jit._uncached == ["nowhere.twice"]


@pytest.mark.slow
def test_detect_compiles_no_kernel_after_the_warmup(tiny_scene_dir):
    """The warm-up compiled every kernel for the argument types the pipeline passes: a detect
    with and without 2D boxes adds no signature to any kernel."""
    from sdk.detector import Detector

    warm_kernels()
    kernels = glue_kernels()
    before = {name: list(d.signatures) for name, d in kernels.items()}
    detector = Detector(threads=1)
    detector.detect(tiny_scene_dir)
    detector.detect(tiny_scene_dir, use_2d_boxes=False)
    after = {name: list(d.signatures) for name, d in kernels.items()}
    assert after == before
