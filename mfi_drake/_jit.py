"""The one way this package compiles its 1 kHz kernels: :func:`njit`.

``numba.njit(cache=True)``: compiled on first call and cached next to the source (or in
numba's user cache when the package directory is read-only), so a later process loads the
machine code instead of compiling. ``fastmath`` stays off: the kernels must give the same
numbers as the numpy reference implementations they replace (tests compare them).
Kernels take and fill preallocated float64 arrays; they never allocate in the 1 kHz path
where that can be avoided.

Stale caches. Numba keys a cached function on its own source file's time stamp only, so a
kernel that inlines a kernel of *another* file (the controller's torque law calls
:mod:`mfi_drake.robot.chain_dynamics`) would keep the old callee after that file changes. So on
import this module fingerprints the package's kernel sources (every ``.py`` file, in any
subfolder, that uses ``njit`` or ``jitable``) and, when the fingerprint differs from the one
stored beside the in-tree cache (``mfi_drake/__pycache__``), deletes the package's cached
kernels in every ``__pycache__`` folder of the package: an edit of any file
with a kernel recompiles all kernels once (about 25 s on 2 cores). A reinstall rewrites every
file, which invalidates numba's own stamps.
"""

import hashlib
from pathlib import Path

import numba
from numba.extending import register_jitable

__all__ = ["jitable", "njit"]

_PACKAGE = Path(__file__).resolve().parent
_STAMP = "mfi_drake_kernel_sources.sha256"


def sources_fingerprint(package: Path = _PACKAGE) -> str:
    """SHA-256 over the names and bytes of the package's kernel sources (sorted, in every
    subfolder): the ``.py`` files that use this module's decorators (``njit``, ``jitable``),
    plus this file."""
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        text = path.read_bytes()
        if path.name != "_jit.py" and b"njit" not in text and b"jitable" not in text:
            continue  # no kernel here: editing it cannot make a cached kernel stale
        digest.update(path.relative_to(package).as_posix().encode())
        digest.update(text)
    return digest.hexdigest()


def invalidate_stale_kernels(package: Path = _PACKAGE) -> bool:
    """Delete the in-tree numba cache of ``package`` if its sources changed since it was
    written; returns whether it deleted. A read-only or missing cache folder is left alone."""
    cache = package / "__pycache__"
    fingerprint = sources_fingerprint(package)
    stamp = cache / _STAMP
    try:
        if stamp.read_text() == fingerprint:
            return False
    except OSError:
        pass
    deleted = False
    try:
        for path in list(package.rglob("__pycache__/*.nbi")) + list(
                package.rglob("__pycache__/*.nbc")):
            path.unlink(missing_ok=True)
            deleted = True
        cache.mkdir(exist_ok=True)
        stamp.write_text(fingerprint)
    except OSError:
        pass
    return deleted


invalidate_stale_kernels()


def jitable(function):
    """A plain Python function (the numpy reference of an equation) that compiled kernels may
    call: called from Python it runs as written, called from an ``njit`` kernel it is compiled
    into it (``numba.extending.register_jitable``)."""
    return register_jitable(function)


def njit(function=None, **options):
    """``numba.njit`` with this package's defaults (``cache=True``, ``fastmath=False``)."""
    options = {"cache": True, "fastmath": False, **options}
    if function is None:
        return numba.njit(**options)
    return numba.njit(**options)(function)
