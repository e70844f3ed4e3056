"""Compile the glue's numba kernels ahead of the first ``detect`` (``scatterdet warmup``).

numba compiles a kernel on its first call: on a fresh install the first ``Detector.detect``
spends about half a minute compiling the glue's kernels, silently (29.6 s against 0.54 s for the
second call, ``studies/first_detect.py``), and every later process loads them from numba's
on-disk cache (``runtime._jit``). :func:`warm_kernels` pays that once, ahead and with a line per
kernel (the first detect after it took 0.98 s): it runs every compiled step of the glue on
tiny inputs through the same Python functions the pipeline calls (so each kernel compiles for
the argument types the pipeline passes), and reports, for every kernel of
``runtime._jit.KERNELS``, whether it was compiled, loaded from the cache, already in this
process, or compiled inside a kernel that calls it. Torch-free; no bundle needed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba.core import event

from runtime import _jit
from runtime.boxes import box_corners
from runtime.geometry import centroid_offsets
from runtime.mvdepth import MultiViewDepthParams, multiview_depth, project_confident
from runtime.refine import RefineParams, refine_boxes
from runtime.sampling import ball_query, farthest_point_sampling, knn_graph
from runtime.scatter import scatter_points
from runtime.visibility import visible_views
from runtime.voxelize import build_unet_maps, voxelize

__all__ = ["STEPS", "KernelWarmup", "WarmupReport", "glue_kernels", "kernel_name",
           "warm_kernels"]

COMPILED, CACHED, IN_MEMORY, INSIDE, MISSED = ("compiled", "from cache", "in memory", "inside",
                                                "missed")
"""How a kernel got ready (:attr:`KernelWarmup.how`); MISSED: no step reached it (a bug)."""


@dataclass(frozen=True)
class KernelWarmup:
    """One kernel after the warm-up.

    name: ``module.function`` (``sampling._knn_cells_kernel``); how: one of COMPILED, CACHED,
    IN_MEMORY, INSIDE, MISSED; seconds: its own compile time (the kernels it calls not
    counted; 0 unless compiled); inside: for INSIDE, the kernel whose cached code holds it.
    """

    name: str
    how: str
    seconds: float = 0.0
    inside: str = ""


@dataclass(frozen=True)
class WarmupReport:
    """Every kernel of ``runtime._jit.KERNELS`` in definition order, the warm-up's wall time
    (seconds) and the folders numba's cache is in."""

    kernels: tuple[KernelWarmup, ...]
    seconds: float
    cache_dirs: tuple[str, ...]

    def count(self, how: str) -> int:
        return sum(k.how == how for k in self.kernels)

    @property
    def missed(self) -> tuple[str, ...]:
        return tuple(k.name for k in self.kernels if k.how == MISSED)

    def summary(self) -> str:
        """The last line ``scatterdet warmup`` prints."""
        parts = [f"{self.count(h)} {h}" for h in (COMPILED, CACHED, IN_MEMORY, INSIDE, MISSED)
                 if self.count(h)]
        where = (f"; numba's cache: {', '.join(self.cache_dirs)}" if self.cache_dirs else
                 "; not cached: no writable cache folder, every process compiles them again "
                 "(set NUMBA_CACHE_DIR)")
        return (f"glue kernels ready: {len(self.kernels)} in {self.seconds:.1f} s "
                f"({', '.join(parts)}){where}")


def kernel_name(dispatcher: Any) -> str:
    """``module.function`` of a kernel, the module without its package (``scatter._cell_key``)."""
    fn = dispatcher.py_func
    return f"{fn.__module__.rsplit('.', 1)[-1]}.{fn.__qualname__}"


def glue_kernels() -> dict[str, Any]:
    """Name -> dispatcher of every kernel defined through ``runtime._jit.kernel`` in the modules
    this one imports (all the glue's compiled steps)."""
    return {kernel_name(d): d for d in _jit.KERNELS}


# -- the steps: tiny valid inputs, in the dtypes the pipeline passes, through its functions --

def _cloud(rng: np.random.Generator, n: int = 1200) -> np.ndarray:
    """(n, 3) float32 points in a 1 m cube: enough for knn_graph's grid of cells."""
    return rng.random((n, 3)).astype(np.float32)


def _sweep(rng: np.random.Generator) -> None:
    """multiview_depth: the plane sweep's cost volume, two frames a little apart, its decision,
    the check across views, and the z-buffer that carries each one's confident cells into
    the other."""
    images = rng.random((2, 3, 12, 16)).astype(np.float32)  # (F, 3, H, W) network size
    depth = np.full((2, 3, 4), 2.0, dtype=np.float32)  # (F, h, w) metres, stride 4
    K = np.array([[12.0, 0.0, 8.0], [0.0, 12.0, 6.0], [0.0, 0.0, 1.0]])
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 0, 3] = 0.1
    multiview_depth(depth, images, np.stack([K, K]), poses,
                    MultiViewDepthParams(hypotheses=4, consistency=0.1))
    project_confident(depth, np.ones(depth.shape, bool), np.stack([K, K]), poses, 4)


def _scatter(rng: np.random.Generator) -> None:
    """scatter_points: the frame masks, the back-projection and the dedup across frames."""
    depths = np.full((2, 12, 16), 2.0, dtype=np.float32)  # (F, h, w) metres
    K = np.array([[12.0, 0.0, 8.0], [0.0, 12.0, 6.0], [0.0, 0.0, 1.0]])
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 0, 3] = 0.05
    boxes = [np.array([[1.0, 1.0, 15.0, 11.0]]), np.array([[0.0, 0.0, 16.0, 12.0]])]
    scatter_points(depths, np.stack([K, K]), poses, boxes, 0.02, 64, rng)


def _visibility(rng: np.random.Generator) -> None:
    """visible_views: a few points seen by two frames a little apart."""
    depth = np.full((2, 3, 4), 2.0, dtype=np.float32)  # (F, h, w) metres, feature cells
    K = np.array([[3.0, 0.0, 2.0], [0.0, 3.0, 1.5], [0.0, 0.0, 1.0]])
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 0, 3] = 0.1
    points = rng.random((8, 3)) * [0.2, 0.2, 0.0] + [0.0, 0.0, 2.0]
    visible_views(points, np.zeros(8, np.int32), depth, np.stack([K, K]), poses, 0.1)


def _knn(rng: np.random.Generator) -> None:
    knn_graph(_cloud(rng), 16)


def _centroids(rng: np.random.Generator) -> None:
    centroid_offsets(_cloud(rng, 64), (0.2, 0.4))


def _voxels(rng: np.random.Generator) -> None:
    build_unet_maps(voxelize(_cloud(rng, 64), 0.1).coords, 2)


def _fps(rng: np.random.Generator) -> None:
    farthest_point_sampling(_cloud(rng, 64), 8)


def _ball(rng: np.random.Generator) -> None:
    """Both compiled ball queries: over a grid of cells, and over every pair (points too far
    apart for a grid)."""
    votes = _cloud(rng, 64)
    ball_query(votes, votes[:8], 0.2, 4, spread=True)
    far = np.array([[0.0, 0.0, 0.0], [1e4, 1e4, 1e4]], dtype=np.float32)
    ball_query(far, far, 0.01, 2)


def _refine(rng: np.random.Generator) -> None:
    """refine_boxes, as ``runtime.glue.refine_detections`` calls it: one box seen by three
    cameras whose 2D boxes frame its projection, so that it is matched and fitted."""
    box = np.array([[0.0, 0.0, 3.0, 0.6, 0.5, 0.8, 0.3]])  # (1, 7) world
    K = np.array([[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]])
    poses = np.stack([np.eye(4)] * 3)  # (3, 4, 4) camera-to-world, the cameras moved a little
    poses[1, 0, 3], poses[2, 1, 3] = 0.2, -0.2
    frame_boxes = []
    for pose in poses:
        cam = (box_corners(box)[0] - pose[:3, 3]) @ pose[:3, :3]  # (8, 3) camera frame
        uv = (cam @ K.T)[:, :2] / cam[:, 2:]  # (8, 2) pixels
        frame_boxes.append(np.concatenate([uv.min(axis=0) - 2, uv.max(axis=0) + 1])[None])
    labels = np.zeros(1, dtype=np.int64)
    refine_boxes(box, labels, frame_boxes, [labels] * 3, np.stack([K] * 3), poses, (128, 96),
                 RefineParams())


STEPS: tuple[tuple[str, Callable[[np.random.Generator], None]], ...] = (
    ("multiview_depth", _sweep),
    ("scatter_points", _scatter),
    ("visible_views", _visibility),
    ("knn_graph", _knn),
    ("centroid_offsets", _centroids),
    ("build_unet_maps", _voxels),
    ("farthest_point_sampling", _fps),
    ("ball_query", _ball),
    ("refine_boxes", _refine),
)
"""(the glue function it stands for, the step) in the order the pipeline runs them."""


class _CompileClock(event.Listener):
    """Own compile time of every kernel of ``kernels`` compiled while installed (numba's
    ``numba:compile`` events; they nest: a kernel's callees, and the numpy functions it uses,
    compile inside it; the time of the callees among ``kernels`` is theirs, the rest its own)."""

    def __init__(self, kernels: dict[str, Any], on_compiled: Callable[[str, float], None]
                 ) -> None:
        self._names = {id(d): n for n, d in kernels.items()}
        self._stack: list[list[float]] = []  # per open kernel compile: [start, its callees' s]
        self._on_compiled = on_compiled

    def on_start(self, ev: event.Event) -> None:
        if id(ev.data["dispatcher"]) in self._names:
            self._stack.append([time.perf_counter(), 0.0])

    def on_end(self, ev: event.Event) -> None:
        name = self._names.get(id(ev.data["dispatcher"]))
        if name is None:
            return
        start, callees = self._stack.pop()
        took = time.perf_counter() - start
        if self._stack:
            self._stack[-1][1] += took
        self._on_compiled(name, took - callees)


@contextmanager
def _listening(listener: event.Listener) -> Iterator[None]:
    event.register("numba:compile", listener)
    try:
        yield
    finally:
        event.unregister("numba:compile", listener)


def _hits(dispatcher: Any) -> int:
    return sum(dispatcher.stats.cache_hits.values())


def _callers(kernels: dict[str, Any]) -> dict[str, list[str]]:
    """Name -> names of the kernels whose code calls it (a global name of theirs bound to it)."""
    out: dict[str, list[str]] = {name: [] for name in kernels}
    for caller, disp in kernels.items():
        fn = disp.py_func
        for ref in fn.__code__.co_names:
            target = fn.__globals__.get(ref)
            for name, d in kernels.items():
                if d is target and name != caller:
                    out[name].append(caller)
    return out


def warm_kernels(progress: Callable[[str], None] | None = None,
                 seed: int = 0) -> WarmupReport:
    """Compile (or load from numba's cache) every kernel of the glue; ``progress`` gets one
    line per kernel as it gets ready ("compiling glue kernels 3/18: sampling._knn_cells_kernel
    ... 1.2 s") and no summary (:meth:`WarmupReport.summary`)."""
    say = progress or (lambda line: None)
    kernels = glue_kernels()
    total = len(kernels)
    done: dict[str, KernelWarmup] = {}
    own = dict.fromkeys(kernels, 0.0)
    hits = {n: _hits(d) for n, d in kernels.items()}

    def ready(item: KernelWarmup, note: str) -> None:
        done[item.name] = item
        say(f"compiling glue kernels {len(done)}/{total}: {item.name} ... {note}")

    for name, d in kernels.items():
        if d.signatures:
            ready(KernelWarmup(name, IN_MEMORY), "already compiled in this process")

    def compiled(name: str, seconds: float) -> None:
        own[name] += seconds
        if name not in done:
            ready(KernelWarmup(name, COMPILED, seconds), f"{seconds:.1f} s")
        elif done[name].how == COMPILED:  # another signature of it
            done[name] = KernelWarmup(name, COMPILED, own[name])

    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    with _listening(_CompileClock(kernels, compiled)):
        for label, step in STEPS:
            t0 = time.perf_counter()
            step(rng)
            for name, d in kernels.items():
                if name not in done and _hits(d) > hits[name]:
                    ready(KernelWarmup(name, CACHED), f"from cache ({label}: "
                          f"{time.perf_counter() - t0:.2f} s)")
    # a kernel that only other kernels call, when those came from the cache: its code is in
    # theirs (numba loads no signature of it); callees of callees too, hence the rounds
    callers = _callers(kernels)
    found = True
    while found:
        found = False
        for name in kernels:
            host = next((c for c in callers[name] if c in done), None)
            if name not in done and host is not None:
                ready(KernelWarmup(name, INSIDE, inside=host), f"inside {host}")
                found = True
    for name in kernels:
        if name not in done:
            ready(KernelWarmup(name, MISSED), "missed: no warm-up step reaches it")
    dirs = sorted({str(d.stats.cache_path) for d in kernels.values() if d.stats.cache_path})
    return WarmupReport(kernels=tuple(done[n] for n in kernels),
                        seconds=time.perf_counter() - start, cache_dirs=tuple(dirs))
