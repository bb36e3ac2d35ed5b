"""The one way this package compiles its 1 kHz kernels: :func:`njit`.

``numba.njit(cache=True)``: compiled on first call and cached next to the source (or in
numba's user cache when the package directory is read-only), so a later process loads the
machine code instead of compiling. ``fastmath`` stays off: the kernels must give the same
numbers as the numpy reference implementations they replace (tests compare them to 1e-12).
Kernels take and fill preallocated float64 arrays; they never allocate in the 1 kHz path
where that can be avoided.
"""

import numba

__all__ = ["njit"]


def njit(function=None, **options):
    """``numba.njit`` with this package's defaults (``cache=True``, ``fastmath=False``)."""
    options = {"cache": True, "fastmath": False, **options}
    if function is None:
        return numba.njit(**options)
    return numba.njit(**options)(function)
