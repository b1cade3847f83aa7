"""Parameter declarations shared by the simulator and the flight software.

A parameter is declared once, with its type, default, allowed range and unit, under a module
prefix (``SIM_``, ``SENS_``, ``SMC_``, ``MIX_``, ...). Names stay within 16 characters so that
they travel unchanged in MAVLink ``PARAM_VALUE`` messages.

A :class:`ParamTable` holds values for a set of declarations and refuses anything outside the
declared range, naming the parameter and the range in the error.

>>> spec = ParamSpec("SMC_X_LAM", 1.4, 0.0, 50.0, "1/s", "x sliding-surface slope")
>>> table = ParamTable([spec])
>>> table["SMC_X_LAM"]
1.4
>>> table.set("SMC_X_LAM", -1.0)
Traceback (most recent call last):
...
tiltswarm.params.ParamError: SMC_X_LAM = -1.0 is outside the allowed range [0.0, 50.0] 1/s
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass

MAX_NAME_LEN = 16


class ParamError(ValueError):
    """A parameter value, or a relation between two parameters, is not allowed."""


@dataclass(frozen=True)
class ParamSpec:
    """Declaration of one parameter.

    ``minimum`` and ``maximum`` are inclusive. ``integer`` parameters take whole numbers only.
    """

    name: str
    default: float
    minimum: float
    maximum: float
    unit: str
    description: str
    integer: bool = False

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > MAX_NAME_LEN:
            raise ValueError(f"parameter name {self.name!r} must have 1..{MAX_NAME_LEN} characters")
        if not self.minimum <= self.default <= self.maximum:
            raise ValueError(f"{self.name}: default {self.default} outside its own range")

    def check(self, value: float) -> float:
        """Return ``value`` as the parameter's type, or raise :class:`ParamError`."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ParamError(f"{self.name} = {value!r} is not a number") from None
        if not math.isfinite(v):
            raise ParamError(f"{self.name} = {value!r} is not finite")
        if not self.minimum <= v <= self.maximum:
            raise ParamError(
                f"{self.name} = {value!r} is outside the allowed range "
                f"[{self.minimum}, {self.maximum}] {self.unit}".rstrip()
            )
        if self.integer:
            if v != int(v):
                raise ParamError(f"{self.name} = {value!r} must be a whole number")
            return int(v)
        return v


@dataclass(frozen=True)
class Ordering:
    """A relation ``lower < upper`` between two parameters (for example min < max speed)."""

    lower: str
    upper: str

    def check(self, values: Mapping[str, float]) -> None:
        if not values[self.lower] < values[self.upper]:
            raise ParamError(
                f"{self.lower} = {values[self.lower]} must be less than "
                f"{self.upper} = {values[self.upper]}"
            )


class ParamTable(Mapping[str, float]):
    """Validated values for a set of :class:`ParamSpec` declarations.

    Parameters
    ----------
    specs:
        The declarations, each name once.
    values:
        Overrides of the defaults. Unknown names are refused.
    orderings:
        Relations between parameters that must hold after every change.
    """

    def __init__(
        self,
        specs: Iterable[ParamSpec],
        values: Mapping[str, float] | None = None,
        orderings: Iterable[Ordering] = (),
    ) -> None:
        self._specs: dict[str, ParamSpec] = {}
        for spec in specs:
            if spec.name in self._specs:
                raise ValueError(f"parameter {spec.name} declared twice")
            self._specs[spec.name] = spec
        self._orderings = tuple(orderings)
        self._values: dict[str, float] = {n: s.default for n, s in self._specs.items()}
        if values:
            self.update(values)

    # Mapping interface -------------------------------------------------------------------
    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    # -------------------------------------------------------------------------------------
    @property
    def specs(self) -> Mapping[str, ParamSpec]:
        return self._specs

    def spec(self, name: str) -> ParamSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def set(self, name: str, value: float) -> float:
        """Set one parameter; the table is unchanged if the value is refused."""
        self.update({name: value})
        return self._values[name]

    def update(self, values: Mapping[str, float]) -> None:
        """Set several parameters at once; all or none are applied."""
        new = dict(self._values)
        for name, value in values.items():
            new[name] = self.spec(name).check(value)
        for rel in self._orderings:
            rel.check(new)
        self._values = new

    def copy(self) -> ParamTable:
        return ParamTable(self._specs.values(), self._values, self._orderings)

    def as_dict(self) -> dict[str, float]:
        return dict(self._values)
