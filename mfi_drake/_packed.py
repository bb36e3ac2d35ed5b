"""Packed float64 vectors declared once: the offsets the compiled kernels read and the named
views Python reads both come from one :class:`PackedLayout`::

    RLS_AXIS = PackedLayout("rls_axis", [("theta", 3), ("Gamma", (3, 3)), ("x_latch", 1)])
    _GAMMA = RLS_AXIS.offset("Gamma")        # 3: module-level ints are compile-time
    RLS_AXIS.size                            # 13     constants for numba
    RLS_AXIS.view(vector).x_latch            # Python reads by name
"""

import math

import numpy as np

__all__ = ["PackedLayout"]


class PackedLayout:
    """An ordered list of named fields (scalar, vector or small matrix) in a flat array."""

    def __init__(self, name: str, fields):
        self.name = name
        #: field name -> (offset, shape, size)
        self._fields: dict[str, tuple[int, tuple, int]] = {}
        offset = 0
        for field_name, shape in fields:
            if field_name in self._fields:
                raise ValueError(f"{name}: field {field_name!r} declared twice")
            shape = (shape,) if isinstance(shape, int) else tuple(shape)
            size = math.prod(shape)
            if size <= 0:
                raise ValueError(f"{name}.{field_name}: size must be positive")
            self._fields[field_name] = (offset, shape, size)
            offset += size
        self.size = offset

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._fields)

    def offset(self, name: str) -> int:
        """The first index of field ``name``."""
        return self._fields[name][0]

    def slice(self, name: str) -> slice:
        offset, _, size = self._fields[name]
        return slice(offset, offset + size)

    def zeros(self) -> np.ndarray:
        return np.zeros(self.size)

    def get(self, vector: np.ndarray, name: str):
        """Field ``name`` of ``vector`` (or of each row of a stack, shape (..., size)): a float
        for a scalar field of one vector, else a view shaped as declared (writes through)."""
        offset, shape, size = self._fields[name]
        values = vector[..., offset:offset + size]
        if shape == (1,):
            return float(values[0]) if values.ndim == 1 else values[..., 0]
        return values.reshape(values.shape[:-1] + shape)

    def set(self, vector: np.ndarray, name: str, value) -> None:
        vector[self.slice(name)] = np.asarray(value, dtype=float).ravel()

    def pack(self, **values) -> np.ndarray:
        """A new vector with the given fields set (the others zero); unknown names raise."""
        unknown = set(values) - set(self._fields)
        if unknown:
            raise KeyError(f"{self.name}: unknown fields {sorted(unknown)}")
        vector = self.zeros()
        for name, value in values.items():
            self.set(vector, name, value)
        return vector

    def view(self, vector: np.ndarray) -> "_View":
        """Attribute access by field name (``layout.view(v).theta``)."""
        if vector.shape[-1] != self.size:
            raise ValueError(f"{self.name}: expected {self.size} values, got {vector.shape[-1]}")
        return _View(self, vector)

    def __repr__(self) -> str:
        body = ", ".join(f"{name}@{offset}:{shape}"
                         for name, (offset, shape, _) in self._fields.items())
        return f"PackedLayout({self.name!r}, size={self.size}: {body})"


class _View:
    __slots__ = ("_layout", "_vector")

    def __init__(self, layout: PackedLayout, vector: np.ndarray):
        object.__setattr__(self, "_layout", layout)
        object.__setattr__(self, "_vector", vector)

    def __getattr__(self, name):
        try:
            return self._layout.get(self._vector, name)
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name, value):
        self._layout.set(self._vector, name, value)
