"""Parameters validated as data (as scikit-learn's ``_parameter_constraints``).

A config states what each field may hold, once, in a class attribute::

    _constraints = {"count": Integer(1), "fov": Real(10, 150, unit="degrees"), "up": OneOf(UP_CHOICES)}

and calls :func:`validate` in ``__post_init__``. A value outside its constraint is a
:class:`~gaussdet.errors.ConfigError` in the same words everywhere:
``"<name> must be <what the constraint allows>, got <value>"``.
"""

from __future__ import annotations

from dataclasses import dataclass
from numbers import Integral, Real as RealNumber

from gaussdet.errors import ConfigError


@dataclass(frozen=True)
class Integer:
    """An int (not a bool) in [low, high]; ``none``: the word that None stands for
    (None allowed), e.g. "all"."""

    low: int | None = None
    high: int | None = None
    none: str | None = None

    def allows(self, v) -> bool:
        if v is None:
            return self.none is not None
        return (isinstance(v, Integral) and not isinstance(v, bool) and (self.low is None or v >= self.low)
                and (self.high is None or v <= self.high))

    def __str__(self) -> str:
        if self.low is not None and self.high is not None:
            s = f"an integer in {self.low}..{self.high}"
        elif self.low is not None:
            s = f"an integer >= {self.low}"
        elif self.high is not None:
            s = f"an integer <= {self.high}"
        else:
            s = "an integer"
        return s + (f" or {self.none}" if self.none else "")


@dataclass(frozen=True)
class Real:
    """A number (not a bool) between ``low`` and ``high``; ``closed``: which ends are in
    ("both", "left", "right" or "neither"); ``unit`` is said after the range."""

    low: float | None = None
    high: float | None = None
    closed: str = "both"
    unit: str = ""

    def allows(self, v) -> bool:
        if not isinstance(v, RealNumber) or isinstance(v, bool) or v != v:
            return False
        left, right = self.closed in ("both", "left"), self.closed in ("both", "right")
        return ((self.low is None or (v >= self.low if left else v > self.low))
                and (self.high is None or (v <= self.high if right else v < self.high)))

    def __str__(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        if self.low is not None and self.high is not None:
            if self.closed == "both":
                return f"in {_num(self.low)}..{_num(self.high)}{unit}"
            lo = "[" if self.closed == "left" else "("
            hi = "]" if self.closed == "right" else ")"
            return f"in {lo}{_num(self.low)}, {_num(self.high)}{hi}{unit}"
        if self.low is not None:
            return f"{'>=' if self.closed in ('both', 'left') else '>'} {_num(self.low)}{unit}"
        if self.high is not None:
            return f"{'<=' if self.closed in ('both', 'right') else '<'} {_num(self.high)}{unit}"
        return "a number"


@dataclass(frozen=True)
class OneOf:
    """One of ``options``."""

    options: tuple

    def allows(self, v) -> bool:
        return v in self.options

    def __str__(self) -> str:
        return "one of " + ", ".join(map(str, self.options))


@dataclass(frozen=True)
class Pair:
    """Two values, each allowed by ``each``; ``what`` names them, e.g. "(width height)"."""

    each: Integer | Real
    what: str = ""

    def allows(self, v) -> bool:
        return isinstance(v, (tuple, list)) and len(v) == 2 and all(self.each.allows(x) for x in v)

    def __str__(self) -> str:
        kind = str(self.each).replace("an integer", "two integers", 1)
        return kind if not self.what else kind.replace("integers", f"integers {self.what}", 1)


def validate(obj, constraints: dict, names: dict[str, str] | None = None) -> None:
    """Raise a ConfigError for the first field of ``obj`` outside its constraint.
    ``names``: how a field is called in the message (default: its own name)."""
    for field, c in constraints.items():
        v = getattr(obj, field)
        if not c.allows(v):
            raise ConfigError(f"{(names or {}).get(field, field)} must be {c}, got {v!r}")


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)
