"""A helper process of the service: a fresh interpreter on ``python -m <module>`` over a socket pair.

Used for the batch solver (``service.relinearizer``) and the log writer (``service.log_process``).
A fresh interpreter, not multiprocessing's spawn, which imports the parent's ``__main__`` again and so
runs any unguarded script twice. The child gets its end of the pair as its first argument and exits
when the pair closes, so it ends with its parent even after a ``kill -9``. The parent sees the child
die (``alive``; a recv raises EOFError) and decides what to do (``service.server`` restarts it).

Sends go through a thread of their own: a child busy for a while (a batch solve: seconds) reads
nothing, the socket fills, and a send from the service's worker would block it; the worker must stay
free to read what the child answers (a blocked send on each side was a deadlock). Answers are read by a
thread of their own too: a batch answer is a few hundred kB, more than the socket holds, so a ``recv`` on
the worker waited until the child (niced, on a loaded machine) had written all of it (worker passes over
5 ms at 5x real time with a core busy); ``poll`` now sees an answer only once it is whole, and ``recv``
only unpickles it.
"""

from __future__ import annotations

import os
import pickle
import queue
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection

_STOP = object()
_NOTHING = object()


class _Closed:
    """What the reader thread leaves when the pair is closed or broken: every later ``recv`` raises ``error``."""

    def __init__(self, error: Exception):
        self.error = error


class ChildProcess:
    """``python -m module <fd> *args``; ``send`` objects (or pre-pickled bytes), ``poll``/``recv`` answers."""

    def __init__(self, module: str, args: list[str] = (), pass_fds: tuple[int, ...] = (), name: str = "child"):
        mine, theirs = socket.socketpair()
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        self._proc = subprocess.Popen([sys.executable, "-m", module, str(theirs.fileno()), *map(str, args)],
                                      pass_fds=(theirs.fileno(), *pass_fds), env=env)
        theirs.close()
        self._sock = mine
        self.conn = Connection(os.dup(mine.fileno()))
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._pending_lock = threading.Lock()
        self._pending = 0  # bytes queued and not yet written to the socket (pre-pickled items only)
        self._sender = threading.Thread(target=self._send_loop, name=f"eyesync-{name}-feed", daemon=True)
        self._sender.start()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()  # whole answers (bytes), then a _Closed
        self._next = _NOTHING  # the answer ``poll`` took from the inbox and ``recv`` has not returned yet
        self._reader = threading.Thread(target=self._recv_loop, name=f"eyesync-{name}-answers", daemon=True)
        self._reader.start()

    def _recv_loop(self) -> None:
        while True:
            try:
                data = self.conn.recv_bytes()
            except (EOFError, OSError) as err:
                self._inbox.put(_Closed(err if isinstance(err, EOFError) else EOFError(str(err))))
                return
            self._inbox.put(data)

    def _send_loop(self) -> None:
        while True:
            item = self._outbox.get()
            if item is _STOP:
                return
            try:
                if isinstance(item, bytes):
                    self.conn.send_bytes(item)
                    with self._pending_lock:
                        self._pending -= len(item)
                else:
                    self.conn.send(item)
            except OSError:
                return  # the child is gone; the parent sees it (alive, EOF) and drops this handle

    def send(self, item) -> None:
        """Queue ``item`` for the child: an object (pickled by the sender thread) or pickled ``bytes``."""
        if isinstance(item, bytes):
            with self._pending_lock:
                self._pending += len(item)
        self._outbox.put(item)

    @property
    def pending_bytes(self) -> int:
        """Bytes sent with ``send`` that still wait for the child to read them (it is busy, or stuck)."""
        return self._pending

    @property
    def alive(self) -> bool:
        """Whether the child still runs (a ``waitpid`` without waiting: cheap enough for 20 polls a second)."""
        return self._proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self._proc.returncode

    def poll(self, timeout: float | None = 0.0) -> bool:
        """Whether a whole answer (or the end of the pair) is there to ``recv``, waiting up to ``timeout`` s
        (``None``: until one is)."""
        if self._next is _NOTHING:
            try:
                self._next = (self._inbox.get(timeout=timeout) if timeout is None or timeout > 0
                              else self._inbox.get_nowait())
            except queue.Empty:
                return False
        return True

    def recv(self):
        """The next answer, unpickled (blocks until one is whole); ``EOFError`` once the pair is closed."""
        self.poll(None)
        item = self._next
        if isinstance(item, _Closed):  # kept: the pair stays closed
            raise item.error
        self._next = _NOTHING
        return pickle.loads(item)

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def close(self, last_message=None, timeout: float = 5.0) -> None:
        """Send ``last_message`` (if any), let the sender finish, close the pair, wait for the child."""
        if last_message is not None:
            self._outbox.put(last_message)
        self._outbox.put(_STOP)
        self._sender.join(timeout=timeout)
        try:
            self._sock.shutdown(socket.SHUT_RDWR)  # wakes the reader (closing a descriptor would not)
        except OSError:
            pass
        self._reader.join(timeout=timeout)
        self.conn.close()
        self._sock.close()
        try:
            self._proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
