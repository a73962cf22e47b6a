"""The field machinery every dmarl event is built on: what kind each field is, and the
coercion that makes events compare, hash and serialise the same whatever built them.

``fields_of(cls)`` gives the serialisable fields of an event class in declaration order (a
``FieldSpec`` each): ``int``, ``float``, ``bool``, ``str``, ``bytes``, tuples of those
(variable length, or fixed length such as a ``(row, col)`` cell), a ``Pose``, and numpy
arrays declared with ``field(metadata=array_meta(...))`` (an ``ArraySpec``: stored as
compact little-endian bytes, never as lists). ``EventBase`` coerces every field at
construction. The events themselves are in ``dmarl.log.events``.

Imports: numpy, dmarl.core.geometry (no I/O, no protobuf).
"""

from __future__ import annotations

import dataclasses
import numbers
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, get_args, get_origin

import numpy as np
import numpy.typing as npt

from dmarl.core.geometry import Pose

F32Array = npt.NDArray[np.float32]
U8Array = npt.NDArray[np.uint8]
BoolArray = npt.NDArray[np.bool_]

Kind = Literal["int", "float", "bool", "str", "bytes", "ints", "floats", "bools", "strs", "pose", "array"]


@dataclass(frozen=True)
class ArraySpec:
    """How a numpy field is shaped and stored: ``(n,)`` or ``(n, columns)`` of ``dtype``."""

    dtype: str
    """numpy dtype name ('float32', 'uint8', 'bool')."""
    columns: int | None
    """Trailing dimension, or None for a 1-D array."""
    packbits: bool = False
    """Store a bool array as ``np.packbits`` (8 flags a byte)."""

    @property
    def np_dtype(self) -> np.dtype[Any]:
        return np.dtype(self.dtype).newbyteorder("<") if self.dtype != "bool" else np.dtype(np.bool_)

    def shape(self, n: int) -> tuple[int, ...]:
        return (n,) if self.columns is None else (n, self.columns)


def array_meta(dtype: str, columns: int | None = None, *, packbits: bool = False) -> dict[str, ArraySpec]:
    """``field(metadata=...)`` of a numpy array field (first dimension n, shared by every
    array of the event)."""
    return {"array": ArraySpec(dtype, columns, packbits)}


@dataclass(frozen=True)
class FieldSpec:
    """One field of an event, as every serialiser sees it."""

    name: str
    kind: Kind
    length: int | None = None
    """Fixed length of a tuple field (e.g. 2 for a cell), None when variable."""
    array: ArraySpec | None = None
    choices: tuple[str, ...] | None = None
    """Allowed values of a string field (a Literal, or ``field(metadata={"choices": ...})``)."""


_SCALARS: dict[Any, Kind] = {int: "int", float: "float", bool: "bool", str: "str", bytes: "bytes"}
_TUPLES: dict[Any, Kind] = {int: "ints", float: "floats", bool: "bools", str: "strs"}


def _spec_of(f: dataclasses.Field[Any], tp: Any) -> FieldSpec:
    if "array" in f.metadata:
        return FieldSpec(f.name, "array", array=f.metadata["array"])
    if "choices" in f.metadata and tp is str:
        return FieldSpec(f.name, "str", choices=tuple(f.metadata["choices"]))
    if tp is Pose:
        return FieldSpec(f.name, "pose")
    if tp in _SCALARS:
        return FieldSpec(f.name, _SCALARS[tp])
    origin, args = get_origin(tp), get_args(tp)
    if origin is Literal and all(isinstance(a, str) for a in args):
        return FieldSpec(f.name, "str", choices=tuple(args))
    if origin is tuple and args:
        if len(args) == 2 and args[1] is Ellipsis and args[0] in _TUPLES:
            return FieldSpec(f.name, _TUPLES[args[0]])
        if Ellipsis not in args and len(set(args)) == 1 and args[0] in _TUPLES:
            return FieldSpec(f.name, _TUPLES[args[0]], length=len(args))
    raise TypeError(f"event field {f.name}: unsupported type {tp!r}")  # pragma: no cover


_FIELDS: dict[type, tuple[FieldSpec, ...]] = {}


def fields_of(cls: type) -> tuple[FieldSpec, ...]:
    """The serialisable fields of an event class, in declaration order."""
    specs = _FIELDS.get(cls)
    if specs is None:
        hints = typing.get_type_hints(cls)
        specs = _FIELDS[cls] = tuple(_spec_of(f, hints[f.name]) for f in dataclasses.fields(cls))
    return specs


# ----------------------------------------------------------------------------- coercion


def _int(v: Any, name: str) -> int:
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Integral):
        raise TypeError(f"{name}: expected an integer, got {v!r}")
    i = int(v)
    if not -(2**63) <= i < 2**63:
        raise ValueError(f"{name}: {i} is outside the int64 range")
    return i


def _float(v: Any, name: str) -> float:
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
        raise TypeError(f"{name}: expected a number, got {v!r}")
    return float(v)


def _bool(v: Any, name: str) -> bool:
    if not isinstance(v, bool | np.bool_):
        raise TypeError(f"{name}: expected true or false, got {v!r}")
    return bool(v)


def _str(v: Any, name: str) -> str:
    if not isinstance(v, str):
        raise TypeError(f"{name}: expected a string, got {v!r}")
    return v


_ELEMENT = {"ints": _int, "floats": _float, "bools": _bool, "strs": _str}


def _coerce(spec: FieldSpec, v: Any, owner: str) -> Any:
    name = f"{owner}.{spec.name}"
    k = spec.kind
    if k == "int":
        return _int(v, name)
    if k == "float":
        return _float(v, name)
    if k == "bool":
        return _bool(v, name)
    if k == "str":
        s = _str(v, name)
        if spec.choices is not None and s not in spec.choices:
            raise ValueError(f"{name}: {s!r} is not one of {', '.join(spec.choices)}")
        return s
    if k == "bytes":
        if not isinstance(v, bytes | bytearray | memoryview):
            raise TypeError(f"{name}: expected bytes, got {type(v).__name__}")
        return bytes(v)
    if k == "pose":
        if not isinstance(v, Pose):
            raise TypeError(f"{name}: expected a Pose, got {type(v).__name__}")
        return v
    if k == "array":
        assert spec.array is not None
        a = np.array(v, dtype=spec.array.np_dtype, copy=True)
        if a.ndim != (1 if spec.array.columns is None else 2) or (
            spec.array.columns is not None and a.shape[1] != spec.array.columns
        ):
            want = "(n,)" if spec.array.columns is None else f"(n, {spec.array.columns})"
            raise ValueError(f"{name}: expected an array of shape {want}, got {a.shape}")
        a.setflags(write=False)
        return a
    if isinstance(v, str | bytes) or not isinstance(v, Sequence | np.ndarray):
        raise TypeError(f"{name}: expected a sequence, got {type(v).__name__}")
    elem = _ELEMENT[k]
    out = tuple(elem(x, name) for x in v)
    if spec.length is not None and len(out) != spec.length:
        raise ValueError(f"{name}: expected {spec.length} values, got {len(out)}")
    return out


class EventBase:
    """Coerces every field to its declared type at construction (events are frozen)."""

    topic: ClassVar[str]
    t_ns: int

    def __post_init__(self) -> None:
        owner = type(self).__name__
        n: int | None = None
        for spec in fields_of(type(self)):
            value = _coerce(spec, getattr(self, spec.name), owner)
            object.__setattr__(self, spec.name, value)
            if spec.kind == "array":
                if n is not None and len(value) != n:
                    raise ValueError(f"{owner}.{spec.name}: {len(value)} rows, the other arrays have {n}")
                n = len(value)
        if self.t_ns < 0:
            raise ValueError(f"{owner}.t_ns: {self.t_ns} is negative; log times are ns >= 0")
        self._check()

    def _check(self) -> None:
        """Event-specific invariants (overridden where there are some)."""


__all__ = [
    "ArraySpec",
    "BoolArray",
    "EventBase",
    "F32Array",
    "FieldSpec",
    "Kind",
    "U8Array",
    "array_meta",
    "fields_of",
]
