"""What every section of the benchmark runs on: the bundle, the scenes, threads, repeats and
input sizes (full or ``--quick``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.bundle import STAGES

__all__ = ["ONNX_STAGES", "SECTIONS", "BenchContext", "Sizes", "sizes_for"]

SECTIONS: tuple[str, ...] = ("stages", "backends", "dense", "scaling", "kernels", "roofline",
                             "service")
"""Report sections in order (issue 7's numbering): names for ``--sections``."""

ONNX_STAGES: tuple[str, ...] = STAGES
"""The learned stages (``runtime.bundle.STAGES``); every other timed step of the pipeline is
glue."""


@dataclass(frozen=True)
class Sizes:
    """Input sizes of one run.

    frames: keyframes of the 50-frame sections; frames_list: the scaling section's keyframe
    counts; grid_crops: points of the dense-grid crops measured for GS at 0.04 m (the whole
    grid does not fit); gemm_n: square GEMM size of the peak measurement; concurrency: client
    concurrency levels of the service; requests: requests per concurrency level (at least
    the level); scenes: 50-frame scenes to generate when none are given; load: the service's
    memory load run, (bursts, clients, requests per client, frames per request).
    """

    frames: int
    frames_list: tuple[int, ...]
    grid_crops: tuple[int, ...]
    gemm_n: int
    concurrency: tuple[int, ...]
    requests: int
    scenes: int
    scene_size: tuple[int, int]
    load: tuple[int, int, int, int] = (6, 4, 4, 30)


FULL = Sizes(frames=50, frames_list=(10, 25, 50, 100, 200), grid_crops=(20_000, 40_000, 80_000),
             gemm_n=2048, concurrency=(1, 2, 4), requests=8, scenes=3, scene_size=(320, 240))
QUICK = Sizes(frames=6, frames_list=(3, 6), grid_crops=(1_500, 3_000), gemm_n=384,
              concurrency=(1, 2, 4), requests=1, scenes=1, scene_size=(160, 120),
              load=(2, 2, 1, 6))


def sizes_for(quick: bool, frames: int | None = None,
              frames_list: tuple[int, ...] | None = None) -> Sizes:
    base = QUICK if quick else FULL
    return Sizes(frames=frames or base.frames, frames_list=frames_list or base.frames_list,
                 grid_crops=base.grid_crops, gemm_n=base.gemm_n, concurrency=base.concurrency,
                 requests=base.requests, scenes=base.scenes, scene_size=base.scene_size,
                 load=base.load)


@dataclass(frozen=True)
class BenchContext:
    """One benchmark run.

    scenes: scene directories of the 50-frame sections (the first one is "the scene" of the
    sections that use one); scaling_scene: a scene with at least max(frames_list) frames;
    checkpoint: the training checkpoint of the bundle (eager-PyTorch rows), None if absent;
    int8_bundle: None if absent; ablation: the Table 3 JSON of
    ``scripts/ablation_table.py`` (default docs/ablation_equal_time/ablation.json; may be absent).
    """

    out: Path
    bundle: Path
    checkpoint: Path | None
    int8_bundle: Path | None
    scenes: tuple[Path, ...]
    scaling_scene: Path
    ablation: Path
    threads: int
    repeats: int
    quick: bool
    sizes: Sizes
    command: str = "scatterdet bench"

    @property
    def warmup(self) -> int:
        """Untimed rounds before timed ones (none with --quick, which proves paths only)."""
        return 0 if self.quick else 1

    def settings(self) -> dict[str, Any]:
        return {"command": self.command,
                "bundle": str(self.bundle), "checkpoint": str(self.checkpoint),
                "int8_bundle": str(self.int8_bundle), "scenes": [str(s) for s in self.scenes],
                "scaling_scene": str(self.scaling_scene), "threads": self.threads,
                "repeats": self.repeats, "quick": self.quick,
                "frames": self.sizes.frames, "frames_list": list(self.sizes.frames_list)}
