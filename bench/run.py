"""The benchmark's sections in order, with a progress bar, into report.md / report.json."""

from __future__ import annotations

import importlib
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

from bench.context import SECTIONS, BenchContext, Sizes, sizes_for
from bench.measure import machine_info
from bench.report import Section, Target, evaluate_targets, write_report

__all__ = ["find_scenes", "run_bench", "run_sections"]

TITLES = {"stages": "1. Stage breakdown of Detector.detect",
          "backends": "2. onnxruntime vs PyTorch eager (and INT8)",
          "dense": "3. Scattered points vs dense grid",
          "scaling": "4. Scaling with frames",
          "kernels": "5. Glue kernels vs references",
          "roofline": "6. Distance to the machine's limit",
          "service": "7. Service overhead"}


# section key -> (module, function); imported only when the section runs
_SECTION_FNS = {"stages": ("bench.stages", "stages_section"),
                "backends": ("bench.stages", "backends_section"),
                "dense": ("bench.dense", "dense_section"),
                "scaling": ("bench.scaling", "scaling_section"),
                "kernels": ("bench.kernels", "kernels_section"),
                "roofline": ("bench.roofline", "roofline_section"),
                "service": ("bench.service", "service_section")}


def _section_fn(key: str) -> Callable[[BenchContext], Section]:
    if key not in _SECTION_FNS:
        raise ValueError(f"unknown section {key!r}; sections are {list(SECTIONS)}")
    module, name = _SECTION_FNS[key]
    fn: Callable[[BenchContext], Section] = getattr(importlib.import_module(module), name)
    return fn


def _is_scene(path: Path) -> bool:
    return (path / "pose").is_dir()


def find_scenes(paths: Sequence[Path], limit: int) -> list[Path]:
    """Scene directories among ``paths`` (each a scene, or a folder of scenes), at most
    ``limit``, in sorted order within a folder."""
    out: list[Path] = []
    for p in paths:
        if _is_scene(p):
            out.append(p)
        elif p.is_dir():
            out += sorted(q for q in p.iterdir() if q.is_dir() and _is_scene(q))
        else:
            raise ValueError(f"--scenes {p}: not a scene directory nor a folder of scenes")
    if not out:
        raise ValueError(f"--scenes {[str(p) for p in paths]}: no scene directory found")
    return out[:limit]


def _frames_of(scene: Path) -> int:
    return sum(1 for _ in (scene / "pose").iterdir())


def _generate(root: Path, seed: int, frames: int, size: tuple[int, int]) -> Path:
    from synth.generate import generate_scene

    sid = f"bench_{seed}_{frames}f"
    # a few surface points: the bench reads none, and the writer needs some
    generate_scene(seed, frames=frames, size=size, scene_points=1000).write(root / sid, sid)
    return root / sid


def run_sections(ctx: BenchContext, sections: Sequence[str],
                 progress: bool = True) -> dict[str, Section]:
    """Run the named sections; a section that fails is kept as one that says why."""
    from tqdm import tqdm

    out: dict[str, Section] = {}
    bar = tqdm(list(sections), desc="bench", unit="section", disable=not progress)
    for key in bar:
        bar.set_postfix_str(key)
        fn = _section_fn(key)
        try:
            out[key] = fn(ctx)
        except Exception as e:  # noqa: BLE001 - a broken section must not lose the others
            sec = Section(key, TITLES[key])
            sec.missing.append(f"the section failed: {type(e).__name__}: {e}")
            sec.data["traceback"] = traceback.format_exc()
            out[key] = sec
    return out


def run_bench(*, out: Path, bundle: Path, checkpoint: Path | None, int8_bundle: Path | None,
              scenes: Sequence[Path] | None, ablation: Path, threads: int, repeats: int,
              quick: bool, sections: Sequence[str], frames: int | None = None,
              frames_list: Sequence[int] | None = None, progress: bool = True,
              command: str = "scatterdet bench", seed: int = 7100
              ) -> tuple[dict[str, Section], list[Target], Path, Path]:
    """Run the benchmark into ``out``; returns the sections, targets and report paths.

    Without ``scenes`` it generates its scenes (synth, ``seed`` onwards) into a temporary
    folder removed afterwards; the scaling section gets a generated scene with
    max(frames_list) frames unless a given scene has that many.
    """
    t0 = time.perf_counter()
    sizes: Sizes = sizes_for(quick, frames, tuple(frames_list) if frames_list else None)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="scatterdet-bench-") as tmp:
        root = Path(tmp)
        if scenes:
            chosen = find_scenes(list(scenes), sizes.scenes)
        else:
            chosen = [_generate(root, seed + i, max(sizes.frames, 1), sizes.scene_size)
                      for i in range(sizes.scenes)]
        need = max(sizes.frames_list)
        longest = max(chosen, key=_frames_of)
        scaling = (longest if _frames_of(longest) >= need or "scaling" not in sections
                   else _generate(root, seed + 100, need, sizes.scene_size))
        ctx = BenchContext(out=out, bundle=bundle, checkpoint=checkpoint, int8_bundle=int8_bundle,
                           scenes=tuple(chosen), scaling_scene=scaling, ablation=ablation,
                           threads=threads, repeats=repeats, quick=quick, sizes=sizes,
                           command=command)
        machine = machine_info(threads)
        results = run_sections(ctx, sections, progress)
    targets = evaluate_targets(results)
    jpath, mpath = write_report(out, machine, ctx.settings(), results, targets,
                                time.perf_counter() - t0)
    return results, targets, jpath, mpath
