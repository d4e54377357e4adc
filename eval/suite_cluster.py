"""Suites on a dask.distributed cluster: the workers' view of the file system, and cases as tasks.

`eval.suite.run_suite` with ``scheduler="tcp://HOST:PORT"`` (``toothbench suite --scheduler``)
renders each dataset's samples on the cluster's workers (`synth.generation.generate` given the client:
this process writes the dataset in sample order, so resume and determinism hold as for
``generate --scheduler``) and runs each case as a task on a worker, submitted as soon as its
dataset is complete, so the cases of one dataset run while the next one renders. A worker rebuilds
the case's method from its suite entry (`eval.suite._dask_case`; a method object is never sent)
and keeps it for the next case of that entry. It stages the inputs, runs the method and scores the
prediction, writing RUN/cases/<case>/ as a local run does; this process alone appends the records
to cases.jsonl and writes results.csv, results.parquet, summary.json and report.html.

The workers must therefore share the file system with this process, at the same paths: they read
the datasets and the suite file's folder and write into the run folder. `check_workers_share`
checks every worker before a case runs (each reads back the run's suite.json), and a case whose
sample folder its worker cannot see stops the suite with an error naming the worker
(`require_visible`). A worker that dies while running a case (after dask's retries) makes that
case an 'error' case, as a method's failure does.

An interruption (Ctrl-C) cancels the tasks that have not started; the cases finished so far are in
cases.jsonl, so ``--resume`` continues. A case already running on a worker runs to its end there
(dask cannot stop a running task) and its record is dropped: let it end (or restart the workers)
before resuming into the same run folder.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from eval.suite_config import Case
from synth.core.errors import InputError

__all__ = ["CaseTasks", "check_workers_share", "require_visible", "worker_name"]

_SHARED_RULE = ("the workers read the datasets and the suite's folder and write into the run folder, "
                "so they must see this machine's file system at the same paths: start them where it "
                "is mounted (or run without --scheduler)")


def worker_name() -> str:
    """The dask worker this runs on (its address and host), or the host outside a worker."""
    try:
        from distributed import get_worker

        return f"{get_worker().address} on {platform.node()}"
    except (ImportError, ValueError):
        return platform.node()


def _sees_run(run: str, digest: str, base: str) -> str | None:
    """On a worker: what keeps it from working in `run` (None if nothing): the folder and the
    suite.json this client wrote there (sha256 `digest`), write access, the suite's folder."""
    folder = Path(run)
    if not folder.is_dir():
        return f"it cannot see the run folder {run}"
    try:
        data = (folder / "suite.json").read_bytes()
    except OSError as error:
        return f"it cannot read {folder / 'suite.json'} ({error.strerror or error})"
    if hashlib.sha256(data).hexdigest() != digest:
        return (f"its {folder / 'suite.json'} is not the one this client wrote (another file system "
                "mounted at the same path?)")
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"it cannot write into the run folder {run}"
    if not Path(base).is_dir():
        return f"it cannot see the suite's folder {base} (method commands run there)"
    return None


def check_workers_share(client, run: Path, base: Path, *, progress: bool = True) -> int:
    """Check that every worker of `client` sees the run folder this client wrote (its suite.json),
    may write into it, and sees `base`; waits for a first worker when there is none.

    Parameters
    ----------
    client : distributed.Client
    run, base : Path
        Absolute paths: the run folder (holding suite.json already) and the suite file's folder.
    progress : bool
        Say so on stderr while waiting for a worker.

    Returns
    -------
    int
        The number of workers checked.

    Raises
    ------
    InputError
        Naming the first worker that cannot, what it cannot, and the fix.
    """
    if not client.scheduler_info().get("workers"):
        if progress:
            print(f"waiting for a dask worker to join the scheduler {client.scheduler_info().get('address')} "
                  "(start one with `dask worker ADDRESS --nthreads 1`)", file=sys.stderr)
        client.wait_for_workers(1)
    digest = hashlib.sha256((run / "suite.json").read_bytes()).hexdigest()
    answers = client.run(_sees_run, str(run), digest, str(base))
    for address, problem in sorted(answers.items()):
        if problem:
            raise InputError(f"dask worker {address}: {problem}; {_SHARED_RULE}")
    return len(answers)


def require_visible(sample: Path) -> None:
    """On a worker, before a case: its sample folder, which this client has seen complete, must be
    there.

    Raises
    ------
    InputError
        Naming this worker and the folder, if it cannot see it.
    """
    if not sample.is_dir():
        raise InputError(f"dask worker {worker_name()} cannot see the sample folder {sample}, which "
                         f"the client sees complete; {_SHARED_RULE}")


class CaseTasks:
    """The cases submitted to a cluster, collected as they finish.

    Parameters
    ----------
    client : distributed.Client
    finish : callable(record)
        Called in this thread with each finished case's record (appends it to the log).
    failed : callable(case, message) -> dict
        The 'error' record of a case whose worker died.
    """

    def __init__(self, client, *, finish: Callable[[dict], None],
                 failed: Callable[[Case, str], dict]):
        self._client = client
        self._finish = finish
        self._failed = failed
        self._pending: dict[Any, Case | list[Case]] = {}

    def submit(self, case: Case, task: Callable, *args) -> None:
        """Run ``task(*args)`` (a case's record) on a worker."""
        future = self._client.submit(task, *args, key=f"case-{case.id}-{os.urandom(4).hex()}", pure=False)
        self._pending[future] = case

    def submit_group(self, cases: list[Case], task: Callable, *args) -> None:
        """Run ``task(*args)`` (the records of `cases`, in their order) on one worker: the cases of
        one sample, whose methods then share its alignment and fit there (`recon.memo`)."""
        future = self._client.submit(task, *args, key=f"cases-{cases[0].id}-{os.urandom(4).hex()}",
                                     pure=False)
        self._pending[future] = list(cases)

    def collect(self, *, wait: bool = False) -> None:
        """Hand every finished case to `finish`; with `wait`, until none is left.

        Raises
        ------
        InputError
            A worker's (it cannot see the files: `require_visible`).
        """
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        ready = as_completed(list(self._pending)) if wait else [f for f in list(self._pending) if f.done()]
        for future in ready:
            cases = self._pending.pop(future)
            try:
                records = future.result()
            except KilledWorker as error:
                message = f"the dask worker running it died ({error})"
                records = ([self._failed(case, message) for case in cases] if isinstance(cases, list)
                           else self._failed(cases, message))
            future.release()
            for record in (records if isinstance(cases, list) else [records]):
                self._finish(record)

    def cancel(self) -> None:
        """Cancel the cases not yet finished (one running on a worker runs to its end there)."""
        if self._pending:
            self._client.cancel(list(self._pending))
            self._pending.clear()
