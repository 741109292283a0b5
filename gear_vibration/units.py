"""Units: the package's one pint registry and the one reader of unit strings.

Everything inside the code is SI (rad/s for speeds, N m for torques). Units appear only at
the edges: quantities in the config files (``"6 mm"``), the unit a sensor topic or a
recording is in (``speed_unit``, ``--torque-unit``, ``measured_unit``), the r/min a person
types or reads. Every one of them is read here, by :func:`unit_factor` (a unit string to
the factor that takes its values to another unit) or :func:`quantity` (``"6 mm"``), with
one registry: any unit pint knows is accepted, ``r/min``, ``rpm``, ``rad/s``, ``kN*m``,
``N m``, ``um`` and so on.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING

from .errors import UserError

if TYPE_CHECKING:
    import pint

RPM = math.pi / 30.0  # rad/s per r/min

# Spellings a speed topic may be in. A closed list, unlike the other units: "rps" and "Hz"
# are read as revolutions per second by some and radians per second by others, and pint
# takes radians to be dimensionless, so Hz would silently become rad/s.
SPEED_UNITS = ("rpm", "r/min", "rad/s")

# Examples named when a unit is refused: the spellings of each SI unit's family people use.
EXAMPLES = {
    "N": ("N", "kN"),
    "m": ("m", "mm", "um"),
    "rad": ("rad", "mrad", "urad"),
    "N/m": ("N/m", "N/um"),
    "N*m": ("N*m", "kN*m", "N m"),
    "rad/s": SPEED_UNITS,
    "r/min": SPEED_UNITS,
}


class UnitError(UserError):
    """A unit string that cannot be read, or is not a unit of what it measures."""


@lru_cache(maxsize=1)
def registry() -> pint.UnitRegistry:
    """The one pint registry: r/min (``r`` a revolution, as the SI brochure writes it) included."""
    import pint  # here: RPM alone (the kernel's drivers, the ROS programs) needs no pint

    # cache_folder: pint parses its definitions once per machine, not on every start (0.6 s)
    ureg = pint.UnitRegistry(cache_folder=":auto:")
    ureg.define("r = revolution")
    return ureg


def _angles(q: pint.Quantity) -> float:
    """The power of the angle in ``q``'s unit. pint takes radians to be dimensionless, so
    this is what tells rad/s from 1/s and rad from a bare number."""
    return dict(q.to_root_units().unit_items()).get("radian", 0)


def quantity(text: str, what: str = "quantity") -> pint.Quantity:
    """``text`` (``"6 mm"``, ``"2 cm"``, ``"0.5"``) as a pint quantity; :class:`UnitError`
    naming ``what`` and ``text`` when pint cannot read it."""
    try:
        return registry().Quantity(text)
    except Exception as exc:  # pint raises several unrelated types
        raise UnitError(f"{what} {text!r}: cannot read it as a quantity ({exc})") from None


@lru_cache(maxsize=256)
def unit_factor(text: str, to: str, what: str = "unit", of: str | None = None) -> float:
    """The factor that takes values in the unit ``text`` to the unit ``to`` (``unit_factor(
    "kN*m", "N*m") == 1000``). A unit that cannot be read or is not a unit of ``to`` (``of``:
    the name of the quantity in the message, default ``to``) is a :class:`UnitError` naming
    ``what`` (``""``: the text alone, as an argparse type's message), the text and examples of
    what is allowed."""
    given = f"{what} {text!r}" if what else repr(text)
    allowed = f"allowed {', '.join(EXAMPLES.get(to, (to,)))} or another unit convertible to {to}"
    if to in ("rad/s", "r/min") and text not in SPEED_UNITS:
        raise UnitError(f"{given}: allowed {', '.join(SPEED_UNITS)}")
    ureg = registry()
    try:
        one = ureg.Quantity(1.0, text)
    except Exception:  # pint raises several unrelated types
        raise UnitError(f"{given} is not a unit: {allowed}") from None
    target = ureg.Quantity(1.0, to)
    if one.dimensionality != target.dimensionality or _angles(one) != _angles(target):
        raise UnitError(f"{given} is not a unit of {of or to}: {allowed}")
    return float(one.to(to).magnitude)


@lru_cache(maxsize=64)
def si_factor(unit: str) -> float:
    """The SI value of one ``unit`` (1 for an SI unit, pi/30 for r/min; 1 for ``""``)."""
    return float(registry().Quantity(1.0, unit).to_base_units().magnitude) if unit else 1.0
