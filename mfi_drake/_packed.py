"""Packed float64 vectors declared once: the offsets the compiled kernels read and the named
views Python reads both come from one :class:`PackedLayout`.

A kernel cannot take a dataclass, so gains and per-axis state travel as one flat float64
array. Writing its offsets by hand in several places (the kernel, the packing function, the
tests) lets them drift apart; instead a module declares the layout once::

    RLS_AXIS = PackedLayout("rls_axis", [("theta", 3), ("Gamma", 6), ("x_latch", 1)])
    _THETA = RLS_AXIS.offset("theta")        # 0: module-level ints are compile-time
    _GAMMA = RLS_AXIS.offset("Gamma")        # constants for numba
    RLS_AXIS.size                            # 10

and Python code reads a packed vector by name (``RLS_AXIS.view(vector).x_latch``), never by a
hand-numbered index.
"""

from dataclasses import dataclass

import numpy as np

__all__ = ["PackedLayout"]


def _field_size(shape) -> int:
    if isinstance(shape, int):
        return shape
    return int(np.prod(shape))


@dataclass(frozen=True)
class _Field:
    name: str
    offset: int
    shape: tuple

    @property
    def size(self) -> int:
        return _field_size(self.shape)


class PackedLayout:
    """An ordered list of named fields (scalar, vector or small matrix) in a flat array."""

    def __init__(self, name: str, fields):
        self.name = name
        self._fields: dict[str, _Field] = {}
        offset = 0
        for field_name, shape in fields:
            if field_name in self._fields:
                raise ValueError(f"{name}: field {field_name!r} declared twice")
            shape = (shape,) if isinstance(shape, int) else tuple(shape)
            if _field_size(shape) <= 0:
                raise ValueError(f"{name}.{field_name}: size must be positive")
            self._fields[field_name] = _Field(field_name, offset, shape)
            offset += _field_size(shape)
        self.size = offset

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._fields)

    def offset(self, name: str) -> int:
        """The first index of field ``name``."""
        return self._fields[name].offset

    def slice(self, name: str) -> slice:
        f = self._fields[name]
        return slice(f.offset, f.offset + f.size)

    def field_size(self, name: str) -> int:
        return self._fields[name].size

    def zeros(self) -> np.ndarray:
        return np.zeros(self.size)

    def get(self, vector: np.ndarray, name: str):
        """Field ``name`` of ``vector``: a float for a scalar field, else a view shaped as
        declared (writes through)."""
        f = self._fields[name]
        values = vector[f.offset:f.offset + f.size]
        if f.shape == (1,):
            return float(values[0])
        return values.reshape(f.shape)

    def set(self, vector: np.ndarray, name: str, value) -> None:
        f = self._fields[name]
        vector[f.offset:f.offset + f.size] = np.asarray(value, dtype=float).ravel()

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
        body = ", ".join(f"{f.name}@{f.offset}:{f.shape}" for f in self._fields.values())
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
