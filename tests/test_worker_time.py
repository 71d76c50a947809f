"""The worker's time by phase (status "worker"): what the service's latency tail is made of."""

import os
import subprocess
import sys
import threading
import time

import pytest

from eyesync.service.scheduling import ZENOH_THREAD, ZenohThreads, worker_scheduling
from eyesync.service.server import EyesyncService, ServiceConfig, WorkerTime
from eyesync.service.zenoh_io import ZenohOptions, free_port


def test_long_passes_are_counted_by_threshold_and_by_the_phase_that_took_most():
    w = WorkerTime()
    w.add(0.009, 0.001, 0.0005, 0, 0, 0, 0, 0)  # 1.5 ms (and 9 ms asleep, waiting for data): not long
    w.add(0, 0.001, 0.006, 0, 0.001, 0, 0, 0)  # 8 ms, fold most
    w.add(0, 0.002, 0.001, 0, 0.019, 0, 0, 0)  # 22 ms, publish most
    d = w.as_dict()
    assert d["passes"] == 3
    assert d["passes_over_ms"] == {"5": 2, "10": 1, "20": 1}
    assert d["passes_over_5_ms_by_phase"] == {"fold": 1, "publish": 1}
    assert abs(d["busy_s"]["fold"] - 0.0075) < 1e-12 and abs(d["busy_s"]["publish"] - 0.020) < 1e-12


def test_a_running_service_reports_its_worker_passes_and_its_batch_solver_ready(tmp_path):
    cfg = ServiceConfig(robot="wt", zenoh=ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"]), log_dir=tmp_path)
    t0 = time.monotonic()  # before the start: the worker's time counts from its thread's start
    with EyesyncService(cfg) as service:
        time.sleep(0.5)
        first = service.status()["worker"]
        time.sleep(0.3)
        w = service.status()["worker"]
        wall = time.monotonic() - t0
        deadline = time.monotonic() + 30
        while not (service.status()["batch_solver_ready"] and service.status()["kernels_loaded"]) \
                and time.monotonic() < deadline:
            time.sleep(0.05)  # its imports and compiled kernels (~1.6 s), and the service's own
        ready = service.status()["batch_solver_ready"] and service.status()["kernels_loaded"]
        scheduling = service.status()["worker_scheduling"]
        zenoh_scheduling = service.status()["zenoh_scheduling"]
    assert scheduling == "SCHED_FIFO 10" or scheduling.startswith("normal (SCHED_FIFO 10 refused")  # the default
    # Zenoh's threads one step below the worker (a peer listening has its acceptor and network threads)
    assert zenoh_scheduling.startswith("SCHED_FIFO 9 (") and "none found" not in zenoh_scheduling \
        or zenoh_scheduling.startswith("normal (SCHED_FIFO 9 refused")
    assert w["passes"] > first["passes"] > 0  # the loop runs (it sleeps on its queue 1 ms at a time)
    assert 0 < sum(w["busy_s"].values()) <= wall
    assert set(w["busy_s"]) == set(WorkerTime.PHASES)
    assert ready  # its first word came (status.batch_solver_ready), and the kernels here are loaded


def _in_a_thread(priority: int) -> tuple:
    """``worker_scheduling(priority)`` in a new thread: what it says, the thread's policy after it, and (when it
    took) the policy of a process that thread starts."""
    got = []

    def run():
        said = worker_scheduling(priority)
        got.append((said, os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK))
        if said.startswith("SCHED_FIFO"):  # what this thread starts runs under the normal scheduler
            got.append(subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                                      capture_output=True, text=True, check=True).stdout.strip())

    t = threading.Thread(target=run)
    t.start()
    t.join()
    return got[0] if len(got) == 1 else (*got[0], got[1])


def test_the_worker_scheduling_is_what_it_says():
    assert _in_a_thread(0) == ("normal", os.SCHED_OTHER)
    got = _in_a_thread(10)
    if got[0].startswith("normal (SCHED_FIFO 10 refused"):
        assert got[1] == os.SCHED_OTHER
        pytest.skip(f"this user may not use SCHED_FIFO: {got[0]}")
    assert got == ("SCHED_FIFO 10", os.SCHED_FIFO, str(os.SCHED_OTHER))
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the thread's own, not the process's
    said, policy = _in_a_thread(150)  # out of range: refused, never raised
    assert said.startswith("normal (SCHED_FIFO 150 refused") and policy == os.SCHED_OTHER


def _zenoh_tids() -> dict[int, str]:
    tasks = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            name = open(f"/proc/self/task/{tid}/comm").read().strip()
        except OSError:
            continue
        if ZENOH_THREAD.fullmatch(name):
            tasks[int(tid)] = name
    return tasks


def test_zenohs_threads_of_this_process_are_put_under_sched_fifo_and_new_ones_found_by_the_next_sweep():
    import zenoh

    from eyesync.service.zenoh_io import open_session

    assert ZenohThreads(0).sweep() == 0 and ZenohThreads(0).describe() == "normal"
    port = free_port()
    with open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"])) as a:
        threads = ZenohThreads(9)
        first = threads.sweep()
        if threads.refused is not None:
            pytest.skip(f"this user may not use SCHED_FIFO: {threads.refused}")
        threads.sweep()  # any started meanwhile
        zenoh_tids = _zenoh_tids()
        assert first > 0 and len(threads.raised) == len(zenoh_tids)  # every Zenoh thread there, and nothing else
        try:
            for tid in zenoh_tids:
                assert os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
                assert os.sched_getparam(tid).sched_priority == 9
            assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this (Python) thread untouched
            assert threads.sweep() == 0 or len(_zenoh_tids()) > len(zenoh_tids)  # seen: not raised twice
            # a link to a second session starts the receive/transmit threads: the next sweep takes them
            cfg = zenoh.Config()
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
            b = zenoh.open(cfg)
            try:
                got = []
                a.declare_subscriber("zt/x", lambda s: got.append(1))
                deadline = time.monotonic() + 5
                while not got and time.monotonic() < deadline:
                    b.put("zt/x", b"1")
                    time.sleep(0.05)
                threads.sweep()
                now = _zenoh_tids()
                assert all(os.sched_getscheduler(t) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO for t in now)
                assert threads.describe().startswith("SCHED_FIFO 9 (")
                assert set(threads.raised) == set(now.values()) | set(zenoh_tids.values())
            finally:
                b.close()
        finally:  # the rest of the suite on the normal scheduler, as it started
            for tid in _zenoh_tids():
                try:
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                except OSError:
                    pass
