"""Which implementation of the fitting kernels runs: compiled (numba) or the numpy reference.

The compiled kernels (``mocap_fit.fit.kernels``) and the numpy code they replace compute the same
thing; the numpy code stays the reference, and the tests hold the two equal. numba is imported
only when a kernel is first called, never at start-up.

Signals. A compiled kernel must not be interrupted by a Python signal handler: numba's own C code
would then return with the handler's exception set (SystemError, or a crash at exit). Every kernel
entry point therefore runs with SIGTERM and SIGINT blocked in its thread
(:func:`signals_deferred`); a signal that arrives meanwhile is delivered as soon as the kernel
returns, and the CLI's handler then unwinds as usual.

``MOCAP_FIT_KERNELS`` chooses: ``numba`` (the default where numba imports), or ``numpy`` (the
reference, always available). A compiled kernel is cached on disk after its first compilation
(numba's ``cache=True``), so a later process, or a batch worker, loads it instead of compiling.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
from pathlib import Path

ENV = "MOCAP_FIT_KERNELS"


@functools.cache
def _numba_importable() -> bool:
    try:
        with signals_deferred():
            import numba  # noqa: F401
    except Exception:  # noqa: BLE001 - any failure to import means: use the reference
        return False
    return True


def backend(requested: str | None = None) -> str:
    """``"numba"`` or ``"numpy"``: the requested backend (or the environment's), falling back to
    the numpy reference where numba is not importable."""
    want = (requested or os.environ.get(ENV) or "numba").strip().lower()
    if want not in ("numba", "numpy"):
        raise ValueError(f"{ENV}={want!r}: expected 'numba' or 'numpy'")
    if want == "numba" and not _numba_importable():
        return "numpy"
    return want


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel, so that a batch's workers do not each
    pay for it; returns the seconds it took (0 with the numpy backend, or where
    :func:`cache_is_warm` says that an earlier warm-up left every kernel in the cache)."""
    want = (os.environ.get(ENV) or "numba").strip().lower()
    if want == "numpy" or cache_is_warm() or backend() != "numba":
        return 0.0
    import time

    t0 = time.perf_counter()
    with signals_deferred():
        kernels().warm_up()
    _write_stamp()
    return time.perf_counter() - t0


def _stamp() -> tuple[Path, str] | None:
    """Where the warm-up's stamp lives (beside numba's cache of the kernels, in the kernels'
    ``__pycache__``) and what it must say: the kernels' source (size and modification time, as
    numba's own index keys it), Python's and numba's versions, the machine and the cache folder
    setting. None where the kernels' source cannot be found."""
    import importlib.util
    import platform
    import sys
    from importlib.metadata import PackageNotFoundError, version

    spec = importlib.util.find_spec("mocap_fit.fit.kernels")
    if spec is None or not spec.origin:
        return None
    src = Path(spec.origin)
    try:
        st = src.stat()
        nb = version("numba")
    except (OSError, PackageNotFoundError):
        return None
    text = (f"{st.st_size} {st.st_mtime_ns} python {sys.version.split()[0]} numba {nb} "
            f"{platform.machine()} {platform.processor()} "
            f"{os.environ.get('NUMBA_CACHE_DIR', '')}\n")
    return src.parent / "__pycache__" / "mocap_fit_kernels.warm", text


def cache_is_warm() -> bool:
    """True where an earlier :func:`warm_up` of these kernels, with this Python, numba and
    machine, left its stamp: every kernel is then in numba's cache, and a worker only loads it.
    Costs a file read, not numba's import. A stale stamp (the cache deleted behind it) only
    makes the workers compile, more slowly."""
    got = _stamp()
    if got is None:
        return False
    path, text = got
    try:
        return path.read_text() == text
    except OSError:
        return False


def _write_stamp() -> None:
    got = _stamp()
    if got is None:
        return
    path, text = got
    try:
        path.parent.mkdir(exist_ok=True)
        path.write_text(text)
    except OSError:
        pass  # a read-only install: the next batch warms up again


def kernels():
    """The compiled kernels' module (``mocap_fit.fit.kernels``), imported on first use with
    SIGTERM and SIGINT deferred: numba's start-up must not be interrupted either."""
    import importlib
    import sys

    mod = sys.modules.get("mocap_fit.fit.kernels")
    if mod is None:
        with signals_deferred():
            mod = importlib.import_module("mocap_fit.fit.kernels")
    return mod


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
