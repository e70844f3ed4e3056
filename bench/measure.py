"""Timing statistics, peak-memory probes and machine information for the benchmark."""

from __future__ import annotations

import contextlib
import os
import platform
import resource
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "MemoryProbe",
    "interleaved",
    "machine_info",
    "summarize",
    "timed_ms",
]

MiB = 1024 * 1024


def summarize(values_ms: Sequence[float]) -> dict[str, float]:
    """p50 and p95 (linear interpolation) of timings in milliseconds, and how many.

    Raises ValueError on an empty sequence.
    """
    if len(values_ms) == 0:
        raise ValueError("no timings to summarize")
    a = np.asarray(values_ms, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "n": float(a.size)}


def timed_ms(fn: Callable[[], Any]) -> tuple[float, Any]:
    """(wall-clock milliseconds, result) of one call."""
    t0 = time.perf_counter()
    out = fn()
    return (time.perf_counter() - t0) * 1e3, out


def interleaved(fns: Mapping[str, Callable[[], Any]], repeats: int,
                warmup: int = 1) -> dict[str, list[float]]:
    """Run every function ``warmup`` times, then ``repeats`` rounds of one call each, in turn,
    so that drift of the machine's load touches all alike. Returns milliseconds per name."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(max(1, repeats)):
        for name, fn in fns.items():
            out[name].append(timed_ms(fn)[0])
    return out


# --------------------------------------------------------------------------------------------
# Peak memory


def _status_kib(field: str) -> int | None:
    """A ``/proc/self/status`` field in KiB (VmRSS, VmHWM), None where there is no procfs."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _maxrss_kib() -> int:
    """getrusage's peak resident set size in KiB (Linux reports KiB, macOS bytes)."""
    peak = int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    return peak // 1024 if platform.system() == "Darwin" else peak


class MemoryProbe:
    """Peak resident memory of this process around steps of work.

    On Linux the high-water mark is reset before each step (``/proc/self/clear_refs`` = 5), so
    every step gets its own peak: ``peak_mib[name]`` is the step's high-water mark minus the
    resident memory when it began (what it needed on top of what was held), ``top_mib[name]``
    its mark minus the baseline (what the process held at the step's peak). ``baseline()``
    fixes that reference and the one of :attr:`overall_peak_mib` (the highest mark of any
    step, minus the baseline). Where the mark cannot be reset, steps only see growth of the
    process's ``ru_maxrss`` and :attr:`resettable` is False.
    """

    def __init__(self) -> None:
        self.resettable = self._reset()
        self.base_kib = self.rss_kib()
        self.peak_mib: dict[str, float] = {}
        self.top_mib: dict[str, float] = {}
        self._top_kib = self.base_kib

    @staticmethod
    def rss_kib() -> int:
        rss = _status_kib("VmRSS")
        return rss if rss is not None else _maxrss_kib()

    @staticmethod
    def _reset() -> bool:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            return True
        except OSError:
            return False

    def _mark_kib(self) -> int:
        hwm = _status_kib("VmHWM") if self.resettable else None
        return hwm if hwm is not None else _maxrss_kib()

    def baseline(self) -> None:
        """Take the current resident memory as the reference (call after loading)."""
        self._reset()
        self.base_kib = self.rss_kib()
        self._top_kib = self.base_kib

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        if self.resettable:
            self._reset()
        start = self.rss_kib() if self.resettable else self._mark_kib()
        try:
            yield
        finally:
            mark = self._mark_kib()
            self._top_kib = max(self._top_kib, mark)
            self.peak_mib[name] = max(0.0, (mark - start) / 1024.0)
            self.top_mib[name] = max(0.0, (mark - self.base_kib) / 1024.0)

    @property
    def overall_peak_mib(self) -> float:
        """Highest mark seen in any step (or now), minus the baseline, MiB."""
        return max(0.0, (max(self._top_kib, self._mark_kib()) - self.base_kib) / 1024.0)


# --------------------------------------------------------------------------------------------
# The machine


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _physical_cores() -> int | None:
    try:
        pairs, phys, core = set(), None, None
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            key = key.strip()
            if key == "physical id":
                phys = val.strip()
            elif key == "core id":
                core = val.strip()
            elif not line.strip() and core is not None:
                pairs.add((phys, core))
                phys, core = None, None
        if core is not None:
            pairs.add((phys, core))
        return len(pairs) or None
    except OSError:
        return None


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    return None


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine_info(threads: int) -> dict[str, Any]:
    """CPU model, cores, memory, the load when the run began and the versions that matter
    (read from the installed distributions: torch is not imported for its version)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {
        "cpu": _cpu_model(),
        "logical_cores": os.cpu_count(),
        "physical_cores": _physical_cores(),
        "memory_gib": _memory_gib(),
        "threads": int(threads),
        "load_average_1m_at_start": round(float(load[0]), 2),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": {d: _version(d) for d in ("numpy", "scipy", "onnxruntime", "onnx", "torch",
                                              "fpsample", "fastapi", "uvicorn", "scatterdet")},
    }
