"""The one way this package compiles its equations: :func:`njit`.

Each equation is written once, in the subset of Python numba compiles, and decorated once:
the LeafSystems call the compiled function, and the tests call the same function (its
``.py_func`` where the interpreter is wanted).

``numba.njit(cache=True)``: compiled on first call and cached next to the source (or in
numba's user cache when the package directory is read-only), so a later process loads the
machine code instead of compiling. ``fastmath`` stays off: IEEE arithmetic in the written order,
so a log is reproducible bit for bit and the compiled and interpreted forms agree.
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

Processes sharing the cache (a sweep's workers, two commands at once). Every process that
imports this module holds a shared ``flock`` on ``__pycache__/mfi_drake_kernel_cache.lock``
for as long as it lives: it may be loading the cache at any time. The guard deletes only under
the exclusive lock, taken without waiting: if another live process holds the shared lock, a
stale cache is left alone (never deleted under a process that is loading it), its stamp is not
rewritten, and this process compiles its kernels in memory (``cache=False``: correct, but it
pays the compile). The sweep engine compiles the kernels in its client before any worker
starts, so its workers find a fresh cache and only load it.
"""

import hashlib
from pathlib import Path

try:
    import fcntl
except ImportError:  # not POSIX: no locking, the guard works as for a single process
    fcntl = None

import numba
from numba.extending import register_jitable

__all__ = ["jitable", "njit"]

_PACKAGE = Path(__file__).resolve().parent
_STAMP = "mfi_drake_kernel_sources.sha256"
_LOCK = "mfi_drake_kernel_cache.lock"
#: package folder -> the open lock file whose shared lock this process holds while it lives.
_HELD_LOCKS: dict = {}
#: False when this process found the cache stale while another process was using it: its
#: kernels are then compiled in memory only (see the module docstring).
_USE_CACHE = True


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


def _shared_lock(cache: Path):
    """The lock file of ``cache``, opened once per process and held shared (None where it
    cannot be created: a read-only or missing cache folder, or no ``fcntl``)."""
    if fcntl is None:
        return None
    handle = _HELD_LOCKS.get(cache)
    if handle is None:
        try:
            cache.mkdir(exist_ok=True)
            handle = open(cache / _LOCK, "a+b")  # held for the life of the process
        except OSError:
            return None
        _HELD_LOCKS[cache] = handle
    fcntl.flock(handle, fcntl.LOCK_SH)  # waits while another process deletes
    return handle


def _stamp_matches(stamp: Path, fingerprint: str) -> bool:
    try:
        return stamp.read_text() == fingerprint
    except OSError:
        return False


def invalidate_stale_kernels(package: Path = _PACKAGE) -> bool:
    """Delete the in-tree numba cache of ``package`` if its sources changed since it was
    written and no other live process holds its lock; returns whether it deleted. A
    read-only or missing cache folder is left alone. On return this process holds the
    cache's shared lock (see the module docstring); :func:`cache_in_use_elsewhere` tells
    whether a stale cache was left alone because another process holds it."""
    cache = package / "__pycache__"
    fingerprint = sources_fingerprint(package)
    stamp = cache / _STAMP
    handle = _shared_lock(cache)
    if _stamp_matches(stamp, fingerprint):
        _STALE_IN_USE.discard(cache)
        return False
    if handle is not None:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:  # another live process may be loading this cache
            fcntl.flock(handle, fcntl.LOCK_SH)  # a failed conversion may drop the lock
            _STALE_IN_USE.add(cache)
            return False
    deleted = False
    try:
        if not _stamp_matches(stamp, fingerprint):  # another process may have just done it
            for path in list(package.rglob("__pycache__/*.nbi")) + list(
                    package.rglob("__pycache__/*.nbc")):
                path.unlink(missing_ok=True)
                deleted = True
            cache.mkdir(exist_ok=True)
            stamp.write_text(fingerprint)
    except OSError:
        pass
    finally:
        if handle is not None:
            fcntl.flock(handle, fcntl.LOCK_SH)
    _STALE_IN_USE.discard(cache)
    return deleted


#: cache folders found stale while another process held them (left alone).
_STALE_IN_USE: set = set()


def cache_in_use_elsewhere(package: Path = _PACKAGE) -> bool:
    """Whether the last guard of ``package`` found its cache stale but held by another live
    process, and so left it alone."""
    return package / "__pycache__" in _STALE_IN_USE


invalidate_stale_kernels()
_USE_CACHE = not cache_in_use_elsewhere()


def jitable(function):
    """A plain Python function that compiled code may call: called from Python it runs as
    written, called from an ``njit`` function it is compiled into it
    (``numba.extending.register_jitable``)."""
    return register_jitable(function)


def njit(function=None, **options):
    """``numba.njit`` with this package's defaults (``cache=True``, ``fastmath=False``)."""
    options = {"cache": _USE_CACHE, "fastmath": False, **options}
    if function is None:
        return numba.njit(**options)
    return numba.njit(**options)(function)
