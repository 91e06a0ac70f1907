"""`koopman_uq.engine`: in-process and LocalCluster sessions give the same results, dependencies are
waited for, a task's exception reaches the caller, bad options and an unreachable scheduler are
one-line errors, and a tube evaluation fanned out over workers equals the serial one."""

import socket
import time

import numpy as np
import pytest

from koopman_uq import engine
from koopman_uq.exceptions import ConfigError


def _square(x):
    return x * x


def _add(a, b):
    return a + b


def _fail(x):
    raise ValueError(f"bad item {x}")


def _threads():
    import threadpoolctl

    return [p["num_threads"] for p in threadpoolctl.threadpool_info()]


def test_in_process_session_runs_tasks_with_dependencies():
    with engine.session(workers=1) as eng:
        assert not eng.distributed and eng.describe()["kind"] == "in-process"
        a = eng.submit(_square, 3)
        b = eng.submit(_add, a, [a, 1][0])  # a handle as an argument is replaced by its value
        assert eng.gather([a, b]) == [9, 18]
        assert eng.map(_square, range(5)) == [0, 1, 4, 9, 16]
        bad = eng.submit(_fail, 7)
        with pytest.raises(ValueError, match="bad item 7"):
            bad.result()


def test_tasks_run_with_one_blas_thread():
    with engine.session(workers=1) as eng:
        assert all(n == 1 for n in eng.submit(_threads).result())


def test_local_cluster_gives_the_serial_results():
    items = list(range(12))
    with engine.session(workers=1) as eng:
        serial = eng.map(_square, items)
    with engine.session(workers=2) as eng:
        assert eng.distributed and eng.workers == 2
        assert eng.map(_square, items) == serial
        handles = [eng.submit(_add, eng.submit(_square, i), 1) for i in items]
        assert sorted(h.result() for h in eng.as_completed(handles)) == sorted(s + 1 for s in serial)
        assert all(n == 1 for n in eng.submit(_threads).result())
        with pytest.raises(ValueError, match="bad item 3"):
            eng.submit(_fail, 3).result()


@pytest.mark.parametrize("workers", [0, -2, 1.5, "two"])
def test_bad_worker_counts_are_config_errors(workers):
    with pytest.raises(ConfigError, match="--workers"):
        with engine.session(workers=workers):
            pass


def test_more_workers_than_cores_is_refused():
    n = engine.available_cores() + 1
    with pytest.raises(ConfigError, match=f"--workers {n} .* exceeds the {n - 1} cores"):
        with engine.session(workers=n):
            pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_is_a_one_line_error_naming_the_address():
    address = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as info:
        with engine.session(scheduler=address, connect_timeout=1.0):
            pass
    assert time.perf_counter() - t0 < 30
    msg = str(info.value)
    assert address in msg and "\n" not in msg


@pytest.mark.parametrize("address", ["127.0.0.1:8786", "http://x:1", "tcp://"])
def test_malformed_scheduler_address(address):
    with pytest.raises(ConfigError, match="tcp://HOST:PORT"):
        with engine.session(scheduler=address):
            pass


def test_workers_and_scheduler_exclude_each_other():
    with pytest.raises(ConfigError, match="exclude each other"):
        with engine.session(workers=2, scheduler="tcp://127.0.0.1:1"):
            pass


def test_chunks_cover_the_range_in_order():
    for n in (1, 5, 12):
        for parts in (1, 2, 5, 20):
            c = engine.chunks(n, parts)
            assert [i for r in c for i in r] == list(range(n)) and len(c) <= parts
            assert max(len(r) for r in c) - min(len(r) for r in c) <= 1


def _reach_evaluation(workers):
    from koopman_uq.evaluation import evaluate_tubes, heldout_trajectories
    from koopman_uq.models import model_class
    from koopman_uq.systems.datasets import paper_dataset
    from koopman_uq.tubes import reach
    from koopman_uq.tubes.reach import ReachTube

    data = paper_dataset(seed=0, n_trajectories=60, n_steps=100)
    train, val, _ = data.split((0.7, 0.2, 0.1), seed=0)
    model = model_class("edmd")(n_centers=10, random_state=0).fit(train, val)
    cal = heldout_trajectories(n_trajectories=30, n_steps=100, seed=1)
    tube = ReachTube(cell_size=0.5, pool_points=200, validate_points=0).fit(model, train, cal)
    held = heldout_trajectories(n_trajectories=5, n_steps=60, seed=2)
    reach._CACHE.clear()
    with engine.session(workers=workers):
        # evaluate_tubes finds the open session itself and sends chunks of trajectories to its workers
        table = evaluate_tubes(model, {"reach": tube}, held, times=(0.2,))
    return table, len(reach._CACHE)


def _fan_out(n):
    with engine.current() as eng:
        return eng.distributed, eng.workers, eng.map(_square, range(n))


def test_current_engine_is_the_open_session_and_in_process_inside_tasks():
    assert _fan_out(3) == (False, 1, [0, 1, 4])  # no session
    with engine.session(workers=2) as eng:
        assert _fan_out(3) == (True, 2, [0, 1, 4])  # the caller's session
        # a task never waits for tasks of its own (its worker would start another beside it)
        assert eng.submit(_fan_out, 3).result() == (False, 1, [0, 1, 4])
    assert _fan_out(3) == (False, 1, [0, 1, 4])


def test_reach_evaluation_on_two_workers_equals_the_serial_one():
    serial, cached_here = _reach_evaluation(1)
    parallel, cached_parallel = _reach_evaluation(2)
    assert cached_here == 5 and cached_parallel == 0  # the workers propagated the reach sets
    serial, parallel = serial.to_dict(), parallel.to_dict()
    for row_s, row_p in zip(serial["rows"], parallel["rows"], strict=True):
        row_s.pop("time_s"), row_p.pop("time_s")
        assert row_s == row_p
    assert np.isfinite(serial["rows"][0]["coverage_min"])


def test_caller_threads_follow_task_limits_but_not_blas_only_ones():
    outside = engine.caller_threads()
    assert 1 <= outside <= engine.available_cores()
    with engine.limited_threads(1, blas_only=True):  # against BLAS's barriers: the budget stays
        assert engine.caller_threads() == outside and all(n == 1 for n in _threads())
        with engine.limited_threads(1):  # a task's: one
            assert engine.caller_threads() == 1
            with engine.limited_threads(8):  # never more than the enclosing task allows
                assert engine.caller_threads() == 1
        assert engine.caller_threads() == outside
    with engine.session(workers=1) as eng:  # a sweep's task runs on its threads
        assert eng.submit(engine.caller_threads).result() == 1


def test_map_threads_keeps_the_order_and_raises_the_items_error():
    for threads in (1, 3):
        assert engine.map_threads(_square, range(20), threads) == [i * i for i in range(20)]
        with pytest.raises(ValueError, match="bad item"):
            engine.map_threads(_fail, range(3), threads)


def test_the_threads_a_process_was_started_with(monkeypatch):
    for k in engine._THREAD_ENV:
        monkeypatch.delenv(k, raising=False)
    assert engine._started_with() is None  # then every core available
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # a Dask worker's nanny sets these
    assert engine._started_with() == 1
