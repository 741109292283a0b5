"""The gear blanks' masses and inertias: as entered, or those of solid steel discs.

``gear_pair.blank`` chooses (config/gear_pair.yaml):

* ``given``: ``mass``, ``rocking_inertia`` and ``polar_inertia`` are used as entered;
* ``solid``: each gear is a solid disc of the pitch radius r (the teeth add about as much
  material above it as the tooth spaces remove below it), face width B and density rho,
  with the shaft bore r_b = ``bore_to_root_ratio`` x root radius (the bore the fillet
  foundation already assumes), so that a change of face width or module moves the masses:

      m = rho pi (r^2 - r_b^2) B,  Iz = m (r^2 + r_b^2) / 2,  Ix = Iy = m (3 (r^2 + r_b^2) + B^2) / 12

  (a hollow cylinder about its axis and about a diameter through its mass centre).

All SI: m, kg, kg m^2, kg/m^3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .geometry import GearGeometry

MASS_TOLERANCE = 0.10   # relative: a fit moving a solid blank's mass further than this contradicts fixed masses
# Fields that size the blank: fitting one of them with fixed masses changes the gear but not its mass.
SIZING_FIELDS = ("gear_pair.face_width", "gear_pair.module", "gear_pair.bore_to_root_ratio", "gear_pair.density")
INERTIA_FIELDS = ("gear_pair.mass", "gear_pair.rocking_inertia", "gear_pair.polar_inertia")


@dataclass(frozen=True)
class Disc:
    """A hollow steel disc: outer radius, bore radius, width (m), density (kg/m^3)."""

    radius: float
    bore: float
    width: float
    density: float

    @property
    def mass(self) -> float:
        """m = rho pi (r^2 - r_b^2) B (kg)."""
        return self.density * math.pi * (self.radius**2 - self.bore**2) * self.width

    @property
    def polar_inertia(self) -> float:
        """Iz = m (r^2 + r_b^2) / 2 (kg m^2), about the axis."""
        return self.mass * (self.radius**2 + self.bore**2) / 2.0

    @property
    def rocking_inertia(self) -> float:
        """Ix = Iy = m (3 (r^2 + r_b^2) + B^2) / 12 (kg m^2), about a diameter through the mass centre."""
        return self.mass * (3.0 * (self.radius**2 + self.bore**2) + self.width**2) / 12.0


def solid_blanks(gp) -> tuple[Disc, Disc]:
    """The two solid blanks of gear pair configuration ``gp`` (gear 1, gear 2)."""
    geo = GearGeometry.from_config(gp)
    ratio = gp.bore_to_root_ratio
    return (Disc(geo.r1, ratio * geo.rf1, gp.face_width, gp.density),
            Disc(geo.r2, ratio * geo.rf2, gp.face_width, gp.density))


def with_blanks(cfg):
    """``cfg`` with the masses and inertias its ``gear_pair.blank`` implies: unchanged for
    ``given``; the solid discs' for ``solid``."""
    gp = cfg.gear_pair
    if gp.blank == "given":
        return cfg
    d1, d2 = solid_blanks(gp)
    solid = gp.model_copy(update={"mass": (d1.mass, d2.mass),
                                  "rocking_inertia": (d1.rocking_inertia, d2.rocking_inertia),
                                  "polar_inertia": (d1.polar_inertia, d2.polar_inertia)})
    return cfg.model_copy(update={"gear_pair": solid})


def blank_warnings(initial, calibrated, fitted: list[str]) -> list[str]:
    """One line per way the calibrated configuration contradicts its blank choice.

    ``initial`` and ``calibrated`` are the configurations before and after the fit,
    ``fitted`` the dotted fields fitted. With ``blank: given`` a fit of a field that sizes
    the blank (face width, module, bore) leaves the masses where they were: a contradiction
    when a solid blank of the fitted size would weigh more than MASS_TOLERANCE more or less
    than one of the initial size. With ``blank: solid`` a fitted mass or inertia is
    overwritten by the blank's and never took effect.
    """
    gp = calibrated.gear_pair
    if gp.blank == "solid":
        ignored = [f for f in fitted if f in INERTIA_FIELDS]
        return [f"{f} was fitted but gear_pair.blank is solid: masses and inertias follow the blank, "
                "the fitted value is not used" for f in ignored]
    sized = [f for f in fitted if f in SIZING_FIELDS]
    if not sized:
        return []
    before = [d.mass for d in solid_blanks(initial.gear_pair)]
    after = [d.mass for d in solid_blanks(gp)]
    change = max(abs(a / b - 1.0) for a, b in zip(after, before))
    if change <= MASS_TOLERANCE:
        return []
    return [f"{', '.join(sized)} fitted with gear_pair.blank: given: solid blanks of the fitted size weigh "
            f"{after[0]:.3g}/{after[1]:.3g} kg ({change:.0%} from the initial size), but the masses stay "
            f"{gp.mass[0]:.3g}/{gp.mass[1]:.3g} kg; set gear_pair.blank: solid or fix the size"]
