"""Signals around compiled code: a compiled kernel must not be interrupted by a Python signal
handler (numba's own C code would then return with the handler's exception set: SystemError, or a
crash at exit). Every kernel entry point runs with SIGTERM and SIGINT blocked in its thread
(:func:`signals_deferred`); a signal that arrives meanwhile is delivered as soon as the kernel
returns, and the CLI's handler then unwinds as usual. Below the kernels and :mod:`mocap_fit.jit`,
which both use it (no import circle).
"""

from __future__ import annotations

import contextlib
import functools
import signal


@contextlib.contextmanager
def signals_deferred():
    """Block SIGTERM and SIGINT in this thread for the block; one that arrives is delivered when
    it ends (where ``pthread_sigmask`` exists: not on Windows)."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def deferring_signals(fn):
    """``fn`` called inside :func:`signals_deferred` (for the kernels' entry points)."""

    @functools.wraps(fn)
    def call(*args, **kwargs):
        with signals_deferred():
            return fn(*args, **kwargs)

    call.kernel = fn
    return call
