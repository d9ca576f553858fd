"""Engines that run refine-bop's images: here, one after another (`LocalEngine`), or on a Ray
cluster (`RayEngine`: one actor per worker, each loading one PoseRefiner and keeping its prepared
meshes for the whole run, with the images streamed through them). Both yield one
`refine_bop.ImageOutcome` per image as it completes and compute the same poses.

Ray is an optional extra (pip install 'scflow2[ray]') and is imported only when a RayEngine is
built. On a cluster, the dataset, the output's overlay folder and the model folder must be
readable at the same paths on every node (a shared file system), and scflow2 installed there.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Iterator, Sequence

from .errors import InputError
from .refine.config import RefinerConfig
from .refine_bop import ERROR_STATUS, BopJob, ImageOutcome, ImageRefiner, ImageWork, RowReport

RAY_INSTALL_HINT = "pip install 'scflow2[ray]'"
IN_FLIGHT_PER_WORKER = 2  # a second image queued on each actor hides the round trip


def _settings(folder, config) -> dict:
    """What the poses depend on, recorded in OUT.done.jsonl: the model folder and the RefinerConfig."""
    return {"model": str(Path(folder).resolve()), "config": repr(config)}


class LocalEngine:
    """Refines the images in this process, in the order given, with `refiner` (a PoseRefiner)."""

    def __init__(self, refiner) -> None:
        self.refiner = refiner

    @property
    def settings(self) -> dict:
        return _settings(self.refiner.folder, self.refiner.config)

    def run(self, job: BopJob, works: Sequence[ImageWork]) -> Iterator[ImageOutcome]:
        image_refiner = ImageRefiner(self.refiner, job)
        for w in works:
            yield image_refiner(w)


def import_ray():
    """-> the ray module, or InputError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise InputError(f"the ray engine needs Ray, which is not installed here: {RAY_INSTALL_HINT}") from None
    return ray


class ImageWorker:
    """The body of one Ray actor: one PoseRefiner loaded from `model_dir` once, its meshes kept."""

    def __init__(self, model_dir: str, config: RefinerConfig, threads: int | None, job: BopJob) -> None:
        from . import PoseRefiner

        self.image_refiner = ImageRefiner(PoseRefiner.from_onnx(model_dir, threads=threads, config=config), job)

    def refine(self, work: ImageWork) -> ImageOutcome:
        return self.image_refiner(work)

    def ping(self) -> int:
        return os.getpid()


def failed_outcome(work: ImageWork, reason: str) -> ImageOutcome:
    """work -> its outcome when no worker could refine it: input poses kept, every row an error."""
    reports = tuple(RowReport(e.scene_id, e.im_id, e.obj_id, ERROR_STATUS, "initial", -1.0, 0.0, 0.0, 0.0, reason)
                    for e in work.estimates)
    refined = tuple(replace(e, time_s=max(e.time_s, 0.0)) for e in work.estimates)
    return ImageOutcome(work.scene_id, work.im_id, work.rows, refined, reports, reason, work.digest)


class RayEngine:
    """Refines the images on a Ray cluster, one task per image on `workers` actors.

    model_dir: the model folder (read by every worker); config: the RefinerConfig; threads:
    onnxruntime threads per worker (each worker reserves as many of Ray's CPUs); address: a
    running cluster ('HEAD:6379' or 'auto'; None: start a local one, or use the one this process
    has started); workers: actors (None: the cluster's CPUs // threads)."""

    def __init__(self, model_dir, config: RefinerConfig = RefinerConfig(), threads: int = 1,
                 address: str | None = None, workers: int | None = None) -> None:
        if not isinstance(threads, int) or threads < 1:
            raise InputError(f"threads must be a whole number >= 1 (onnxruntime threads per worker), got {threads!r}.")
        if workers is not None and (not isinstance(workers, int) or workers < 1):
            raise InputError(f"workers must be a whole number >= 1 (or None: one per CPU), got {workers!r}.")
        if not (Path(model_dir) / "manifest.json").is_file():
            raise InputError(f"model folder {model_dir} has no manifest.json; pass an exported model folder.")
        self.ray = import_ray()
        self.model_dir, self.config, self.threads, self.address, self.workers = str(model_dir), config, threads, address, workers

    @property
    def settings(self) -> dict:
        return _settings(self.model_dir, self.config)

    def connect(self) -> bool:
        """Join the cluster (or start a local one); -> True when this call started Ray."""
        if self.ray.is_initialized():
            return False
        self.ray.init(address=self.address, include_dashboard=False, logging_level="warning")
        return True

    def worker_count(self) -> int:
        """The actors to start: `workers`, checked against the cluster's CPUs."""
        cpus = int(self.ray.cluster_resources().get("CPU", 0))
        n = self.workers if self.workers is not None else max(cpus // self.threads, 1)
        if n * self.threads > cpus:
            raise InputError(f"{n} workers of {self.threads} threads need {n * self.threads} CPUs, but the Ray cluster "
                             f"has {cpus}; pass fewer --workers, or add nodes (ray start --address HEAD:6379).")
        return n

    def run(self, job: BopJob, works: Sequence[ImageWork]) -> Iterator[ImageOutcome]:
        if not works:
            return
        started = self.connect()
        actor_class = self.ray.remote(num_cpus=self.threads)(ImageWorker)
        actors: list = []
        try:
            def new_actor():
                return actor_class.remote(self.model_dir, self.config, self.threads, job)

            actors = [new_actor() for _ in range(min(self.worker_count(), len(works)))]
            queue, pending = iter(works), {}

            def submit(actor) -> None:
                w = next(queue, None)
                if w is not None:
                    pending[actor.refine.remote(w)] = (actor, w)

            for _ in range(IN_FLIGHT_PER_WORKER):
                for a in actors:
                    submit(a)
            while pending:
                (ref,), _ = self.ray.wait(list(pending), num_returns=1)
                actor, w = pending.pop(ref)
                try:
                    outcome = self.ray.get(ref)
                except self.ray.exceptions.RayError as exc:  # a worker lost (node down, out of memory): replace it
                    outcome = failed_outcome(w, f"{type(exc).__name__}: {str(exc).splitlines()[0]}; input pose kept")
                    if isinstance(exc, self.ray.exceptions.RayActorError):
                        actors[actors.index(actor)] = actor = new_actor()
                yield outcome
                submit(actor)
        finally:
            for a in actors:
                self.ray.kill(a)
            if started:
                self.ray.shutdown()
