"""The optional compiled inner loops: the cell-list search (``torchsph/csrc/cell_search.c``), the
kernel values and gradients of the pairs (``torchsph/csrc/kernels.c``), the pair sums of the
IISPH operator with the fused Jacobi sweep (``torchsph/csrc/pair_sums.c``) and the wall
constraint (``torchsph/csrc/walls.c``).

Plain C, no Python or torch headers: they compile into one library in about a second with the
system C compiler (``$CC``, else ``cc``) on first use, cached under ``$TORCHSPH_CACHE_DIR``
(default ``~/.cache/torchsph``) by a hash of their sources and flags, and called through
:mod:`ctypes`, which releases the GIL, so a pool of threads runs them in parallel. Where no compiler works, or
``TORCHSPH_NO_COMPILE=1`` is set, :func:`load` returns ``None``: the search and the kernels stay
pure torch and the operator sums stay sparse products.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shlex
import subprocess
import sys
import tempfile
import threading
from contextlib import contextmanager
from typing import Optional

_SOURCES = [os.path.join(os.path.dirname(__file__), "csrc", name)
            for name in ("cell_search.c", "pair_sums.c", "kernels.c", "walls.c")]
_FLAGS = ["-O3", "-fPIC", "-shared", "-std=c99", "-ffp-contract=off", "-fno-math-errno"]

_lock = threading.Lock()
_lib = None
_error: Optional[str] = None
_tried = False


class Grid(ctypes.Structure):
    """Mirror of ``grid_t`` in ``cell_search.c``."""

    _fields_ = [
        ("d", ctypes.c_int64),
        ("sub", ctypes.c_int64),
        ("cells_per_scene", ctypes.c_int64),
        ("perm", ctypes.c_void_p),
        ("skey", ctypes.c_void_p),
        ("coords", ctypes.c_void_p),
        ("ncell", ctypes.c_void_p),
        ("wrap", ctypes.c_void_p),
        ("cell_start", ctypes.c_void_p),
        ("cell_end", ctypes.c_void_p),
        ("rank", ctypes.c_void_p),
        ("n", ctypes.c_int64),
    ]


def cache_dir() -> str:
    root = os.environ.get("TORCHSPH_CACHE_DIR")
    if not root:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(base, "torchsph")
    return root


def _compile() -> str:
    source = b""
    for name in _SOURCES:
        with open(name, "rb") as f:
            source += f.read()
    cc = shlex.split(os.environ.get("CC", "cc"))
    tag = hashlib.sha256(source + " ".join(cc + _FLAGS).encode() + sys.platform.encode()).hexdigest()[:16]
    root = cache_dir()
    path = os.path.join(root, f"torchsph_native_{tag}.so")
    if os.path.exists(path):
        return path
    os.makedirs(root, exist_ok=True)
    # compile to a private name and rename: concurrent processes (torchrun ranks) never see a
    # half-written library, and whichever finishes last replaces an identical file
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=root)
    os.close(fd)
    try:
        proc = subprocess.run(cc + _FLAGS + _SOURCES + ["-o", tmp, "-lm"], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cc)} failed:\n{proc.stderr.strip()}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def disabled() -> bool:
    """Whether ``TORCHSPH_NO_COMPILE`` asks for pure torch (the search, the kernels and the operator sums)."""
    return os.environ.get("TORCHSPH_NO_COMPILE", "0") not in ("", "0")


# The one switch for the compiled loops (the search's "auto" choice, the kernel pass, the
# operator sums and the fused sweep, the wall constraint): None follows TORCHSPH_NO_COMPILE;
# False runs pure torch everywhere (the reference, tested equal to the loops up to rounding).
COMPILED: Optional[bool] = None


def use_compiled() -> bool:
    """Whether the compiled loops are wanted (:data:`COMPILED`); they run where :func:`load` builds them."""
    return (not disabled()) if COMPILED is None else bool(COMPILED)


@contextmanager
def compiled_loops(enabled: bool):
    """Run the enclosed code with the compiled loops on or off (:data:`COMPILED`), then restore."""
    global COMPILED
    saved, COMPILED = COMPILED, enabled
    try:
        yield
    finally:
        COMPILED = saved


def load():
    """The compiled library, or ``None`` where it cannot be built (see :func:`error`)."""
    global _lib, _error, _tried
    with _lock:
        if _tried:
            return _lib
        _tried = True
        if disabled():
            _error = "TORCHSPH_NO_COMPILE is set"
            return None
        try:
            lib = ctypes.CDLL(_compile())
            lib.tsph_grid_size.restype = ctypes.c_int64
            if lib.tsph_grid_size() != ctypes.sizeof(Grid):
                raise RuntimeError("grid_t layout differs between cell_search.c and torchsph/_native.py")
            p, i64 = ctypes.c_void_p, ctypes.c_int64
            for name, real in (("tsph_search_f32", ctypes.c_float), ("tsph_search_f64", ctypes.c_double)):
                fn = getattr(lib, name)
                fn.restype = i64
                fn.argtypes = [ctypes.POINTER(Grid), p, p, real, i64, i64, p, p, p, p, p, p, p]
            lib.tsph_free_hits.restype = None
            lib.tsph_free_hits.argtypes = [p, i64]
            args = {"accel": [p] * 6, "rate": [p] * 6, "diag": [p] * 9, "shift": [p] * 8,
                    "sweep": [p] * 11 + [ctypes.c_double, i64, p, p, p, p, p]}
            for kind, head in args.items():
                for real in ("f32", "f64"):
                    for d in (2, 3):
                        fn = getattr(lib, f"tsph_{kind}_{real}_{d}")
                        fn.restype = None
                        fn.argtypes = head + [i64, i64]
            lib.tsph_counting_sort.restype = None
            lib.tsph_counting_sort.argtypes = [p, i64, p, p, p]
            for real in ("f32", "f64"):
                for d in (2, 3):
                    fn = getattr(lib, f"tsph_kernel_{real}_{d}")
                    fn.restype = None
                    fn.argtypes = [p, p, i64, ctypes.c_double, ctypes.c_double, p, p, i64, i64]
                    fn = getattr(lib, f"tsph_walls_{real}_{d}")
                    fn.restype = i64
                    fn.argtypes = [p] * 6 + [ctypes.c_double, i64, p, p, i64, i64]
            _lib = lib
        except (OSError, RuntimeError, FileNotFoundError) as exc:
            _error = str(exc)
        return _lib


_POOL = {}


def pool(threads: int):
    """A thread pool kept between calls (one per process and thread count: a forked child makes
    its own, since threads do not survive a fork); the compiled calls release the GIL."""
    key = f"{os.getpid()}:{threads}"
    if key not in _POOL:
        from concurrent.futures import ThreadPoolExecutor

        _POOL.clear()
        _POOL[key] = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="torchsph-native")
    return _POOL[key]


def error() -> Optional[str]:
    """Why :func:`load` returned ``None`` (after it has been called)."""
    return _error


def run_calls(fn, calls, threads: Optional[int] = None) -> list:
    """``[fn(*args) for args in calls]``, on a pool of ``threads`` threads (default one per
    call) where there is more than one call and more than one thread; the results in order."""
    threads = len(calls) if threads is None else threads
    if threads <= 1 or len(calls) <= 1:
        return [fn(*args) for args in calls]
    futures = [pool(threads).submit(fn, *args) for args in calls]
    # the calls read the caller's buffers: none may still run when this returns or raises (the
    # calling thread waits rather than taking a call itself, which competes with torch's worker
    # thread that still spins after its last parallel op)
    for f in futures:
        f.exception()
    return [f.result() for f in futures]


# the least work (pairs) a compiled pass is split between threads for: below it the passes run
# on the calling thread, since torch's own worker thread still spins after its last parallel op
# and a small pass loses more to it than a second thread gains (the measured crossover is in
# docs/performance.md, "Threads of the compiled passes")
PARALLEL_MIN_PAIRS = 250_000


def threads_for(work: int) -> int:
    """Threads for a compiled pass over ``work`` pairs: torch's thread count, or 1 below
    :data:`PARALLEL_MIN_PAIRS`."""
    import torch

    return max(1, torch.get_num_threads()) if work >= PARALLEL_MIN_PAIRS else 1


def run_split(fn, head, total: int, tail=(), work: Optional[int] = None) -> list:
    """``fn(*head, start, end, *tail)`` over ``[0, total)`` split into one range per thread of
    :func:`threads_for` (``work``: the pairs the calls go over, default ``total``); the calls'
    results in order."""
    threads = threads_for(total if work is None else work)
    bounds = [total * k // threads for k in range(threads + 1)]
    return run_calls(fn, [(*head, a, b, *tail) for a, b in zip(bounds[:-1], bounds[1:]) if b > a])
