"""``scatterdet batch --engine ray``: the scene listing as a Ray Data dataset, ``map_batches``
over a fixed pool of detector actors (docs/FLEET.md).

    engine = ray_engine("models/scatterdet-synth", BatchOptions(), workers=4, address="auto")
    summary = run_batch(tasks, store, engine, engine_name="ray")    # sdk.batch_run

The pipeline runs in a :class:`PipelineDriver` actor inside the cluster (Ray Data cannot run
in a Ray Client process, ``--address ray://...``), which hands the outcomes to the
``scatterdet batch`` process one at a time as they finish; that process writes them
(``sdk.batch_store``), so neither the model nor the results need a shared filesystem.
It reads the bundle's files once and puts them in Ray's object store; each detector actor
gets them from there, lays them out in a temporary folder, loads a
:class:`~sdk.batch.SceneProcessor` (the bundle verified against its manifest) and removes the
folder. Actors read the scene directories themselves (the paths must be readable on every
node) and send the JSON and GLB back as rows. One scene per block, one scene per call, so
scenes spread over the actors as they free up.

Failures: a bad scene comes back as an error outcome like in the local engine. An actor whose
process dies is restarted by Ray and its scene retried up to :data:`SCENE_RETRIES` times; a
scene that still gets no answer is dropped by the pipeline (``max_errored_blocks`` is
unlimited) and gets an error record from the driver. Imported only for ``--engine ray``:
``ray`` is the ``fleet`` extra.
"""

from __future__ import annotations

import tempfile
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from sdk.batch import (
    FLEET_HINT,
    BatchOptions,
    SceneOutcome,
    SceneProcessor,
    SceneTask,
    check_pool,
    read_bundle_files,
    write_bundle_files,
)
from sdk.batch_run import Engine

SCENE_RETRIES = 2
"""Times a scene is retried after its actor's process died on it."""


class DetectorActor:
    """A Ray Data callable class: one per actor, the bundle loaded once.

    bundle_files: the bundle as ``{file name: bytes}`` (``sdk.batch.read_bundle_files``), or
    an ObjectRef of it; options, threads: as :class:`~sdk.batch.SceneProcessor`.
    """

    def __init__(self, bundle_files: Any, options: BatchOptions, threads: int | None) -> None:
        import ray

        files: Mapping[str, bytes] = (ray.get(bundle_files)
                                      if isinstance(bundle_files, ray.ObjectRef)
                                      else bundle_files)
        # the sessions are built from the files in __init__; the folder is not needed after
        with tempfile.TemporaryDirectory(prefix="scatterdet-bundle-") as folder:
            self.processor = SceneProcessor(write_bundle_files(files, folder), options, threads)

    def __call__(self, batch: Any) -> Any:
        """batch: a pyarrow.Table of (scene_id, path) rows; returns one outcome row each."""
        import pyarrow as pa

        tasks = [SceneTask(str(r["scene_id"]), str(r["path"])) for r in batch.to_pylist()]
        return pa.Table.from_pylist([self.processor(t).to_row() for t in tasks])


class PipelineDriver:
    """The Ray Data pipeline, run inside the cluster (a Ray actor, no CPU reserved) so that
    it works the same from a node of the cluster and through Ray Client (``ray://``), where
    Ray Data cannot run in the client process. The client pulls outcome rows one at a time.

    tasks: the scenes; bundle_files: an ObjectRef of the bundle's files; workers: actors in
    the detector pool; options, threads: as :class:`DetectorActor`.
    """

    def __init__(self, tasks: Sequence[SceneTask], bundle_files: Any, options: BatchOptions,
                 workers: int, threads: int) -> None:
        import ray.data

        scenes = ray.data.from_items([t._asdict() for t in tasks],
                                     override_num_blocks=max(1, len(tasks)))
        with warnings.catch_warnings():
            # max_task_retries has no named parameter yet; Ray 2.64 drops **ray_remote_args
            warnings.filterwarnings("ignore", message=".*ray_remote_args.*is deprecated")
            ds = scenes.map_batches(
                DetectorActor, batch_size=1, batch_format="pyarrow",
                compute=ray.data.ActorPoolStrategy(size=workers), num_cpus=threads,
                fn_constructor_kwargs={"bundle_files": bundle_files, "options": options,
                                       "threads": threads},
                max_task_retries=SCENE_RETRIES)
        ctx = ds.context
        ctx.max_errored_blocks = -1  # a scene that kills its actor must not end the job
        ctx.enable_progress_bars = False  # the client shows its own
        self._rows = iter(ds.iter_rows())

    def next_row(self) -> dict[str, Any] | None:
        """The next outcome row (a :meth:`SceneOutcome.to_row`) as it finishes, or None when
        every scene has been answered."""
        return next(self._rows, None)


def ray_engine(bundle: str | Path, options: BatchOptions, *, workers: int | None = None,
               threads: int = 1, address: str | None = None) -> Engine:
    """An engine (``sdk.batch_run.Engine``) on Ray.

    workers: actors in the pool (None: the cluster's CPUs // threads); threads: onnxruntime
    intra-op threads of each actor, and the CPUs it reserves; address: the cluster to join
    (``auto``, ``ray://host:10001``, ...; None starts Ray on this machine). Uses the Ray of
    this process when it is already initialised. Ray starts when the engine runs.
    """
    check_pool(workers, threads)
    files = read_bundle_files(bundle)  # verified here: a bad bundle fails before Ray starts

    def run(tasks: Sequence[SceneTask]) -> Iterator[SceneOutcome]:
        try:
            import ray
        except ImportError:
            raise ValueError(f"--engine ray needs Ray ({FLEET_HINT})") from None
        if not ray.is_initialized():
            try:
                if address:
                    ray.init(address=address, log_to_driver=False)
                else:
                    ray.init(include_dashboard=False, log_to_driver=False)
            except ConnectionError as exc:  # no cluster there, or it refused us
                raise ValueError(f"--address {address}: cannot join the Ray cluster ({exc})"
                                 ) from None
        size = workers or max(1, int(ray.cluster_resources().get("CPU", 1) // threads))
        files_ref = ray.put(files)  # held here while the job runs
        driver: Any = ray.remote(num_cpus=0)(PipelineDriver).remote(  # an ActorHandle
            tasks, files_ref, options, size, threads)
        try:
            while (row := ray.get(driver.next_row.remote())) is not None:
                yield SceneOutcome.from_row(row)
        finally:
            ray.kill(driver)

    return run
