"""The host pool of a vectorized batch (:mod:`difflight._pool`) and the BLAS limit that its
threads share (:func:`difflight._metrics.single_threaded_blas`)."""

import threading
import time

import pytest

from difflight._metrics import _blas_controller, single_threaded_blas
from difflight._pool import host_map, host_workers


def test_host_map_keeps_order_runs_the_first_alone_and_the_rest_in_threads(monkeypatch):
    monkeypatch.setenv("DIFFLIGHT_HOST_THREADS", "3")
    seen, running, peak = [], [0], [0]
    lock = threading.Lock()

    def fn(x):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
            seen.append((x, threading.current_thread().name))
        time.sleep(0.05)
        with lock:
            running[0] -= 1
        return x * x

    assert host_map(fn, range(7)) == [x * x for x in range(7)]
    assert seen[0] == (0, threading.current_thread().name)  # alone, before the others
    assert all(name.startswith("difflight-host") for _, name in seen[1:])
    assert peak[0] == 3  # three threads at once after the first
    assert host_map(fn, []) == []


def test_host_map_raises_the_first_error_in_order(monkeypatch):
    monkeypatch.setenv("DIFFLIGHT_HOST_THREADS", "4")

    def fn(x):
        if x in (2, 4):
            raise ValueError(f"bad {x}")
        return x

    with pytest.raises(ValueError, match="bad 2"):
        host_map(fn, range(6))


def test_host_workers(monkeypatch):
    monkeypatch.setenv("DIFFLIGHT_HOST_THREADS", "1")
    assert host_workers(100) == 1
    monkeypatch.setenv("DIFFLIGHT_HOST_THREADS", "8")
    assert host_workers(5) == 5 and host_workers(0) == 1
    monkeypatch.setenv("DIFFLIGHT_HOST_THREADS", "many")
    with pytest.raises(ValueError, match="DIFFLIGHT_HOST_THREADS must be a whole number"):
        host_workers(4)


def test_blas_limit_open_in_several_threads_is_restored_by_the_last_one():
    blas = [i for i in _blas_controller().info() if i["user_api"] == "blas"]
    if not blas:
        pytest.skip("no BLAS library loaded")
    before = [i["num_threads"] for i in blas]

    def threads_now():
        return [i["num_threads"] for i in _blas_controller().info()
                if i["user_api"] == "blas"]

    def work(delay):
        with single_threaded_blas():
            time.sleep(delay)  # the contexts overlap, ending in another order than begun

    # (what a thread other than the one that set the limit reads depends on the OpenBLAS
    # build: after a BLAS call from a pool thread, its limit became per thread here)
    ts = [threading.Thread(target=work, args=(d,)) for d in (0.15, 0.05, 0.1)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert threads_now() == before  # restored once, by the last to end
    with single_threaded_blas(), single_threaded_blas():  # nested
        assert threads_now() == [1] * len(before)
    assert threads_now() == before
