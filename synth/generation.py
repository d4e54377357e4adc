"""The dataset generation job: sample, render and write N samples of a scene, resumably.

Sample `i` of a run with seed `S` is fully determined by (scene file, S, i) (see `synth.scene`), so
samples may be rendered in any order, by any number of workers, and an interrupted run resumed with
`--resume` writes exactly the samples it lacks: the result equals an uninterrupted run (same files,
byte for byte, on the same machine and variant). Workers are separate processes (`spawn`), each with
its own `RenderWorker` and Dr.Jit thread count cores / workers; the parent alone writes the dataset.

With ``scheduler="tcp://HOST:PORT"`` the samples are submitted to a dask.distributed cluster
(`_dask_render`): each dask worker process keeps one `RenderWorker` per (scene, spp) alive in a
process-global cache, so its Mitsuba scene is built once and updated between samples. The client
(this process) collects the results in sample order and writes them exactly as the local path does,
so resume and determinism hold (on workers of the same machine type and Mitsuba variant; a result
rendered with another variant than the client's is refused). Run dask workers with one thread each
(``dask worker tcp://HOST:PORT --nthreads 1``): Dr.Jit uses every core of the process. The workers
need no access to the dataset folder (the client writes it); a suite run on a cluster does need a
shared file system (`eval.suite`).

With ``shard=(I, N)`` (``--shard I/N``, I from 1 to N) the run writes only the samples i with
i % N == I - 1 into its own dataset folder, each byte for byte what the unsharded run writes, and
records the shard in dataset.json; `synth.shards.merge_shards` (``toothbench merge``) joins the N
shards into the dataset the unsharded run would have written.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import platform
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from synth import __version__
from synth.core.dataset import DatasetWriter, SampleFile
from synth.core.errors import InputError
from synth.mitsuba_env import choose_variant, find_llvm
from synth.render import RenderWorker, release_memory
from synth.scene import check_scene_files, sample_scene
from synth.scene_config import SceneConfig
from synth.shards import check_shard, shard_indices

if TYPE_CHECKING:
    import distributed

__all__ = ["BackgroundSampler", "GenerateResult", "connect_scheduler", "dataset_info", "generate",
           "package_sample", "pipelined_samples", "render_sample", "render_variant"]


def render_variant() -> str:
    """The Mitsuba variant `generate` renders with on this machine (`synth.mitsuba_env.choose_variant`,
    which also sets it)."""
    return choose_variant()


def dataset_info(config: SceneConfig, *, seed: int, spp: int | None, scene_file: str,
                 variant: str) -> dict[str, Any]:
    """The `dataset.json` object: resolved config, seed, spp and tool versions."""
    import drjit
    import mitsuba

    llvm = find_llvm() if variant.startswith("llvm") else None
    import cv2
    import trimesh

    return {
        "toothbench": __version__,
        "scene_file": scene_file,
        "scene": config.model_dump(mode="json"),
        "seed": int(seed),
        "spp": int(spp or config.render.spp),
        "versions": {"mitsuba": mitsuba.__version__, "drjit": drjit.__version__,
                     "numpy": np.__version__, "opencv": cv2.__version__, "trimesh": trimesh.__version__,
                     "python": platform.python_version()},
        "variant": variant,
        "llvm": str(llvm) if llvm else None,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def package_sample(sample, passes, index: int, t_sample: float) -> tuple[str, dict, dict, dict]:
    """(id, files, manifest record, timings) of one rendered sample."""
    params = dict(sample.params)
    params["exposure"] = passes.exposure
    params["nonfinite_pixels"] = passes.nonfinite_pixels
    params["index"] = index
    files = {
        SampleFile.IMAGE: passes.image, SampleFile.DIFFUSE: passes.diffuse, SampleFile.HIGHLIGHT: passes.highlight,
        SampleFile.MASK: passes.mask, SampleFile.LABELS: passes.labels, SampleFile.DEPTH: passes.depth,
        SampleFile.NORMALS: passes.normals, SampleFile.CAMERA: sample.camera.to_dict(), SampleFile.TOOTH: sample.tooth,
        SampleFile.SCENE: params,
    }
    record = {"seed": sample.seed, "index": index, "tooth": sample.fdi,
              "view": params["camera"]["view"]}
    timings = dict(passes.timings, sample=t_sample)
    return f"{index:06d}", files, record, timings


def render_sample(worker, config: SceneConfig, index: int) -> tuple[str, dict, dict, dict]:
    """Sample, render and package sample `index`: (id, files, manifest record, timings).

    Starts by freeing the previous sample's memory (`synth.render.release_memory`)."""
    t0 = time.perf_counter()
    release_memory()
    sample = sample_scene(config, index)
    t1 = time.perf_counter()
    passes = worker.render(sample)
    return package_sample(sample, passes, index, t1 - t0)


def _timed_sample(config: SceneConfig, index: int):
    t0 = time.perf_counter()
    sample = sample_scene(config, index)
    return sample, time.perf_counter() - t0


def _sampler_main(fd: int) -> None:
    """The background sampling process (`python -c ... FD`, see `BackgroundSampler`): at the
    lowest CPU priority (nice 19), so that it runs on the cycles the render leaves idle and yields
    the cores to it otherwise. Receives the scene's JSON, then sample indices; sends back
    (SampledScene, seconds) or the exception; None ends it."""
    import signal
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's; its exit ends this one
    try:
        os.nice(19)
    except OSError:  # not permitted: it still works, it only competes at normal priority
        pass
    conn = Connection(fd)
    try:
        config = SceneConfig.model_validate_json(conn.recv())
        while (index := conn.recv()) is not None:
            if index == "nice":
                conn.send(os.nice(0))
                continue
            # the previous scene's reference cycles: without this the process grew 2.5x over 100
            # samples
            release_memory()
            try:
                result = _timed_sample(config, index)
            except Exception as error:  # noqa: BLE001 - raised again in the parent
                result = error
            conn.send(result)
    except (EOFError, OSError):  # the parent is gone (ended, interrupted or killed)
        pass


class BackgroundSampler:
    """`sample_scene` of one index at a time in a nice-19 child process (`_sampler_main`).

    The child is a fresh interpreter (``python -c``) that imports only toothbench, talking over a
    socket pair: unlike multiprocessing's spawn, it never imports the caller's main script, so a
    script without an ``if __name__ == "__main__":`` guard works, and its top-level code does
    not run twice. The parent receives the pickled scene on its own thread (`result`), so the
    arrays are allocated where the render frees them (received by a pool's helper thread
    instead, they go to another glibc arena and this process's RSS settles higher:
    bench/FINDINGS.md, background sampling).
    """

    def __init__(self, config: SceneConfig):
        import socket
        import subprocess
        import sys
        from multiprocessing.connection import Connection

        self._config = config
        mine, theirs = socket.socketpair()
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self._process = subprocess.Popen(
            [sys.executable, "-c", "import sys; from synth.generation import _sampler_main; "
             "_sampler_main(int(sys.argv[1]))", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL)
        theirs.close()
        self._conn = Connection(mine.detach())
        self._pending: int | None = None
        self.alive = True
        self._send(config.model_dump_json())

    def _fall_back(self) -> None:
        """The child is gone: warn once; from now on `result` samples in this process."""
        self.alive, self._pending = False, None
        try:
            code = self._process.wait(timeout=5)
        except Exception:  # noqa: BLE001 - still running, but its socket is gone
            code = None
        warnings.warn(f"the background sampling process ended (exit code {code}); the remaining "
                      "scenes are sampled in this process", RuntimeWarning, stacklevel=4)

    def _send(self, message) -> None:
        try:
            self._conn.send(message)
        except OSError:
            self._fall_back()

    def submit(self, index: int) -> None:
        """Start sampling `index` there (nothing, once the child is gone)."""
        if self._pending is not None:
            raise RuntimeError("BackgroundSampler.submit: the previous sample was not collected")
        if self.alive:
            self._send(int(index))
            self._pending = int(index) if self.alive else None

    def result(self, index: int):
        """(SampledScene, seconds) of `index`: the child's if it was submitted there (its
        exception is raised here), else sampled in this process."""
        if self._pending is not None:
            if self._pending != index:
                raise RuntimeError(f"BackgroundSampler.result({index}): sample {self._pending} "
                                   "was submitted")
            self._pending = None
            try:
                out = self._conn.recv()
            except (EOFError, OSError):
                self._fall_back()
            else:
                if isinstance(out, BaseException):
                    raise out
                return out
        return _timed_sample(self._config, index)

    def niceness(self) -> int:
        self._conn.send("nice")
        return self._conn.recv()

    def close(self) -> None:
        """End the child: closing the socket makes its next receive or send fail, and it exits
        (`_sampler_main`), also when an interruption left a message half read."""
        import subprocess

        self._conn.close()
        try:
            self._process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()

    def __enter__(self) -> BackgroundSampler:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def pipelined_samples(worker, config: SceneConfig, indices: list[int], *,
                      background: str = "process") -> Iterator[tuple[str, dict, dict, dict]]:
    """`render_sample` of each index in turn, with the next scene sampled in the background.

    The files are those of `render_sample` byte for byte: a sample depends only on (scene, seed,
    index), not on where or when it was drawn (tested).

    background='process' (default): one child process at the lowest CPU priority (nice 19)
    samples scene i+1 from the moment scene i's render starts, and hands it over pickled. Dr.Jit's
    render does not keep both cores busy all the time (tracing and launching the kernels, the
    film, the passes' parameter writes are single-threaded), and a nice-19 process gets the cores
    only when nothing of normal priority wants them, so the sampling runs on cycles the render
    leaves idle instead of slowing it. The child holds the scene modules and one scene. See
    `BackgroundSampler`.

    background='thread': a thread of this process samples scene i+1 only after scene i's Mitsuba
    calls (`RenderWorker.render`'s `after_mitsuba`), overlapped with the post-processing and the
    writing. A low-priority thread would share the interpreter lock with the render's Python side,
    which it could hold while it waits for a core; at normal priority, sharing the cores with the
    render slows the render by more than the sampling it hides.

    Measurements of both: bench/FINDINGS.md (background sampling).

    Timings as `render_sample`'s ('sample' is the background's own time), plus 'sample_wait':
    seconds the main path spent before this sample's render waiting for its scene and freeing the
    previous sample's memory.
    """
    from concurrent.futures import ThreadPoolExecutor

    if background not in ("process", "thread"):
        raise ValueError(f"background={background!r}: expected 'process' or 'thread'")
    if not indices:
        return
    def rendered(sample, index, t_sample, t_wait, after=None):
        passes = worker.render(sample, after_mitsuba=after)
        sid, files, record, timings = package_sample(sample, passes, index, t_sample)
        timings["sample_wait"] = t_wait
        return sid, files, record, timings

    if background == "process":
        with BackgroundSampler(config) as sampler:
            if len(indices) > 1:
                sampler.submit(indices[1])  # sampled there while the first is sampled here
            for k, index in enumerate(indices):
                t0 = time.perf_counter()
                sample, t_sample = _timed_sample(config, index) if k == 0 else sampler.result(index)
                release_memory()  # the previous sample's cycles, before this one's buffers
                t_wait = time.perf_counter() - t0
                if 0 < k < len(indices) - 1:
                    sampler.submit(indices[k + 1])  # sampled there while this one renders
                yield rendered(sample, index, t_sample, t_wait)
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="sample_scene") as pool:
        pending = [pool.submit(_timed_sample, config, indices[0])]
        for k, index in enumerate(indices):
            t0 = time.perf_counter()
            sample, t_sample = pending.pop().result()
            release_memory()
            t_wait = time.perf_counter() - t0
            after = None
            if k + 1 < len(indices):
                def after(next_index=indices[k + 1]):
                    pending.append(pool.submit(_timed_sample, config, next_index))
            yield rendered(sample, index, t_sample, t_wait, after)


_WORKER: dict[str, Any] = {}


def _init_worker(config_json: str, spp: int | None, threads: int) -> None:
    config = SceneConfig.model_validate_json(config_json)
    _WORKER["config"] = config
    _WORKER["worker"] = RenderWorker(config, spp=spp, threads=threads)


def _work(index: int):
    return render_sample(_WORKER["worker"], _WORKER["config"], index)


_DASK_WORKERS: dict[tuple[str, int | None], Any] = {}
_CONNECT_TIMEOUT = "20s"


def _dask_render(config_json: str, spp: int | None, index: int) -> tuple[str, tuple]:
    """Render sample `index` on a dask worker, reusing this process's `RenderWorker` for the scene."""
    key = (config_json, spp)
    if key not in _DASK_WORKERS:
        _DASK_WORKERS.clear()  # one loaded scene per process
        config = SceneConfig.model_validate_json(config_json)
        _DASK_WORKERS[key] = (config, RenderWorker(config, spp=spp))
    config, worker = _DASK_WORKERS[key]
    return worker.variant, render_sample(worker, config, index)


def connect_scheduler(scheduler: str):
    """A dask.distributed ``Client`` connected to the scheduler at `scheduler`.

    Parameters
    ----------
    scheduler : str
        ``tcp://HOST:PORT`` of a running ``dask scheduler``.

    Returns
    -------
    distributed.Client
        The caller closes it.

    Raises
    ------
    InputError
        If no scheduler answers at `scheduler` within 20 s, saying how to start one.
    ImportError
        If dask.distributed is not installed.
    """
    try:
        from distributed import Client
    except ImportError as error:
        raise ImportError("--scheduler needs dask.distributed: pip install 'toothbench[cluster]' "
                          "(or 'dask[distributed]>=2024.1,<2027')") from error
    try:
        return Client(scheduler, timeout=_CONNECT_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as error:
        raise InputError(f"--scheduler {scheduler}: could not connect to a dask scheduler ({error}); "
                         "start one with `dask scheduler` and workers with `dask worker "
                         f"{scheduler} --nthreads 1`, or run without --scheduler") from None


def _dask_results(scheduler: str | distributed.Client, config: SceneConfig, spp: int | None, todo: list[int],
                  variant: str) -> Iterator:
    """The results of `todo` rendered on the cluster, in sample order. `scheduler` is an address
    (a client is opened and closed here) or a connected Client (left open; what it has not
    delivered is cancelled when this ends early)."""
    owned = isinstance(scheduler, str)
    client = connect_scheduler(scheduler) if owned else scheduler
    futures = []
    try:
        config_json = config.model_dump_json()
        futures = [client.submit(_dask_render, config_json, spp, i, pure=False) for i in todo]
        for future in futures:  # in sample order, as the local path writes them
            worker_variant, result = future.result()
            future.release()
            if worker_variant != variant:
                raise InputError(f"a dask worker rendered with Mitsuba variant {worker_variant!r}, "
                                 f"this client with {variant!r}: image.png would differ from a "
                                 "local run; give the workers the same backend (libLLVM 16+ or CUDA)")
            yield result
    finally:
        if owned:
            client.close()
        else:
            left = [f for f in futures if f.status == "pending"]
            if left:
                client.cancel(left)


@dataclass
class GenerateResult:
    """What a `generate` run did.

    Attributes
    ----------
    root : Path
    written, skipped : int
        Samples written now; samples already complete (resume).
    timings : list[dict]
        Per written sample, seconds (see `Passes.timings`, plus 'sample' and 'write').
    variant : str
    """

    root: Path
    written: int
    skipped: int
    timings: list[dict]
    variant: str


def generate(config: SceneConfig, out: str | os.PathLike, *, n: int, seed: int | None = None,
             spp: int | None = None, workers: int = 1,
             scheduler: str | distributed.Client | None = None,
             shard: tuple[int, int] | None = None, resume: bool = False, scene_file: str = "",
             progress: Callable[[int, int], None] | None = None,
             stop_after: int | None = None, pipeline: bool = True) -> GenerateResult:
    """Write samples 0..n-1 of `config` (or those of one `shard`) into the dataset folder `out`.

    Parameters
    ----------
    config : SceneConfig
    out : path
    n : int
        Number of samples.
    seed : int, optional
        Overrides the scene's seed.
    spp : int, optional
        Overrides render.spp.
    workers : int
        Render processes (1: render in this process).
    scheduler : str or distributed.Client, optional
        ``tcp://HOST:PORT`` of a dask.distributed scheduler, or a Client connected to one (used and
        left open): render on its workers (module docstring); `workers` must then be 1.
    shard : (int, int), optional
        (I, N), 1 <= I <= N <= n: write only the samples i with i % N == I - 1 (module docstring);
        dataset.json records ``"shard": {"index": I, "count": N, "n": n}``.
    resume : bool
        Complete a dataset already in `out`.
    progress : callable(done, total), optional
        Called after each sample (total: the samples of this run, or of its shard).
    stop_after : int, optional
        Stop after writing this many samples (tests of resume).
    pipeline : bool
        With one local worker, sample the next scene in a nice-19 background process while this
        one renders (`pipelined_samples`; the same files as without).

    Raises
    ------
    InputError
        If `n` or `workers` is below 1, `workers` > 1 with `scheduler`, `shard` is not 1 <= I <= N
        <= n, the scheduler cannot be reached, or `out` holds another dataset (see `DatasetWriter`;
        a shard's folder holds another shard, say).
    ImportError
        If `scheduler` is given and dask.distributed is not installed.
    """
    if n < 1:
        raise InputError(f"--n {n}: expected at least 1 sample")
    if workers < 1:
        raise InputError(f"--workers {workers}: expected at least 1")
    if scheduler and workers != 1:
        raise InputError(f"--workers {workers} with --scheduler {scheduler}: the cluster's workers "
                         "render; drop --workers (start more dask workers instead)")
    if shard is not None:
        shard = check_shard(shard, n=n)
    if seed is not None:
        config = config.model_copy(update={"seed": int(seed)})
    check_scene_files(config)
    variant = choose_variant()
    info = dataset_info(config, seed=config.seed, spp=spp, scene_file=scene_file, variant=variant)
    if shard is not None:
        info["shard"] = {"index": shard[0], "count": shard[1], "n": int(n)}
    indices = shard_indices(n, shard)
    writer = DatasetWriter(out, info, resume=resume)
    todo = [i for i in indices if f"{i:06d}" not in writer.done]
    writer.reserve(f"{i:06d}" for i in todo)
    total = len(indices)
    skipped = total - len(todo)
    if stop_after is not None:
        todo = todo[:stop_after]
    timings: list[dict] = []
    done = skipped
    if progress:
        progress(done, total)

    def results() -> Iterator:
        if scheduler:
            yield from _dask_results(scheduler, config, spp, todo, variant)
        elif workers == 1 or len(todo) <= 1:
            worker = RenderWorker(config, spp=spp)
            if pipeline:
                yield from pipelined_samples(worker, config, todo)
            else:
                for i in todo:
                    yield render_sample(worker, config, i)
        else:
            threads = max(1, (os.cpu_count() or 1) // workers)
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker,
                          initargs=(config.model_dump_json(), spp, threads)) as pool:
                yield from pool.imap(_work, todo)

    try:
        for sample_id, files, record, t in results():
            t0 = time.perf_counter()
            writer.write_sample(sample_id, files, record)
            t["write"] = time.perf_counter() - t0
            timings.append(t)
            done += 1
            if progress:
                progress(done, total)
    except BaseException:
        writer.abandon()  # a run that wrote nothing leaves no folder behind
        raise
    return GenerateResult(Path(out), len(timings), skipped, timings, variant)

