"""The helper-process handle (``service.child_process``): answers reach the parent whole, by a thread of
their own, so the service's worker never waits on a child still writing one."""

import time
from pathlib import Path

import pytest

from eyesync.service.child_process import ChildProcess


@pytest.fixture
def slow_child(monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parent))
    child = ChildProcess("slow_answer_child", name="slow")
    yield child
    child.close(("stop",), timeout=5.0)


def test_a_large_answer_written_slowly_is_seen_only_when_whole_and_polls_do_not_block(slow_child):
    n = 1 << 20  # 1 MiB: more than a socket pair holds
    slow_child.send(("answer", n, 8, 0.05))  # ~0.4 s to write
    seen_partial = False
    slowest_poll = 0.0
    t_end = time.monotonic() + 10.0
    while time.monotonic() < t_end:
        t0 = time.perf_counter()
        ready = slow_child.poll(0)
        slowest_poll = max(slowest_poll, time.perf_counter() - t0)
        if ready:
            break
        seen_partial = True
        time.sleep(0.005)
    assert seen_partial, "the answer was there at once: the test did not exercise a slow writer"
    t0 = time.perf_counter()
    got = slow_child.recv()
    assert time.perf_counter() - t0 < 0.05  # whole already: recv only unpickles
    assert got == bytes(range(256)) * (n // 256)
    assert slowest_poll < 0.02, slowest_poll  # poll(0) never waited for the writer
    assert not slow_child.poll(0)


def test_answers_keep_their_order_and_poll_waits_up_to_its_timeout(slow_child):
    for n in (256, 512, 1024):
        slow_child.send(("answer", n, 1, 0.0))
    assert slow_child.poll(5.0)
    assert [len(slow_child.recv()) for _ in range(3)] == [256, 512, 1024]
    t0 = time.perf_counter()
    assert not slow_child.poll(0.1)
    assert time.perf_counter() - t0 >= 0.09


def test_a_child_that_ends_reads_as_the_end_of_the_pair_every_time(slow_child):
    slow_child.send(("stop",))
    assert slow_child.poll(5.0)  # the end is there to read
    for _ in range(2):
        with pytest.raises(EOFError):
            slow_child.recv()
    assert slow_child.poll(0)
