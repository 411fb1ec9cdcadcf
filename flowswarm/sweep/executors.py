"""Where a sweep's runs run: one run on a worker (BLAS pinned to one thread) and the
executors (a local process pool, or a Dask cluster).

Part of :mod:`flowswarm.sweep` (docs/studies.md).
"""

from __future__ import annotations

import ctypes
import logging
import os
import socket
import time
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from agent import __version__
from agent.spec import RunSpec
from flowswarm.sweep.plan import Run, describe_error
from flowswarm.sweep.results import EXECUTOR_FAILURE, figures_of

#: Environment of every worker: one BLAS/OpenMP thread, so a run's arithmetic (and its
#: rounding) does not depend on the machine's core count or on the executor.
BLAS_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: Seconds to reach a Dask scheduler (and for it to have a worker) before giving up.
CONNECT_TIMEOUT = 10.0
# -- one run on a worker --------------------------------------------------------------------

_BLAS_SET = ("openblas_set_num_threads", "openblas_set_num_threads64_",
             "scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
             "MKL_Set_Num_Threads")
_BLAS_GET = ("openblas_get_num_threads", "openblas_get_num_threads64_",
             "scipy_openblas_get_num_threads", "scipy_openblas_get_num_threads64_",
             "MKL_Get_Max_Threads")


def _blas_libraries() -> list[ctypes.CDLL]:
    """The BLAS libraries loaded in this process (OpenBLAS, MKL), from ``/proc/self/maps``."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    paths = set()
    for line in maps.splitlines():
        fields = line.split(maxsplit=5)
        name = fields[5] if len(fields) == 6 else ""
        if ".so" in name and any(part in Path(name).name for part in ("openblas", "mkl_rt")):
            paths.add(name)
    libraries = []
    for path in sorted(paths):
        try:
            libraries.append(ctypes.CDLL(path))
        except OSError:
            continue
    return libraries


def _call_first(library: ctypes.CDLL, names: Sequence[str], *args: int) -> int | None:
    for name in names:
        function = getattr(library, name, None)
        if function is not None:
            return function(*args)
    return None


def blas_threads() -> int | None:
    """The most threads any loaded BLAS library would use (``None``: none found)."""
    counts = [_call_first(library, _BLAS_GET) for library in _blas_libraries()]
    counts = [count for count in counts if count is not None]
    if not counts:
        try:
            from threadpoolctl import threadpool_info
        except ImportError:
            return None
        counts = [info["num_threads"] for info in threadpool_info()
                  if info.get("user_api") == "blas"]
    return max(counts) if counts else None


def pin_blas_threads() -> int | None:
    """One BLAS/OpenMP thread in this process; returns :func:`blas_threads` after.

    The environment (:data:`BLAS_ENV`) covers libraries loaded later and child
    processes; the libraries already loaded (numpy's OpenBLAS, read its thread
    count when it loaded) are set through their own ``*_set_num_threads``
    (threadpoolctl where no library is found in ``/proc/self/maps``). The worker
    initializer of the local pool, and every run (for a Dask worker started by
    someone else), call it.
    """
    os.environ.update(BLAS_ENV)
    libraries = _blas_libraries()
    for library in libraries:
        _call_first(library, _BLAS_SET, 1)
    if not libraries:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            return None
        threadpool_limits(1)
    return blas_threads()

def run_task(task: Mapping[str, Any]) -> dict[str, Any]:
    """One run on a worker: ``{"status", "error", "figures", "blas_threads", "worker"}``.

    ``task`` holds the complete description (``spec``: :meth:`RunSpec.to_dict`),
    the directory its relative paths start from (``base_dir``) and the sweep's
    flowswarm version (a worker of another version refuses, as an executor failure).
    Any exception of the run is caught and reported.
    """
    started = time.perf_counter()
    reply: dict[str, Any] = {"status": "failed", "error": "", "figures": {},
                             "blas_threads": pin_blas_threads(),
                             "worker": f"{socket.gethostname()}:{os.getpid()}"}
    if task["flowswarm"] != __version__:
        reply["error"] = (f"{EXECUTOR_FAILURE}the worker runs flowswarm {__version__}, the "
                          f"sweep {task['flowswarm']}: install the same version on every worker")
        return reply
    from simworld.engine import run

    try:
        base_dir = None if task["base_dir"] is None else Path(task["base_dir"])
        spec = RunSpec.from_dict(task["spec"], base_dir=base_dir)
        result = run(spec)
    except Exception as error:  # a failed run is a row, and the sweep goes on
        reply["error"] = describe_error(error)
        reply["figures"] = {"wall_s": time.perf_counter() - started}
        return reply
    reply["status"], reply["figures"] = "ok", figures_of(result.summary)
    return reply


def task_of(run: Run) -> dict[str, Any]:
    assert run.spec is not None
    base_dir = run.spec.base_dir
    return {"spec": run.spec.to_dict(), "flowswarm": __version__,
            "base_dir": None if base_dir is None else str(Path(base_dir).resolve())}


# -- executors -----------------------------------------------------------------------------


def dask_distributed():
    try:
        import distributed
    except ImportError:
        raise ValueError(
            "--executor dask needs dask.distributed, an optional extra: "
            "pip install -e '.[cluster]' (or pip install 'dask[distributed]')") from None
    return distributed


@contextmanager
def _shut_down_on_error(executor: Executor, cancel) -> Iterator[Executor]:
    try:
        yield executor
    except BaseException:
        cancel()
        raise
    executor.shutdown(wait=True)


@contextmanager
def open_executor(kind: str = "local", scheduler: str | None = None,
                  workers: int | None = None) -> Iterator[Executor]:
    """A ``concurrent.futures.Executor`` for the runs, shut down on leaving.

    ``local``: a process pool of ``workers`` (default: the CPU count) processes,
    each pinned to one BLAS thread. ``dask``: the cluster whose scheduler is at
    ``scheduler``, or without one a ``LocalCluster`` of ``workers`` (default 2)
    single-threaded worker processes on 127.0.0.1 (no dashboard), pinned alike.

    Raises
    ------
    ValueError
        dask.distributed is not installed, or no scheduler (with a worker) answered
        at ``scheduler`` within :data:`CONNECT_TIMEOUT` seconds.
    """
    if kind == "local":
        pool = ProcessPoolExecutor(max_workers=workers or os.cpu_count() or 1,
                                   initializer=pin_blas_threads)
        with _shut_down_on_error(pool, lambda: pool.shutdown(wait=True, cancel_futures=True)):
            yield pool
        return
    if kind != "dask":
        raise ValueError(f"--executor must be local or dask, got {kind!r}")
    distributed = dask_distributed()
    cluster = client = None
    try:
        if scheduler is None:
            try:
                cluster = distributed.LocalCluster(
                    n_workers=workers or 2, threads_per_worker=1, processes=True,
                    host="127.0.0.1", dashboard_address=None, env=dict(BLAS_ENV),
                    silence_logs=logging.ERROR)
            except Exception as error:
                raise ValueError(f"the local Dask cluster did not start: "
                                 f"{describe_error(error)}") from None
        try:
            client = distributed.Client(cluster if cluster is not None else scheduler,
                                        timeout=CONNECT_TIMEOUT)
        except Exception as error:
            if cluster is not None:
                raise ValueError(f"cannot reach the local Dask cluster: "
                                 f"{describe_error(error)}") from None
            raise ValueError(
                f"--scheduler {scheduler}: no Dask scheduler answered within "
                f"{CONNECT_TIMEOUT:g} s ({type(error).__name__}: {error}); start one with "
                "`dask scheduler`, or leave --scheduler out for a local cluster") from None
        try:
            client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
        except (TimeoutError, OSError):
            raise ValueError(f"the Dask scheduler at {scheduler} has no workers after "
                             f"{CONNECT_TIMEOUT:g} s: start some with `dask worker "
                             f"{scheduler}`") from None
        executor = client.get_executor(pure=False)
        with _shut_down_on_error(executor, lambda: executor.shutdown(wait=False)):
            yield executor
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


