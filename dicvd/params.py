"""Parameter dataclasses built from plain values, every field with a checked range.

All of dicvd's parameter dataclasses (the stages' in ``tasks/``, the side-slip methods' in
:mod:`dicvd.sideslip`) go through one check, :func:`coerce_fields`, called in their
``__post_init__``. It takes the plain values a command line or a YAML/JSON manifest gives
(``--set estimate.threshold_px=0.8`` may arrive as the string ``"0.8"`` or the int ``1``) and:

* converts each field to the type of its default (float, int, bool, str); a number must be
  finite (NaN only where the field's rule says what NaN means);
* checks it against the field's :class:`Rule` (bounds, choices, odd sizes), given as field
  metadata (``param(16, ge=1, le=4096)``) or, for classes declared elsewhere, a table of rules;
* builds nested parameter dataclasses (``track``, ``sampling``) from a mapping of their fields,
  and checks mappings of another class's fields (``Rule.nested``) the same way, at every depth;
* refuses anything else with :class:`ParamError`, naming the field by its path
  (``PoseParams.track.max_features: must be an integer >= 1, got 0``). Stages re-root the path
  at the stage (``track.pose.track.max_features``).

A rule may also say the value counts items of a known size (``per="frame"``): then
:func:`check_memory` estimates the buffer it sizes against :data:`BUFFER_LIMIT_BYTES`.

Example
-------
>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class P:
...     a: float = param(1.0, gt=0)
...     n: int = param(3, ge=1, le=10)
...     on: bool = param(True)
...     def __post_init__(self):
...         coerce_fields(self)
>>> P(a="2.5", n=4.0, on="false")
P(a=2.5, n=4, on=False)
>>> P(n=0)
Traceback (most recent call last):
...
dicvd.params.ParamError: P.n: must be an integer >= 1, got 0 (valid: an integer in [1, 10])
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import math
from collections.abc import Mapping

import numpy as np

from dicvd.errors import DicvdError

__all__ = ["BUFFER_LIMIT_BYTES", "ParamError", "Rule", "check_memory", "coerce_fields", "default_of", "describe",
           "nested_class", "param", "rule_of"]

#: the largest buffer one parameter may size (a chunk of frames held in memory per camera).
#: 1 GiB is ~3400 frames of 640x480 8-bit, 200x the default chunk, and a few % of these machines' RAM.
BUFFER_LIMIT_BYTES = 1 << 30

_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}


class ParamError(DicvdError):
    """A refused parameter value: ``path`` (field names, outermost first) and the ``reason``.

    ``prefix`` names what the path is relative to (``"PoseParams."``, ``"--set "``).
    """

    def __init__(self, path: tuple, reason: str, prefix: str = ""):
        self.path, self.reason, self.prefix = tuple(str(p) for p in path), reason, prefix
        super().__init__(self._text())

    def _text(self) -> str:
        where = ".".join(self.path)
        return f"{self.prefix}{where}: {self.reason}" if where else f"{self.prefix.rstrip('. ')}: {self.reason}"

    def under(self, *outer, prefix: str = "") -> "ParamError":
        """The same error seen from an enclosing object (its path in front, its prefix)."""
        return ParamError(tuple(outer) + self.path, self.reason, prefix)

    def __reduce__(self):  # picklable (Prefect may carry it across processes)
        return ParamError, (self.path, self.reason, self.prefix)


@dataclasses.dataclass(frozen=True)
class Rule:
    """What a parameter field accepts.

    ge, gt, le, lt : bounds (inclusive, exclusive).
    choices : the allowed values of a string field.
    odd : an odd integer (window sizes).
    or_zero : 0 is allowed besides the bounds (it switches the feature off).
    nan : NaN is allowed and means this (e.g. "not given"); otherwise numbers must be finite.
    per, per_each : the value counts items of this size ("frame"), ``per_each`` items each (a
        decoding thread keeps 4 frames in flight): the buffer it sizes is estimated.
    nested : ``"module:Class"``: the field holds a mapping of that dataclass's fields.
    only, exclude : for ``nested``, the keys allowed / refused here; ``hint`` says where others go.
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple | None = None
    odd: bool = False
    or_zero: bool = False
    nan: str = ""
    per: str = ""
    per_each: int = 1
    nested: str = ""
    only: tuple | None = None
    exclude: tuple = ()
    hint: str = ""


def param(default=dataclasses.MISSING, *, factory=dataclasses.MISSING, **rule) -> dataclasses.Field:
    """A dataclass field with its :class:`Rule` (``param(16, ge=1, le=4096)``)."""
    return dataclasses.field(default=default, default_factory=factory, metadata={"rule": Rule(**rule)})


def rule_of(f: dataclasses.Field, rules: Mapping | None = None) -> Rule | None:
    """The rule of a field: its metadata, else the entry of ``rules`` for its name."""
    return f.metadata.get("rule") or (rules or {}).get(f.name)


def default_of(f: dataclasses.Field):
    """A field's default value (its factory called), or None without one."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def _fmt(x) -> str:
    return f"{x:g}" if isinstance(x, float) else repr(x) if isinstance(x, str) else str(x)


def describe(r: Rule | None, default) -> str:
    """The rule in words: ``an integer in [1, 4096]``, ``true or false``, ``one of ['lz4', ...]``."""
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, (int, float)):
        kind = ("an odd integer" if r and r.odd else "an integer") if isinstance(default, int) else "a number"
        parts = [kind]
        if r:
            lo = f"[{_fmt(r.ge)}" if r.ge is not None else f"({_fmt(r.gt)}" if r.gt is not None else None
            hi = f"{_fmt(r.le)}]" if r.le is not None else f"{_fmt(r.lt)})" if r.lt is not None else None
            if lo and hi:
                parts.append(f"in {lo}, {hi}")
            elif lo:
                parts.append(f"{'>=' if r.ge is not None else '>'} {lo[1:]}")
            elif hi:
                parts.append(f"{'<=' if r.le is not None else '<'} {hi[:-1]}")
            if r.or_zero:
                parts.append("or 0 (off)")
            if r.nan:
                parts.append(f"or NaN ({r.nan})")
        return " ".join(parts)
    if isinstance(default, str):
        return f"one of {list(r.choices)}" if r and r.choices else "a string"
    if dataclasses.is_dataclass(default):
        return f"a mapping of {type(default).__name__} fields"
    if r and r.nested:
        return f"a mapping of {r.nested.split(':')[-1]} fields"
    return type(default).__name__


def _as_number(value, what: str):
    """``value`` as an int or float (a numeric string is parsed); never a bool."""
    v = value
    if isinstance(v, str):
        try:
            v = float(v.strip())
        except ValueError:
            raise ParamError((), f"expected {what}, got {value!r}") from None
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ParamError((), f"expected {what}, got {value!r}")
    return v


def _check_range(v, r: Rule | None, default, given) -> None:
    if r is None or (r.or_zero and v == 0):
        return
    if isinstance(v, float) and math.isnan(v):
        return  # only reached when the rule allows NaN
    bad = None
    if r.ge is not None and not v >= r.ge:
        bad = f">= {_fmt(r.ge)}"
    elif r.gt is not None and not v > r.gt:
        bad = f"> {_fmt(r.gt)}"
    elif r.le is not None and not v <= r.le:
        bad = f"<= {_fmt(r.le)}"
    elif r.lt is not None and not v < r.lt:
        bad = f"< {_fmt(r.lt)}"
    elif r.odd and v % 2 == 0:
        bad = "that is odd"
    if bad is None:
        return
    kind = ("an odd integer" if r.odd else "an integer") if isinstance(default, int) else "a number"
    bounds = sum(b is not None for b in (r.ge, r.gt, r.le, r.lt))
    full = f" (valid: {describe(r, default)})" if bounds > 1 or r.or_zero or r.odd else ""
    raise ParamError((), f"must be {kind} {bad}, got {_fmt(given)}{full}")


def _known_keys(value: Mapping, names, cls_name: str, r: Rule | None) -> None:
    for k in value:
        if r is not None and k in r.exclude:
            raise ParamError((), f"{k!r} is not set here: {r.hint}")
        if not isinstance(k, str) or k not in names:
            near = difflib.get_close_matches(str(k), list(names), n=1, cutoff=0.6)
            hint = f"; did you mean {near[0]!r}" if near else ""
            extra = f" ({r.hint})" if r and r.hint and r.only is not None else ""
            raise ParamError((), f"unknown field {k!r}{hint}; the fields here are {sorted(names)}{extra}")


def nested_class(r: Rule):
    """The dataclass a ``nested`` rule names (imported on first use: the side-slip modules load OpenCV)."""
    module, name = r.nested.split(":")
    return getattr(importlib.import_module(module), name)


def _coerce(value, default, r: Rule | None):
    if isinstance(default, bool):
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
            return value.strip().lower() in _TRUE
        raise ParamError((), f"expected true or false, got {value!r}")
    if isinstance(default, int):
        v = _as_number(value, "an integer")
        if not np.isfinite(v) or float(v) != int(v):
            raise ParamError((), f"expected an integer, got {value!r}")
        v = int(v)
        _check_range(v, r, default, value)
        return v
    if isinstance(default, float):
        v = float(_as_number(value, "a number"))
        if math.isnan(v) and not (r and r.nan):
            raise ParamError((), f"must be a finite number, got {value!r}")
        if math.isinf(v):
            raise ParamError((), f"must be a finite number, got {value!r}")
        _check_range(v, r, default, value)
        return v
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ParamError((), f"expected a string, got {value!r}")
        if r and r.choices and value not in r.choices:
            near = difflib.get_close_matches(value, list(r.choices), n=1, cutoff=0.6)
            hint = f"; did you mean {near[0]!r}" if near else ""
            raise ParamError((), f"must be one of {list(r.choices)}, got {value!r}{hint}")
        return value
    if dataclasses.is_dataclass(default):
        cls = type(default)
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            _known_keys(value, {f.name for f in dataclasses.fields(cls)}, cls.__name__, None)
            return cls(**value)
        raise ParamError((), f"expected a mapping of {cls.__name__} fields, got {value!r}")
    if r is not None and r.nested:
        cls = nested_class(r)
        if not isinstance(value, Mapping):
            raise ParamError((), f"expected a mapping of {cls.__name__} fields, e.g. "
                                 f"{{{(r.only or ('...',))[0]}: ...}}, got {value!r}")
        names = set(r.only) if r.only is not None else {f.name for f in dataclasses.fields(cls)} - set(r.exclude)
        _known_keys(value, names, cls.__name__, r)
        cls(**value)          # checks every value, nested ones included; the plain mapping is kept
        return dict(value)
    if isinstance(default, tuple) and isinstance(value, list):
        return tuple(value)
    return value


def coerce_fields(obj, rules: Mapping[str, Rule] | None = None) -> None:
    """Convert the fields of the frozen dataclass ``obj`` in place to the types of their defaults,
    and check each against its rule (field metadata, else ``rules[name]``).

    Raises
    ------
    ParamError naming the field (``Class.field.subfield: reason``).
    """
    name = type(obj).__name__
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        try:
            new = _coerce(v, default_of(f), rule_of(f, rules))
        except ParamError as e:
            raise e.under(f.name, prefix=f"{name}.") from None
        except DicvdError as e:     # a nested class's own cross-field check
            raise ParamError((f.name,), str(e), prefix=f"{name}.") from None
        if new is not v:
            object.__setattr__(obj, f.name, new)


def check_memory(obj, sizes: Mapping[str, tuple[int, str]], limit_bytes: int = BUFFER_LIMIT_BYTES) -> None:
    """Refuse a field whose rule says it counts items of a known size (``per``) when the buffer
    it sizes, ``value x per_each x item bytes``, is above ``limit_bytes``.

    sizes : ``{per: (bytes of one item, what the item is)}``, e.g. ``{"frame": (307200, "640x480 uint8")}``.
    """
    for f in dataclasses.fields(obj):
        r = f.metadata.get("rule")
        if r is None or not r.per or r.per not in sizes:
            continue
        item_bytes, what = sizes[r.per]
        n = getattr(obj, f.name)
        items = n * r.per_each
        need = items * item_bytes
        if need > limit_bytes:
            most = max(1, limit_bytes // max(item_bytes * r.per_each, 1))
            count = f"{n} {r.per}s" if r.per_each == 1 else f"{n} x {r.per_each} {r.per}s"
            raise ParamError((f.name,), f"{count} of {what} need {need / 2**30:.1f} GiB in memory, above the "
                                        f"limit of {limit_bytes / 2**30:.1f} GiB; use at most {most} "
                                        f"(default {default_of(f)})", prefix=f"{type(obj).__name__}.")
