"""The driver of ``scatterdet batch``: skip the scenes already done, send the rest to an
engine, write each outcome as it arrives, show progress, write the table and the summary.

    store = ResultStore("out/", bundle_info(bundle), options)
    summary = run_batch(list_scenes("scans/"), store, local_engine(bundle, options))
    print(summary.line())

An engine is any callable taking the scenes to run and yielding one
:class:`~sdk.batch.SceneOutcome` per scene, in any order: :func:`local_engine` (this process,
or a process pool) here, ``sdk.batch_ray.ray_engine`` on a Ray cluster. A scene the engine
never answers for (its worker died) gets an error record like a bad scene. Torch-free, no Ray.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sdk.batch import BatchOptions, SceneOutcome, SceneProcessor, SceneTask, check_pool
from sdk.batch_store import ResultStore

Engine = Callable[[Sequence[SceneTask]], Iterator[SceneOutcome]]
"""Runs scenes, yields one outcome per scene as each finishes."""

MAX_EXIT_CODE = 100
"""The exit status is the number of failed scenes, capped here."""


@dataclass(frozen=True)
class BatchSummary:
    """What one run of a job did.

    scenes: scenes listed; processed: detected in this run; skipped: already done before;
    failed: scenes with an error record, with (scene_id, reason) in ``failures``;
    seconds: wall time of this run's processing (engine start-up included); table_rows:
    rows of detections.parquet, or None when it was not written (no pyarrow);
    box_sources: scenes processed in this run per source of their 2D boxes
    (``DetectionResult.box_source``: given, bundle, user, none).
    """

    engine: str
    out: Path
    scenes: int
    processed: int
    skipped: int
    failed: int
    seconds: float
    failures: tuple[tuple[str, str], ...]
    table_rows: int | None
    box_sources: Mapping[str, int] = field(default_factory=dict)

    @property
    def scenes_per_minute(self) -> float:
        """Scenes processed (successfully or not) per minute of this run."""
        ran = self.processed + self.failed
        return 60.0 * ran / self.seconds if self.seconds > 0 else 0.0

    @property
    def exit_code(self) -> int:
        return min(self.failed, MAX_EXIT_CODE)

    def line(self) -> str:
        """The one-line summary."""
        table = ("no detections.parquet (pyarrow is not installed)" if self.table_rows is None
                 else f"detections.parquet: {self.table_rows} rows")
        sources = ", ".join(f"{k} {n}" for k, n in self.box_sources.items())
        return (f"batch ({self.engine}): {self.scenes} scenes: {self.processed} processed, "
                f"{self.skipped} already done, {self.failed} failed; "
                + (f"2D boxes: {sources}; " if sources else "")
                + f"{self.processed + self.failed} in {self.seconds:.1f} s = "
                f"{self.scenes_per_minute:.1f} scenes/min; results in {self.out}, {table}")

    def to_dict(self) -> dict[str, Any]:
        return {"engine": self.engine, "scenes": self.scenes, "processed": self.processed,
                "skipped": self.skipped, "failed": self.failed,
                "seconds": round(self.seconds, 3),
                "scenes_per_minute": round(self.scenes_per_minute, 3),
                "failures": [{"scene_id": s, "error": e} for s, e in self.failures],
                "table_rows": self.table_rows, "box_sources": dict(self.box_sources)}


def run_batch(tasks: Sequence[SceneTask], store: ResultStore, engine: Engine, *,
              engine_name: str = "local", progress: bool = True) -> BatchSummary:
    """Run a job: the scenes of ``tasks`` not done in ``store`` through ``engine``; every
    outcome is written as it arrives. Returns the summary (also written as summary.json)."""
    from tqdm import tqdm

    todo = [t for t in tasks if not store.is_done(t)]
    skipped = len(tasks) - len(todo)
    store.remove_temporaries(todo)  # what a killed run was writing
    failures: list[tuple[str, str]] = []
    sources: Counter[str] = Counter()
    answered: set[str] = set()
    start = time.perf_counter()
    with tqdm(total=len(todo), unit="scene", desc=f"batch ({engine_name})",
              disable=not progress) as bar:
        bar.set_postfix_str(f"failed 0, {skipped} already done")
        outcomes = engine(todo) if todo else iter(())
        for outcome in outcomes:
            if outcome.scene_id in answered:
                continue  # a retried task answered twice
            answered.add(outcome.scene_id)
            store.write(outcome)
            if not outcome.ok:
                failures.append((outcome.scene_id, outcome.error))
            else:
                sources[outcome.box_source] += 1
            minutes = (time.perf_counter() - start) / 60.0
            bar.set_postfix_str(f"failed {len(failures)}, "
                                f"{len(answered) / minutes if minutes else 0.0:.1f} scenes/min",
                                refresh=False)
            bar.update(1)
    for task in todo:
        if task.scene_id not in answered:
            lost = SceneOutcome(scene_id=task.scene_id, path=task.path, ok=False,
                                error="no result came back for this scene: its worker "
                                      "process died (a crash, or out of memory); a re-run "
                                      "tries it again",
                                error_type="LostScene")
            store.write(lost)
            failures.append((task.scene_id, lost.error))
    seconds = time.perf_counter() - start
    summary = BatchSummary(engine=engine_name, out=store.out, scenes=len(tasks),
                           processed=len(todo) - len(failures), skipped=skipped,
                           failed=len(failures), seconds=seconds, failures=tuple(failures),
                           table_rows=store.write_table(tasks),
                           box_sources=dict(sorted(sources.items())))
    store.write_summary({**summary.to_dict(), "bundle": store.bundle.to_dict(),
                         "options": store.options.to_dict()})
    return summary


# --------------------------------------------------------------------------------------------
# The local engine


def local_engine(bundle: str | Path, options: BatchOptions, workers: int = 1,
                 threads: int | None = None) -> Engine:
    """Scenes in this process (``workers=1``: one detector, scenes in order) or in a pool of
    ``workers`` processes (each loads the bundle once). threads: onnxruntime intra-op threads
    per session and worker. The bundle is loaded on the first scene to run, not before."""
    check_pool(workers, threads)

    def in_process(tasks: Sequence[SceneTask]) -> Iterator[SceneOutcome]:
        processor = SceneProcessor(bundle, options, threads)
        for task in tasks:
            yield processor(task)

    def in_pool(tasks: Sequence[SceneTask]) -> Iterator[SceneOutcome]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from concurrent.futures.process import BrokenProcessPool

        # spawn: the workers must not inherit the driver's threads (tqdm, onnxruntime)
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=context,
                                 initializer=_init_worker,
                                 initargs=(str(bundle), options, threads)) as pool:
            futures = [pool.submit(_run_in_worker, task) for task in tasks]
            try:
                for future in as_completed(futures):
                    try:
                        outcome = future.result()
                    except BrokenProcessPool:  # a worker died: its scenes go unanswered
                        continue
                    yield outcome
            finally:
                for future in futures:
                    future.cancel()

    return in_process if workers == 1 else in_pool


_WORKER: SceneProcessor | None = None


def _init_worker(bundle: str, options: BatchOptions, threads: int | None) -> None:
    global _WORKER
    _WORKER = SceneProcessor(bundle, options, threads)


def _run_in_worker(task: SceneTask) -> SceneOutcome:
    if _WORKER is None:
        raise RuntimeError("batch worker used before its initializer ran")
    return _WORKER(task)
