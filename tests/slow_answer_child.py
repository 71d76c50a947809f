"""A child for tests/test_child_process.py: answers each ("answer", n, pieces, pause_s) with ``n`` bytes,
written in ``pieces`` parts ``pause_s`` apart (the wire format of ``multiprocessing.connection``: a 4-byte
big-endian length, then the pickle), as a slow, niced batch solver writes a large answer."""

import os
import pickle
import struct
import sys
import time
from multiprocessing.connection import Connection

conn = Connection(int(sys.argv[1]))
while True:
    try:
        kind, *args = conn.recv()
    except EOFError:
        break
    if kind == "stop":
        break
    n, pieces, pause = args
    blob = pickle.dumps(bytes(range(256)) * (n // 256))
    data = struct.pack("!i", len(blob)) + blob
    step = -(-len(data) // pieces)
    for k in range(0, len(data), step):
        os.write(conn.fileno(), data[k:k + step])
        time.sleep(pause)
