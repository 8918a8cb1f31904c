"""What a mocap-fit process does for itself: Python's cyclic garbage collector paused while a
fit runs, and an exit that skips the interpreter's teardown.

Both are about the fixed cost of a short run (issue 30). A 315-frame walk, fitted in a process
of its own, takes about one second; on that walk (btk's FlatFoot-Full with its static, 2 cores,
2026-12-24):

- the collector's passes over the objects of numpy's, scipy's and numba's modules, imported on
  the way, take 0.09-0.13 s (279 collections);
- freeing those modules one by one at the interpreter's exit takes 0.15-0.2 s more.

A fit makes few reference cycles, so pausing the collector costs no memory that counts (peak
744 MB with it paused against 745 MB without, on the 4,499 frames of CMU's 85_12). Plots and
recordings make many (matplotlib's figures): the collector runs again for them, but no longer
over the modules (:func:`gc_paused` freezes what survives the fit).

Nothing here changes a result: only when the collector runs, and how the process ends.
"""

from __future__ import annotations

import gc
import logging
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager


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
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (mocap-fit ... | head): nothing to save
            pass
    os._exit(code)


def _exit_quietly() -> None:
    """The last ``atexit`` function of a batch worker: its results are sent and its queues
    flushed by then (multiprocessing does both before the interpreter's exit begins)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(0)


def start_worker() -> None:
    """The initializer of a batch's worker processes: they exit without the interpreter's
    teardown (an ``atexit`` function, registered first so that it runs last)."""
    import atexit

    atexit.register(_exit_quietly)
