"""Where work runs: in this process, on an embedded Dask `LocalCluster`, or on a running Dask cluster.

All scheduling of koopman-uq goes through this module (no other module forks a pool)::

    with engine.session(workers=2) as eng:           # or scheduler="tcp://10.0.0.5:8786"
        fits = [eng.submit(fit, spec, seed) for ...]  # a task handle may be an argument of another task
        certs = [eng.submit(certify, f) for f in fits]
        for handle in eng.as_completed(certs): ...
        radii = eng.map(radius, trajectories)         # ordered results, as a list

``workers=1`` runs every task here, in submission order, with no cluster; ``workers=N > 1`` starts a
`LocalCluster` of N single-threaded worker processes on 127.0.0.1; ``scheduler=ADDRESS`` connects to an
existing scheduler. Every task runs with ``threads`` BLAS/OpenMP/torch threads (default 1): the tasks of
koopman-uq are small matrix products, which two threads speed up little while an oversubscribed core
slows them many times (a prediction-trained fit took 7x longer beside one busy process with 2 torch
threads; issue 13). Results do not depend on the engine: every task is a pure function of its
arguments, run with the same thread count everywhere (float reductions in another thread count could
round differently).

`current()` returns the innermost open session of this process (in-process when there is none, and
inside a task on a worker), so that a library function such as `evaluate_tubes` can fan out over
trajectories without knowing where it runs.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import contextvars
import logging
import os
import re
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

from koopman_uq.exceptions import ConfigError

logger = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 5.0
_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
               "NUMEXPR_NUM_THREADS")
_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx)://[^\s/:]+(:\d+)?$")


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` where unknown)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _started_with() -> int | None:
    """The threads the process was started with (``OMP_NUM_THREADS`` and the like; a Dask worker's
    nanny sets them), None where none is set."""
    counts = [int(v) for v in (os.environ.get(k, "") for k in _THREAD_ENV) if v.strip().isdigit()]
    return min(counts) if counts else None


_STARTED_WITH = _started_with()  # read at import: `limited_threads` sets these variables in its body
_TASK_THREADS: contextvars.ContextVar[int | None] = contextvars.ContextVar("koopman_uq_task_threads",
                                                                          default=None)


def caller_threads() -> int:
    """The threads the caller lets work in this process run on at once: those of the innermost
    `limited_threads` (e.g. a sweep's task: 1), else those the process was started with
    (``OMP_NUM_THREADS=1``: 1), at most the cores available. A limit set for BLAS's own sake
    (``blas_only``) does not count."""
    budget = _TASK_THREADS.get()
    if budget is None:
        budget = _STARTED_WITH or available_cores()
    return max(1, min(int(budget), available_cores()))


def map_threads(fn: Callable, items, threads: int) -> list:
    """``[fn(item) for item in items]``, in order, on up to ``threads`` threads (``fn``'s numpy work
    releases the GIL; 1: in this thread)."""
    if int(threads) <= 1:
        return [fn(item) for item in items]
    with concurrent.futures.ThreadPoolExecutor(int(threads)) as pool:
        return list(pool.map(fn, items))


@contextlib.contextmanager
def limited_threads(threads: int = 1, blas_only: bool = False):
    """Run the body with at most ``threads`` BLAS, OpenMP and torch threads (restored afterwards),
    and with ``threads`` as `caller_threads` (unless ``blas_only``: a limit against BLAS's barriers on
    small matrices, where work split across the caller's threads still gains).

    The environment variables cover libraries first imported inside the body (torch reads
    ``OMP_NUM_THREADS`` when it starts); threadpoolctl and ``torch.set_num_threads`` cover those
    already loaded.
    """
    threads = int(threads)
    token = None if blas_only else _TASK_THREADS.set(min(threads, caller_threads()))
    old_env = {k: os.environ.get(k) for k in _THREAD_ENV}
    os.environ.update({k: str(threads) for k in _THREAD_ENV})
    torch = sys.modules.get("torch")
    old_torch = torch.get_num_threads() if torch is not None else None
    if torch is not None:
        torch.set_num_threads(threads)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # numpy then keeps its own setting (the env vars cover a fresh process)
        limiter = contextlib.nullcontext()
    else:
        limiter = threadpool_limits(limits=threads)
    try:
        with limiter:
            yield
    finally:
        if token is not None:
            _TASK_THREADS.reset(token)
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        torch = sys.modules.get("torch")
        if torch is not None:
            # torch imported inside the body keeps the limit: the process runs tasks only
            torch.set_num_threads(old_torch if old_torch is not None else threads)


# Below this matrix width one thread per task: the products of koopman-uq's networks and lifts (widths
# 20-102 in the paper) gain little from a second thread, while a thread that shares its core with
# another busy process stalls the others at every barrier (issue 13: 2 torch threads beside one busy
# process, n1 = 100 fit 1006 s instead of 139 s)
SMALL_WIDTH = 256


def threads_for(width: int, available: int | None = None) -> int:
    """BLAS/torch threads for work on matrices about ``width`` wide: 1 below `SMALL_WIDTH`, else
    ``available`` (default: the cores available)."""
    if int(width) < SMALL_WIDTH:
        return 1
    return max(1, int(available) if available is not None else available_cores())


def _run_task(fn: Callable, threads: int, args: tuple, kwargs: dict) -> Any:
    with limited_threads(threads):
        return fn(*args, **kwargs)


class _Lazy:
    """The handle of an in-process task: run on the first `result` (then its arguments are let go,
    so that a large upstream value lives only as long as some handle needs it)."""

    __slots__ = ("_call", "_value", "_error", "_done")

    def __init__(self, fn: Callable, threads: int, args: tuple, kwargs: dict) -> None:
        self._call = (fn, threads, args, kwargs)
        self._value = self._error = None
        self._done = False

    def result(self) -> Any:
        if not self._done:
            fn, threads, args, kwargs = self._call
            self._call = None
            try:
                self._value = _run_task(fn, threads, _resolve(args), _resolve(kwargs))
            except Exception as exc:  # noqa: BLE001 - raised again below, and on every later call
                self._error = exc
            self._done = True
        if self._error is not None:
            raise self._error
        return self._value


def _resolve(obj: Any) -> Any:
    """Arguments of an in-process task: handles replaced by their values (also inside lists, tuples
    and dicts, as Dask does for its futures)."""
    if isinstance(obj, _Lazy):
        return obj.result()
    if isinstance(obj, list | tuple):
        return type(obj)(_resolve(v) for v in obj)
    if isinstance(obj, dict):
        return {k: _resolve(v) for k, v in obj.items()}
    return obj


class Engine:
    """Submits tasks in-process (``client=None``) or to a Dask distributed client.

    Use `session` to make one. ``workers``: the number of tasks that can run at once; ``threads``:
    BLAS/torch threads of every task; ``address``: the scheduler (None in-process).
    """

    def __init__(self, client=None, workers: int = 1, threads: int = 1, address: str | None = None) -> None:
        self.client = client
        self.workers = int(workers)
        self.threads = int(threads)
        self.address = address

    @property
    def distributed(self) -> bool:
        return self.client is not None

    def describe(self) -> dict:
        """For manifests: where the tasks ran."""
        return {"kind": "dask" if self.distributed else "in-process", "workers": self.workers,
                "threads_per_task": self.threads, "scheduler": self.address}

    def submit(self, fn: Callable, *args, key: str | None = None, priority: int = 0, **kwargs):
        """Run ``fn(*args, **kwargs)`` as a task; handles among the arguments are waited for and
        replaced by their values. Returns a handle (`result`, `as_completed`, `gather`).

        key : a readable name (Dask's dashboard and logs); priority : among the tasks ready to run,
        higher first (Dask; in-process tasks run when their result is first needed, in that order).
        """
        if self.client is None:
            return _Lazy(fn, self.threads, args, kwargs)
        opts: dict[str, Any] = {"pure": False, "priority": int(priority)}
        if key is not None:
            opts["key"] = _unique_key(key)
        return self.client.submit(_run_task, fn, self.threads, args, kwargs, **opts)

    def scatter(self, value: Any):
        """A handle of ``value`` held by the workers (send a large argument once, not once per task)."""
        if self.client is None:
            return value
        return self.client.scatter(value, broadcast=True, hash=False)

    def gather(self, handles: Sequence) -> list:
        """The values of ``handles``, in order (the first failing task's exception is raised)."""
        if self.client is None:
            return [h.result() for h in handles]
        return self.client.gather(list(handles))

    def as_completed(self, handles: Iterable) -> Iterator:
        """The handles as their tasks finish (in-process: in submission order, each run as it is
        reached; a deque is consumed, so that the caller holds no handle it has seen)."""
        if self.client is None:
            queue = handles if hasattr(handles, "popleft") else deque(handles)
            while queue:
                yield queue.popleft()
            return
        from distributed import as_completed

        pending = as_completed(list(handles), loop=self.client.loop)
        if hasattr(handles, "clear"):
            handles.clear()
        yield from pending

    def map(self, fn: Callable, items: Iterable, *args, **kwargs) -> list:
        """``[fn(item, *args, **kwargs) for item in items]``, as tasks on the engine's workers."""
        items = list(items)
        return self.gather([self.submit(fn, item, *args, **kwargs) for item in items])


_KEYS = iter(range(1 << 62))


def _unique_key(key: str) -> str:
    # Dask keys identify results: a task submitted twice under one key would get the first's result
    return f"{key}-{os.getpid()}-{next(_KEYS)}"


def _check_workers(workers: int | None, threads: int) -> int:
    cores = available_cores()
    if threads is None or int(threads) < 1:
        raise ConfigError(f"threads per task must be >= 1, got {threads!r}; use 1 (the default)")
    if workers is None:
        return max(1, cores // int(threads))
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"--workers must be a whole number >= 1, got {workers!r}; use 1 to run in this "
                          f"process or up to {cores} (the cores available)")
    if workers * int(threads) > cores:
        # never oversubscribe: contending threads burn CPU without progress (issue 13)
        raise ConfigError(f"--workers {workers} x {threads} thread(s) per task exceeds the {cores} cores "
                          f"available; use --workers {max(1, cores // int(threads))} or fewer")
    return workers


@contextlib.contextmanager
def session(workers: int | None = None, scheduler: str | None = None, threads: int = 1,
            connect_timeout: float = CONNECT_TIMEOUT_S) -> Iterator[Engine]:
    """An `Engine` for the body of the ``with`` block; the cluster it started is closed afterwards.

    workers : tasks at once: None = the cores available (``os.sched_getaffinity``), 1 = in this process
        (no cluster), N = an embedded `LocalCluster` of N single-threaded worker processes.
    scheduler : ``tcp://HOST:PORT`` of a running Dask scheduler (``workers`` must then be None); raises
        ConfigError naming the address if none answers within ``connect_timeout`` seconds.
    threads : BLAS/OpenMP/torch threads of every task.
    """
    if scheduler is not None:
        if workers is not None:
            raise ConfigError(f"--workers {workers} and --scheduler {scheduler} exclude each other: the "
                              "cluster at the address has its own workers; give one of them")
        with _connect(scheduler, threads, connect_timeout) as eng:
            yield eng
        return
    n = _check_workers(workers, threads)
    if n == 1:
        with _registered(Engine(None, workers=1, threads=threads)) as eng:
            yield eng
        return
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", memory_limit=0, silence_logs=logging.ERROR,
                           env={k: str(threads) for k in _THREAD_ENV})
    try:
        with Client(cluster, set_as_default=False) as client, \
                _registered(Engine(client, workers=n, threads=threads, address=None)) as eng:
            yield eng
    finally:
        cluster.close()


@contextlib.contextmanager
def _registered(eng: Engine) -> Iterator[Engine]:
    _ACTIVE.append(eng)
    try:
        yield eng
    finally:
        _ACTIVE.remove(eng)


@contextlib.contextmanager
def _connect(address: str, threads: int, timeout: float) -> Iterator[Engine]:
    if not isinstance(address, str) or not _ADDRESS.match(address.strip()):
        raise ConfigError(f"--scheduler {address!r} is not a scheduler address; give tcp://HOST:PORT "
                          "(e.g. tcp://127.0.0.1:8786)")
    from distributed import Client

    address = address.strip()
    try:
        client = Client(address, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"--scheduler {address}: no Dask scheduler answered within {timeout:g} s "
                          f"({type(exc).__name__}); start one (`dask scheduler`) or check the address") \
            from None
    try:
        n = sum(w.get("nthreads", 1) for w in client.scheduler_info().get("workers", {}).values())
        if n == 0:
            client.wait_for_workers(1, timeout=timeout * 6)
            n = sum(w.get("nthreads", 1) for w in client.scheduler_info().get("workers", {}).values())
        with _registered(Engine(client, workers=max(1, n), threads=threads, address=address)) as eng:
            yield eng
    except TimeoutError:
        raise ConfigError(f"--scheduler {address}: the scheduler has no workers; start some "
                          f"(`dask worker {address} --nthreads 1`)") from None
    finally:
        client.close()


_ACTIVE: list[Engine] = []  # the sessions open in this process, innermost last


def current(threads: int = 1) -> contextlib.AbstractContextManager[Engine]:
    """An engine for fanning out: the innermost open `session` of this process, else in-process.

    Inside a task on a Dask worker it is in-process: a task that waited there for tasks of its own
    would leave its worker slot (Dask's ``secede``) and the worker would start another task beside
    it, more busy threads than cores (measured: three fits at once on two workers). Use as
    ``with engine.current() as eng: eng.map(...)``.
    """
    try:
        from distributed import get_worker

        get_worker()
        in_worker = True
    except (ImportError, ValueError):
        in_worker = False
    if not in_worker and _ACTIVE:
        return contextlib.nullcontext(_ACTIVE[-1])
    return contextlib.nullcontext(Engine(None, workers=1, threads=threads))


def chunks(n: int, parts: int) -> list[range]:
    """``range(n)`` cut into at most ``parts`` contiguous, nearly equal pieces (none empty)."""
    parts = max(1, min(int(parts), int(n)))
    bounds = [round(i * n / parts) for i in range(parts + 1)]
    return [range(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


__all__ = ["Engine", "available_cores", "chunks", "current", "limited_threads", "session", "threads_for",
           "CONNECT_TIMEOUT_S", "SMALL_WIDTH"]
