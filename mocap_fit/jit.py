"""Which implementation of the fitting kernels runs: compiled (numba) or the numpy reference.

The compiled kernels (``mocap_fit.fit.kernels``) and the numpy code they replace compute the same
thing; the numpy code stays the reference, and the tests hold the two equal. numba is imported
only when a kernel is first called, never at start-up.

``MOCAP_FIT_KERNELS`` chooses: ``numba`` (the default where numba imports), or ``numpy`` (the
reference, always available). A compiled kernel is cached on disk after its first compilation
(numba's ``cache=True``), so a later process, or a batch worker, loads it instead of compiling.
"""

from __future__ import annotations

import functools
import os

ENV = "MOCAP_FIT_KERNELS"


@functools.cache
def _numba_importable() -> bool:
    try:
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
    pay for it; returns the seconds it took (0 with the numpy backend)."""
    if backend() != "numba":
        return 0.0
    import time

    t0 = time.perf_counter()
    from mocap_fit.fit import kernels

    kernels.warm_up()
    return time.perf_counter() - t0
