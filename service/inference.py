"""Inference off the event loop, behind a concurrency limit and a bounded wait queue.

:class:`InferenceLimiter` owns a thread pool of ``max_concurrency`` threads (the limit: at
most that many inferences run at once, whatever happens to the requests that asked for
them) and admits at most ``max_concurrency + queue`` jobs; one more is refused at once with
:class:`~service.problems.Overloaded` (503, ``Retry-After``). A request whose deadline
passes gets :class:`~service.problems.DeadlineExceeded` (504): its job is dropped if it is
still waiting, or left to finish if it runs (it keeps its slot until then, so CPU work stays
bounded). The event loop only ever awaits, so health endpoints answer during inference.
After a response has been sent and no job runs or waits, :meth:`InferenceLimiter.trim_if_idle`
collects Python's garbage and hands the C heap's free pages back to the system
(:func:`release_free_memory`): every request allocates and frees tens of MiB of decoded frames and
intermediate arrays from several threads, and glibc keeps such memory in its per-thread arenas,
so without it the resident size creeps up burst after burst.

:func:`warmup_frames` is the small synthetic input of the start-up warm-up.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import functools
import gc
import math
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import numpy as np

from service.problems import DeadlineExceeded, Overloaded

if TYPE_CHECKING:
    from runtime.bundle import Bundle
    from sdk.detector import Detector
    from sdk.detector2d_choice import Detector2DChoice

T = TypeVar("T")

#: The service's sessions run without onnxruntime's CPU arena (``Detector(cpu_mem_arena=False)``,
#: whatever the bundle's default), so a freed tensor goes back to the C heap, which
#: :func:`release_free_memory` returns to the system when the service is idle. With the
#: arena, concurrent requests of different frame counts grow it to every size they ever
#: needed: a fresh server under 6 bursts of 4 clients x 4 requests of 30 frames held 253 /
#: 756 / 771 MiB (after warm-up, first and sixth burst). Shrinking the arena after every run
#: (``arena_shrinkage``) held 228 / 480 / 485 before the idle trim existed and, with it, ~235
#: after most bursts but 490-514 after bursts 3 and 6 in 7 of 8 runs: a run's outputs reach
#: numpy without a copy and keep their arena chunk alive, so when the last run of a burst put
#: one in the region of an earlier large tensor, the run's own shrink left that whole region
#: (384 MiB mapped, 251 resident in /proc/PID/smaps) until the next burst. Without the arena:
#: 205 after warm-up, 222-235 after every burst (``scripts/serve_memory.py``),
#: and 30-frame requests one after another took a median 520 ms against 519 with the
#: shrinkage (mean 484 / 510; two threads, the three variants interleaved in one process).
SERVICE_CPU_MEM_ARENA = False


def serving_detector(bundle: str | Path | Bundle, *, providers: Sequence[str] | None = None,
                     threads: int | None = None, detector2d: Detector2DChoice | None = None
                     ) -> Detector:
    """The ``sdk.Detector`` that ``scatterdet serve`` runs over ``bundle`` (a directory or a
    loaded Bundle): the caller's providers and threads, the service's memory settings, and
    the 2D detector of ``detector2d`` (default: the bundle's, when it has one)."""
    from sdk.detector import Detector

    kwargs = {} if detector2d is None else detector2d.detector_kwargs(detector2d.check())
    return Detector(bundle, providers=providers, threads=threads,
                    cpu_mem_arena=SERVICE_CPU_MEM_ARENA, **kwargs)


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim``, or None where the C library has none (musl, macOS)."""
    name = ctypes.util.find_library("c")
    try:
        fn = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn  # type: ignore[no-any-return]


def release_free_memory() -> bool:
    """Collect Python's garbage cycles (arrays they hold are freed now, not at some later
    collection), then return the C heap's free memory to the system (``malloc_trim(0)``:
    every arena, free pages inside the heap too). True when the trim ran and released
    something; False where the C library lacks it or nothing was released."""
    gc.collect()
    fn = _malloc_trim()
    return bool(fn(0)) if fn is not None else False


@dataclass(frozen=True)
class Timed(Generic[T]):
    """A job's value with how long it waited for a slot and ran, milliseconds."""

    value: T
    queue_ms: float
    run_ms: float


class InferenceLimiter:
    """At most ``max_concurrency`` jobs running and ``queue`` waiting (see module doc)."""

    def __init__(self, max_concurrency: int, queue: int, trim_memory: bool = False) -> None:
        if max_concurrency < 1 or queue < 0:
            raise ValueError(f"max_concurrency must be >= 1 and queue >= 0, got "
                             f"{max_concurrency}, {queue}")
        self.max_concurrency = int(max_concurrency)
        self.queue = int(queue)
        self.trim_memory = bool(trim_memory)
        self.trims = 0  # times trim_if_idle found the pool idle and trimmed
        self._executor = ThreadPoolExecutor(max_workers=self.max_concurrency,
                                            thread_name_prefix="scatterdet-inference")
        self._lock = threading.Lock()
        self._admitted = 0  # waiting + running (including jobs whose request gave up)
        self._running = 0
        self._mean_run_s = 1.0  # running mean of job durations, for Retry-After
        self._closed = False

    @property
    def running(self) -> int:
        return self._running

    @property
    def waiting(self) -> int:
        return max(self._admitted - self._running, 0)

    @property
    def full(self) -> bool:
        return self._admitted >= self.max_concurrency + self.queue

    def retry_after_s(self) -> int:
        """Seconds after which a refused client may try again: the time to drain the
        admitted jobs at the mean job duration, at least 1."""
        with self._lock:
            backlog = self._admitted
        return max(1, math.ceil(self._mean_run_s * backlog / self.max_concurrency))

    def _admit(self) -> None:
        with self._lock:
            if self._closed:
                raise Overloaded("the service is shutting down", retry_after=1)
            if self._admitted >= self.max_concurrency + self.queue:
                full = True
            else:
                full = False
                self._admitted += 1
        if full:
            raise Overloaded(
                f"all {self.max_concurrency} inference slot(s) are busy and the wait queue "
                f"of {self.queue} is full", retry_after=self.retry_after_s())

    def _release(self, _future: Future[Any]) -> None:
        with self._lock:
            self._admitted -= 1

    def submit(self, fn: Callable[[], T]) -> Future[Timed[T]]:
        """Admit ``fn`` (or raise Overloaded) and queue it on the pool."""
        self._admit()
        queued_at = time.perf_counter()

        def job() -> Timed[T]:
            t0 = time.perf_counter()
            with self._lock:
                self._running += 1
            try:
                value = fn()
            finally:
                t1 = time.perf_counter()
                with self._lock:
                    self._running -= 1
                    self._mean_run_s = 0.8 * self._mean_run_s + 0.2 * (t1 - t0)
            return Timed(value, (t0 - queued_at) * 1e3, (t1 - t0) * 1e3)

        try:
            future = self._executor.submit(job)
        except RuntimeError:  # the pool was shut down
            with self._lock:
                self._admitted -= 1
            raise Overloaded("the service is shutting down", retry_after=1) from None
        future.add_done_callback(self._release)
        return future

    def trim_if_idle(self) -> bool:
        """:func:`release_free_memory` when ``trim_memory`` is on and no job is running or
        waiting; True when it ran. The service calls it after each response has been sent,
        so the collection (tens of ms) never delays an answer."""
        with self._lock:
            idle = self._admitted == 0
            if idle and self.trim_memory:
                self.trims += 1
        if not (idle and self.trim_memory):
            return False
        release_free_memory()
        return True

    async def run(self, fn: Callable[[], T], deadline: float, what: str = "inference"
                  ) -> Timed[T]:
        """Run ``fn`` in the pool and await it until ``deadline`` (``time.monotonic()``).

        Raises Overloaded when the queue is full or the pool shuts down (before the job ran),
        DeadlineExceeded when the deadline passes first, and whatever ``fn`` raised.
        """
        future = self.submit(fn)
        wrapped = asyncio.wrap_future(future)
        # retrieve the outcome of a job nobody awaits any more (deadline passed)
        wrapped.add_done_callback(lambda f: f.cancelled() or f.exception())
        try:
            return await asyncio.wait_for(asyncio.shield(wrapped),
                                          timeout=max(deadline - time.monotonic(), 0.0))
        except TimeoutError:
            started = not future.cancel()
            raise DeadlineExceeded(
                f"request deadline passed while {'running' if started else 'waiting for'} "
                f"{what}") from None
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if future.cancelled() and not (task is not None and task.cancelling()):
                # not this request cancelled: the pool's shutdown dropped its waiting job
                raise Overloaded("the service is shutting down", retry_after=1) from None
            future.cancel()
            raise

    def start(self) -> None:
        """Take jobs again after :meth:`shutdown` (an app whose lifespan restarts)."""
        with self._lock:
            if not self._closed:
                return
            self._executor = ThreadPoolExecutor(max_workers=self.max_concurrency,
                                                thread_name_prefix="scatterdet-inference")
            self._closed = False

    def shutdown(self) -> None:
        """Refuse new jobs, drop the waiting ones and wait for the running ones."""
        with self._lock:
            self._closed = True
        self._executor.shutdown(wait=True, cancel_futures=True)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-world pose of an OpenCV camera at ``eye`` looking at ``target``
    (world z up)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def warmup_frames(image_size: tuple[int, int], classes: Sequence[str],
                  frames: int = 3) -> list[dict[str, Any]]:
    """A small synthetic scene for the start-up warm-up: ``frames`` smooth (H, W, 3) uint8 RGB
    images of ``image_size`` = (width, height), cameras on an arc 2 m from a point 0.5 m
    above the world origin, and one centred 2D box per frame labelled ``classes[0]``."""
    w, h = int(image_size[0]), int(image_size[1])
    u = np.linspace(0.0, 1.0, w)[None, :, None]
    v = np.linspace(0.0, 1.0, h)[:, None, None]
    phase = np.array([0.0, 2.1, 4.2])[None, None, :]
    K = [[float(w), 0.0, w / 2.0], [0.0, float(w), h / 2.0], [0.0, 0.0, 1.0]]
    out = []
    for i in range(frames):
        img = 127.5 + 100.0 * np.sin(6.0 * u + 4.0 * v + phase + i)  # (h, w, 3)
        angle = -0.4 + 0.8 * i / max(frames - 1, 1)
        eye = np.array([2.0 * math.cos(angle), 2.0 * math.sin(angle), 1.2])
        pose = _look_at(eye, np.array([0.0, 0.0, 0.5]))
        box = {"label": classes[0], "bbox": [0.25 * w, 0.25 * h, 0.75 * w, 0.75 * h]}
        out.append({"image": np.clip(img, 0, 255).astype(np.uint8), "K": K,
                    "pose": pose.tolist(), "boxes2d": [box] if classes else None})
    return out
