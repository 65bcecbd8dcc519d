"""The run over a twin's scenes: in up to two processes (each gets what the scenes share once) or as Ray tasks
on a cluster (``--ray``), with a progress bar; a scene whose truth file exists is kept, so a stopped run
continues where it stopped.
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from tqdm import tqdm

from rgbdman.errors import ConfigError, DataError, InputError
from rgbdman.twin.parts import builtin_parts
from rgbdman.twin.rig import Rig
from rgbdman.twin.scenes import TwinOptions
from rgbdman.twin.shots import make_scene

#: what every scene of a run shares (set once per worker process by _init_worker)
_SHARED: tuple[Rig, str, TwinOptions] | None = None


def _init_worker(rig: Rig, renderer: str, options: TwinOptions) -> None:
    global _SHARED
    _SHARED = (rig, renderer, options)


def _worker(args: tuple[Path, int, int, list[str]]) -> int:
    assert _SHARED is not None, "_init_worker sets what the scenes share"
    make_scene(*args, *_SHARED)
    return args[1]


def run_scenes(
    jobs: list[tuple[Path, int, int, list[str]]],
    shared: tuple[Rig, str, TwinOptions],
    scenes: int,
    workers: int | None,
    progress: bool,
    ray: str | None = None,
) -> None:
    """Make the scenes of ``jobs``, in up to two processes (each gets what the scenes share once), or as
    Ray tasks on the cluster at address ``ray`` (:func:`_run_scenes_on_ray`)."""
    if ray is not None:
        _run_scenes_on_ray(jobs, shared, scenes, ray, workers=workers, progress=progress)
        return
    n_workers = workers or min(2, os.cpu_count() or 1)
    bar = tqdm(total=scenes, initial=scenes - len(jobs), desc="scenes", unit="scene", disable=not progress)
    if n_workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=n_workers, initializer=_init_worker, initargs=shared) as pool:
            for _ in pool.map(_worker, jobs, chunksize=4):
                bar.update()
    else:
        for job in jobs:
            make_scene(*job, *shared)
            bar.update()
    bar.close()


#: with ``--ray`` and no ``--workers``: scenes submitted at once per CPU of the cluster (the others wait on the driver)
RAY_SCENES_PER_CPU = 2


#: what ``--ray`` needs installed
RAY_INSTALL_HINT = "pip install ray (or pip install 'rgbdman[cluster]')"


def _run_scenes_on_ray(
    jobs: list[tuple[Path, int, int, list[str]]],
    shared: tuple[Rig, str, TwinOptions],
    scenes: int,
    address: str,
    *,
    workers: int | None,
    progress: bool,
) -> None:
    """Make the scenes of ``jobs`` as Ray tasks, one a scene (one CPU each), on the cluster at ``address``.

    ``address``: ``local`` starts Ray on this machine (``workers`` CPUs, default all), ``auto`` or
    ``HOST:6379`` joins a cluster (:func:`rgbdman.cluster.connect_ray`); a Ray already initialised in
    this process is used as it is. What the scenes share goes into Ray's object store once. At most
    ``workers`` scenes are submitted at once (default :data:`RAY_SCENES_PER_CPU` per CPU of the
    cluster, counted again every 10 s as nodes join), so a driver of 100 000 scenes holds that
    many task references, not 100 000. Each task writes its scene's files itself: every node must see the
    output folder at the same path (shared storage). A scene's truth file is written last, so a
    scene is made or missing, never half made: a task retried after its node died, or a re-run of
    the command, makes only the scenes whose truth is missing.

    Raises:
        ConfigError: Ray is not installed, or ``workers`` is below 1.
        RgbdmanError: a scene's own error (a bad file ...), as the scene raised it; the other scenes
            are cancelled (those finished are kept).
    """
    from rgbdman.cluster import connect_ray, import_ray

    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be at least 1 with --ray (scenes at once), got {workers}")
    ray = import_ray(RAY_INSTALL_HINT)
    if not jobs:
        return
    started = connect_ray(ray, address, workers)
    try:
        shared_ref = ray.put(_portable(shared))
        task = ray.remote(_ray_scene).options(num_cpus=1, max_retries=3)
        portable = [(out.resolve(), i, seed, classes) for out, i, seed, classes in jobs]
        with tqdm(total=scenes, initial=scenes - len(jobs), desc="scenes", unit="scene", disable=not progress) as bar:
            _submit_and_wait(ray, lambda job: task.remote(job, shared_ref), portable, workers, bar)
    finally:
        if started:
            ray.shutdown()


def _submit_and_wait(
    ray: Any, submit: Any, jobs: list[tuple[Path, int, int, list[str]]], workers: int | None, bar: Any
) -> None:
    """Submit the scenes of ``jobs`` (``submit(job)``: its task's reference), a window at a time; wait for each.

    Raises the first failed scene's error after cancelling the tasks in flight (Ctrl-C too).
    """
    import time

    queue = iter(jobs)
    in_flight: dict[Any, int] = {}
    limit, counted = 1, -float("inf")
    try:
        while True:
            if workers is None and time.monotonic() - counted > 10.0:
                limit = max(1, int(RAY_SCENES_PER_CPU * ray.cluster_resources().get("CPU", 1)))
                counted = time.monotonic()
            while len(in_flight) < (workers or limit) and (job := next(queue, None)) is not None:
                in_flight[submit(job)] = job[1]
            if not in_flight:
                return
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                _raise_scene_error(ray, ref, in_flight.pop(ref))
                bar.update()
    except BaseException:
        for ref in in_flight:
            ray.cancel(ref)
        raise


def _raise_scene_error(ray: Any, ref: Any, index: int) -> None:
    """Nothing when scene ``index``'s task succeeded; else its own exception (a Ray error when there is none)."""
    try:
        failed = ray.get(ref)
    except ray.exceptions.RayError as e:  # RayTaskError: the scene raised; others: its worker or node died
        cause = getattr(e, "cause", None)  # the scene's exception, raised in the task
        if isinstance(cause, Exception):
            raise cause from None
        raise RuntimeError(f"scene_{index:04d}: its Ray task failed: {' '.join(str(e).split())[:500]}") from None
    if failed is not None:  # what _ray_scene sent of a DataError or an InputError
        kind, where, problem = failed
        raise DataError(where, problem) if kind == "DataError" else InputError(where, problem)


def _ray_scene(
    job: tuple[Path, int, int, list[str]], shared: tuple[Rig, str, TwinOptions, bool]
) -> tuple[str, Any, str] | None:
    """One scene (a Ray task): :func:`~rgbdman.twin.shots.make_scene`, which keeps a scene whose truth file exists.

    ``shared``: :func:`_portable`'s; when its last item says so, the parts are this process's
    :func:`~rgbdman.twin.parts.builtin_parts` (the default twin is known by them, not by a copy).
    Returns None, or the scene's DataError or InputError as ``(kind, path or argument, problem)``:
    their pickles do not load (they are made of two arguments, pickled as one message), so Ray
    could not hand them to the driver as they are.
    """
    rig, renderer, options, builtin = shared
    if builtin:
        options = dataclasses.replace(options, parts=builtin_parts())
    try:
        make_scene(*job, rig, renderer, options)
    except DataError as e:
        return "DataError", str(e.path), e.problem
    except InputError as e:
        return "InputError", e.argument, str(e)
    return None


def _portable(shared: tuple[Rig, str, TwinOptions]) -> tuple[Rig, str, TwinOptions, bool]:
    """What the scenes share, as a Ray task gets it: the folders the scenes read named by absolute path
    (a task's working folder is not the driver's; ``--textures`` files are absolute already), and
    whether the parts are the built-in ones (:attr:`~rgbdman.twin.scenes.TwinOptions.is_default` asks ``parts is
    builtin_parts()``, which a copy sent to another process is not)."""
    rig, renderer, options = shared
    if options.backgrounds is not None:
        real = dataclasses.replace(options.backgrounds, folder=options.backgrounds.folder.resolve())
        options = dataclasses.replace(options, backgrounds=real)
    return rig, renderer, options, options.parts is builtin_parts()
