"""Compiled (numba) versions of the hot loops; the numpy functions they replace stay the reference.

Each kernel is a plain ``@njit(cache=True)`` function over arrays: the per-point and per-image loops
that cost hundreds of small numpy calls per frame (``factors.line_factor.line_residuals``,
``factors.exposure.smooth_joints``, the normal equations of ``service.line_system``, the moving-board
residual) run as one call. ``tests/test_kernels.py`` checks every kernel against its numpy reference
to 1e-10 on random inputs.

The compiled code is cached on disk (``cache=True``): in ``__pycache__`` beside these files when that
is writable, else in numba's user-wide cache (``NUMBA_CACHE_DIR`` or ``~/.cache/numba``), so a second
process loads it instead of compiling. Nothing here is imported by a module's import: the callers
import the kernels at their first call, so a process that never evaluates a line frame does not pay
for numba's import (~0.3 s).

A long-running process calls :func:`load_cached` at its start: loading the cached machine code of
every kernel took ~1 s of CPU at the first live frame (a 1.1 s update, latency p99 1.1 s at 1x),
and at 5x real time the first batch solve in the solver process took 4.3 s instead of 0.6.
"""

from __future__ import annotations

import importlib
import logging

import numpy as np

log = logging.getLogger(__name__)

MODULES = ("small", "dh", "exposure", "line", "normal", "board", "outliers", "fold", "frame_fold", "arrow")  # callees first


def load_cached() -> int:
    """Load every kernel signature already in numba's on-disk cache; returns how many were loaded.

    The signatures are those earlier processes compiled (numba's cache index): loading them needs no
    example inputs and compiles nothing. A kernel never compiled on this machine is left to its first
    call. The index is read through numba's cache object (not a public API: on any failure this
    loads nothing and says so in the log, and the kernels compile or load at first use as before).
    """
    loaded = 0
    try:
        from numba.core.registry import CPUDispatcher
    except ImportError:  # numba absent: the numpy references run
        return 0
    for name in MODULES:
        module = importlib.import_module(f"{__name__}.{name}")
        for disp in vars(module).values():
            if not isinstance(disp, CPUDispatcher) or disp.__module__ != module.__name__:
                continue
            try:
                cache, codegen = disp._cache, disp.targetctx.codegen()
                for key in cache._cache_file._load_index():
                    # this machine's code of this very source (else compile() would compile, not load)
                    if key == cache._index_key(key[0], codegen) and key[0] not in disp.overloads:
                        disp.compile(key[0])  # from the cache: the index says it is there
                        loaded += 1
            except Exception as err:  # noqa: BLE001 - an optimisation only: never stop a start for it
                log.info("numba cache of %s.%s not loaded ahead: %s", name, disp.__name__, err)
    return loaded


def writable(a, dtype=None):
    """``a`` as a C-contiguous, writable array of ``dtype`` (float64 by default; copied only when it is not one).

    numba compiles a read-only array (a parsed message's points, a frozen pose) or a Fortran-ordered one
    (``gtsam.Pose3.matrix()``) as another type: one more signature to compile and cache for every kernel it
    reaches. (~0.3 us when nothing is copied.)
    """
    want = F8 if dtype is None else dtype
    # (==, not is: an unpickled array's dtype, or one numba returns, is another instance of float64)
    if type(a) is np.ndarray and a.dtype == want and a.flags.carray:  # carray: C-contiguous, aligned, writeable
        return a
    return np.array(a, dtype=want, order="C")


F8, I8 = np.dtype(np.float64), np.dtype(np.int64)
