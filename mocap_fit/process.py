"""What a mocap-fit process does for itself: one BLAS thread, Python's cyclic garbage collector
paused while a fit runs, and an exit that skips the interpreter's teardown.

All three are about the fixed cost of a short run (issue 30). A 315-frame walk, fitted in a process
of its own, takes about one second; on that walk (btk's FlatFoot-Full with its static, 2 cores,
2026-12-24):

- the collector's passes over the objects of numpy's, scipy's and numba's modules, imported on
  the way, take 0.09-0.13 s (279 collections);
- freeing those modules one by one at the interpreter's exit takes 0.15-0.2 s more.

A fit makes few reference cycles, so pausing the collector costs no memory that counts (peak
744 MB with it paused against 745 MB without, on the 4,499 frames of CMU's 85_12). Plots and
recordings make many (matplotlib's figures): the collector runs again for them, but no longer
over the modules (:func:`gc_paused` freezes what survives the fit).

A fit's matrices are small (3 x 3 to 42 x 42 blocks), too small for a BLAS to share among
threads: with numpy's OpenBLAS free to start a thread per core, the walk's fit takes the same
time and 1.29x the CPU, and a batch of 20 walks on two workers 1.23x the time (2026-12-24).
So the program, and a batch's workers, run one BLAS thread where the environment sets none
(:data:`BLAS_THREADS`).

Nothing here changes a result: only how many threads the BLAS runs, when the collector runs,
and how the process ends.
"""

from __future__ import annotations

import gc
import logging
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

#: the BLAS libraries' thread counts (numpy's OpenBLAS, an MKL build's), one where not set
BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """One BLAS thread in this process (where numpy is not yet imported) and its children,
    wherever the environment sets no thread count of its own (:data:`BLAS_THREADS`)."""
    for name in BLAS_THREADS:
        os.environ.setdefault(name, "1")


@contextmanager
def one_blas_thread_children() -> Iterator[None]:
    """The processes started inside run one BLAS thread each, where the environment sets no
    count of its own; this process's environment is as it was afterwards (a library call)."""
    added = [name for name in BLAS_THREADS if name not in os.environ]
    for name in added:
        os.environ[name] = "1"
    try:
        yield
    finally:
        for name in added:
            os.environ.pop(name, None)


@contextmanager
def gc_paused(collect: bool = False) -> Iterator[None]:
    """Run the block with the cyclic garbage collector off; on leaving it, move every object
    that survived into the collector's permanent generation (``gc.freeze``), which it never
    scans again, and turn it back on as it was.

    ``collect``: first collect the block's own garbage cycles (a batch worker, which fits
    trial after trial; the first time, this scans the imported modules too). Without it, the
    cycles made inside are frozen with the rest: about a hundred objects a fit (measured on the
    sample jump, a process fitting it eight times; the fitted result itself is in no cycle).
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if collect:
            gc.collect()
        gc.freeze()
        if was_enabled:
            gc.enable()


def exit_now(code: int | str | None = 0) -> None:
    """End the process with ``code`` (as ``SystemExit`` takes it: None is 0, a message goes to
    stderr with 1), without the interpreter's teardown where nothing is left to finish.

    By the time a command returns, each output file has been written to a temporary and renamed.
    What Python would still do is done here: the ``atexit`` functions, logging's shutdown and
    the standard streams' flush. Where a thread other than the main one, or a child process, is
    still alive, the ordinary exit runs instead (``sys.exit``), which waits for them.
    """
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    import threading

    mp = sys.modules.get("multiprocessing")
    if threading.active_count() > 1 or (mp is not None and mp.active_children()):
        sys.exit(code)
    import atexit

    atexit._run_exitfuncs()
    logging.shutdown()
    _flush_streams()
    os._exit(code)


def _flush_streams() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (mocap-fit ... | head): nothing to save
            pass


def _exit_quietly() -> None:
    """The last ``atexit`` function of a batch worker: its results are sent and its queues
    flushed by then (multiprocessing does both before the interpreter's exit begins)."""
    _flush_streams()
    os._exit(0)


def start_worker() -> None:
    """The initializer of a batch's worker processes: they exit without the interpreter's
    teardown (an ``atexit`` function, registered first so that it runs last)."""
    import atexit

    atexit.register(_exit_quietly)
