"""Plain-value construction of the side-slip parameter dataclasses.

Every parameter dataclass of :mod:`dicvd.sideslip` calls :func:`coerce_fields` in its
``__post_init__``, so it can be built from the plain values a command line or a YAML/JSON
manifest gives (``--set estimate.threshold_px=0.8`` arrives as the string ``"0.8"`` or the
int ``1``): each field is converted to the type of its default (float, int, bool, str), nested
parameter dataclasses (``track``, ``sampling``) accept a mapping of their fields, and a value
that cannot be converted raises :class:`~dicvd.errors.DicvdError` naming the field.

Example
-------
>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class P:
...     a: float = 1.0
...     n: int = 3
...     on: bool = True
...     def __post_init__(self):
...         coerce_fields(self)
>>> P(a="2.5", n=4.0, on="false")
P(a=2.5, n=4, on=False)
>>> P(n=2.5)
Traceback (most recent call last):
...
dicvd.errors.DicvdError: P.n: expected an integer, got 2.5
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from dicvd.errors import DicvdError

__all__ = ["coerce_fields"]

_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}


def _default_of(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def _as_number(value, where: str, what: str):
    """``value`` as an int or float (a numeric string is parsed); never a bool."""
    v = value
    if isinstance(v, str):
        try:
            v = float(v.strip())
        except ValueError:
            raise DicvdError(f"{where}: expected {what}, got {value!r}") from None
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise DicvdError(f"{where}: expected {what}, got {value!r}")
    return v


def _coerce(where: str, value, default):
    if default is None:
        return value
    if isinstance(default, bool):
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if isinstance(value, (int, np.integer)) and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
            return value.strip().lower() in _TRUE
        raise DicvdError(f"{where}: expected true or false, got {value!r}")
    if isinstance(default, int):
        v = _as_number(value, where, "an integer")
        if not np.isfinite(v) or float(v) != int(v):
            raise DicvdError(f"{where}: expected an integer, got {value!r}")
        return int(v)
    if isinstance(default, float):
        return float(_as_number(value, where, "a number"))
    if isinstance(default, str):
        if not isinstance(value, str):
            raise DicvdError(f"{where}: expected a string, got {value!r}")
        return value
    if dataclasses.is_dataclass(default):
        cls = type(default)
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = sorted(set(value) - names)
            if unknown:
                raise DicvdError(f"{where}: unknown field(s) {unknown}; {cls.__name__} has {sorted(names)}")
            return cls(**value)
        raise DicvdError(f"{where}: expected a {cls.__name__} or a mapping of its fields, got {value!r}")
    if isinstance(default, tuple) and isinstance(value, list):
        return tuple(value)
    return value


def coerce_fields(obj) -> None:
    """Convert the fields of the frozen dataclass ``obj`` in place to the types of their defaults."""
    name = type(obj).__name__
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        new = _coerce(f"{name}.{f.name}", v, _default_of(f))
        if new is not v:
            object.__setattr__(obj, f.name, new)
