"""Where a sweep's runs execute: `local` worker processes (`run_all`) or the workers of a
Dask cluster (`dask`, its scheduler's address). `open_backend` is the one place that
chooses; both backends call the same work function on the same specs and give the
outcomes in spec order, so a sweep's rows are the same bit for bit on either.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from types import ModuleType
from typing import Any
from urllib.parse import urlsplit

from server.reproduce.experiments import ProgressCallback, RunOutcome, RunSpec, run_all

BACKENDS = ("local", "dask")
# How long to wait for a Dask scheduler before giving up.
CONNECT_TIMEOUT_S = 10.0

Work = Callable[[RunSpec], RunOutcome]


class BackendError(ValueError):
    """A backend that cannot be used as asked: the message, one line, says why."""


@dataclass(frozen=True)
class Runner:
    """Runs specs through a work function (a module-level one: it goes to the workers);
    `where` names the workers, for the command's last line."""

    where: str
    run: Callable[[Sequence[RunSpec], Work, ProgressCallback | None], list[RunOutcome]]


def _check_address(scheduler: str) -> None:
    # Checked here: a Client given a malformed address fails, then warns as it is deleted.
    try:
        parts = urlsplit(scheduler)
        ok = bool(parts.scheme and parts.hostname and parts.port is not None
                  and parts.path in ("", "/"))
    except ValueError:  # a port that is not a number, or out of range
        ok = False
    if not ok:
        raise BackendError(f"--scheduler {scheduler!r} must look like tcp://HOST:PORT")


def _distributed() -> ModuleType:
    # dask is the optional `cluster` extra (pyproject.toml): imported only when asked for.
    try:
        return importlib.import_module("dask.distributed")
    except ImportError as exc:
        raise BackendError("--backend dask needs dask.distributed: "
                           "pip install 'rcm-console[cluster]'") from exc


def local_runner(jobs: int) -> Runner:
    """`jobs` worker processes on this machine (1: this process)."""
    return Runner(f"{jobs} processes",
                  lambda specs, work, progress: run_all(specs, jobs, progress, work))


@contextmanager
def open_backend(name: str, jobs: int, scheduler: str | None) -> Iterator[Runner]:
    """The runner of backend `name` (one of BACKENDS): `jobs` local processes, or a
    client of the Dask scheduler at `scheduler`, closed on exit. BackendError for an
    unknown name, a scheduler missing, malformed or given to `local`, dask not
    installed or a scheduler not reached.
    """
    if name not in BACKENDS:
        raise BackendError(f"--backend {name!r}: choose from {', '.join(BACKENDS)}")
    if name == "local":
        if scheduler is not None:
            raise BackendError("--scheduler is for --backend dask")
        yield local_runner(jobs)
        return
    if scheduler is None:
        raise BackendError(f"--backend {name} needs --scheduler tcp://HOST:PORT")
    _check_address(scheduler)
    distributed = _distributed()
    try:
        client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S,
                                    set_as_default=False)
    except OSError as exc:
        first_line = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise BackendError(f"--scheduler {scheduler}: cannot connect: {first_line}") \
            from exc
    try:
        yield Runner(f"the Dask cluster at {scheduler}",
                     lambda specs, work, progress: _run_dask(distributed, client, specs,
                                                             work, progress))
    finally:
        client.close()


def _run_dask(distributed: ModuleType, client: Any, specs: Sequence[RunSpec], work: Work,
              progress: ProgressCallback | None) -> list[RunOutcome]:
    """Every spec through `work` on the cluster's workers; outcomes in spec order."""
    futures = client.map(work, list(specs), pure=False)
    try:
        for done, _ in enumerate(distributed.as_completed(futures, loop=client.loop),
                                 start=1):
            if progress is not None:
                progress(done, len(futures))
        return client.gather(futures)
    except BaseException:
        # Ctrl-C or a failed run: the cluster drops the runs not yet done.
        client.cancel(futures)
        raise
