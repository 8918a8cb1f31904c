"""Which implementation of the fitting kernels runs: compiled (numba) or the numpy reference.

The compiled kernels (``mocap_fit.fit.kernels``) and the numpy code they replace compute the same
thing; the numpy code stays the reference, and the tests hold the two equal. numba is imported
only when a kernel is first called, never at start-up.

Signals: the kernels and their import run with SIGTERM and SIGINT deferred
(:mod:`mocap_fit.signals`).

``MOCAP_FIT_KERNELS`` chooses: ``numba`` (the default where numba imports), or ``numpy`` (the
reference, always available). A compiled kernel is cached on disk after its first compilation
(numba's ``cache=True``), so a later process, or a batch worker, loads it instead of compiling.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from mocap_fit.signals import signals_deferred

ENV = "MOCAP_FIT_KERNELS"


@functools.cache
def _numba_importable() -> bool:
    try:
        with signals_deferred():
            import numba  # noqa: F401
    except Exception:  # noqa: BLE001 - any failure to import means: use the reference
        return False
    return True


def _requested(requested: str | None = None) -> str:
    """The backend asked for (``requested``, else the environment's, else numba), lower case,
    without importing numba."""
    return (requested or os.environ.get(ENV) or "numba").strip().lower()


def backend(requested: str | None = None) -> str:
    """``"numba"`` or ``"numpy"``: the requested backend (or the environment's), falling back to
    the numpy reference where numba is not importable."""
    want = _requested(requested)
    if want not in ("numba", "numpy"):
        raise ValueError(f"{ENV}={want!r}: expected 'numba' or 'numpy'")
    if want == "numba" and not _numba_importable():
        return "numpy"
    return want


def warm_up(force: bool = False) -> float:
    """Compile (or load from numba's cache) every kernel, so that a batch's workers do not each
    pay for it; returns the seconds it took (0 with the numpy backend, or where
    :func:`cache_is_warm` says that an earlier warm-up left every kernel in the cache, unless
    ``force``: a benchmark that times the loading)."""
    if _requested() == "numpy" or (cache_is_warm() and not force) or backend() != "numba":
        return 0.0
    import time

    t0 = time.perf_counter()
    with signals_deferred():
        kernels().warm_up()
    _write_stamp()
    return time.perf_counter() - t0


def kernels_folder() -> Path | None:
    """The compiled kernels' package folder (``mocap_fit/fit/kernels``), found without importing
    it (nor numba); None where it cannot be found."""
    import importlib.util

    spec = importlib.util.find_spec("mocap_fit.fit")
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(list(spec.submodule_search_locations)[0]) / "kernels"
    return folder if folder.is_dir() else None


def kernels_digest() -> str | None:
    """A digest (SHA-256) of every module of the kernels' package: numba keys a kernel's cache
    on its own file, this on all of them (a kernel calls the shared ones of ``linalg.py``)."""
    import hashlib

    folder = kernels_folder()
    if folder is None:
        return None
    h = hashlib.sha256()
    try:
        for f in sorted(folder.glob("*.py")):
            h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    except OSError:
        return None
    return h.hexdigest()


def _cache_folders() -> list[Path]:
    """Where numba keeps the kernels' cache: their ``__pycache__`` (the folder numba uses where
    the package is writable) and, with ``NUMBA_CACHE_DIR``, the same package path under it."""
    folder = kernels_folder()
    if folder is None:
        return []
    out = [folder / "__pycache__"]
    root = os.environ.get("NUMBA_CACHE_DIR")
    if root:
        out += [p for p in Path(root).glob("**/kernels") if p.is_dir()]
    return out


def clear_stale_cache(digest: str | None = None, folders: list[Path] | None = None) -> bool:
    """Remove the kernels' numba cache (in ``folders``, default :func:`_cache_folders`) where
    their ``digest`` (default :func:`kernels_digest`) differs from the one recorded beside it
    (a module of the package was edited since it was compiled, and a kernel calling into the
    edited one would load stale code); record the digest. True where it removed anything."""
    digest = kernels_digest() if digest is None else digest
    folders = _cache_folders() if folders is None else folders
    if digest is None or not folders:
        return False
    mark = folders[0] / "mocap_fit_kernels.digest"
    try:
        if mark.read_text() == digest:
            return False
    except OSError:
        pass
    removed = False
    for d in folders:
        for f in list(d.glob("*.nbi")) + list(d.glob("*.nbc")):
            try:
                f.unlink()
                removed = True
            except OSError:
                pass
    try:
        mark.parent.mkdir(exist_ok=True)
        mark.write_text(digest)
    except OSError:
        pass  # a read-only install: its sources do not change
    return removed


def _stamp() -> tuple[Path, str] | None:
    """Where the warm-up's stamp lives (beside numba's cache of the kernels, in the kernels'
    ``__pycache__``) and what it must say: the kernels' digest (:func:`kernels_digest`),
    Python's and numba's versions, the machine and the cache folder setting. None where the
    kernels' source cannot be found."""
    import platform
    import sys
    from importlib.metadata import PackageNotFoundError, version

    digest, folder = kernels_digest(), kernels_folder()
    if digest is None or folder is None:
        return None
    try:
        nb = version("numba")
    except PackageNotFoundError:
        return None
    text = (f"{digest} python {sys.version.split()[0]} numba {nb} "
            f"{platform.machine()} {platform.processor()} "
            f"{os.environ.get('NUMBA_CACHE_DIR', '')}\n")
    return folder / "__pycache__" / "mocap_fit_kernels.warm", text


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
        clear_stale_cache()
        with signals_deferred():
            mod = importlib.import_module("mocap_fit.fit.kernels")
    return mod
