"""Involute spur gear pair geometry: radii, path of contact and the zones along it.

Positions along the line of action are measured from T1, the point where the line of
action touches gear 1's base circle; gear 1's roll angle of a contact point is that
distance over rb1 (``s = rb1 * tan(alpha_m)``). All lengths in m, angles in rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def involute(angle: float) -> float:
    """inv(x) = tan x - x."""
    return math.tan(angle) - angle


def _product(a: list, b: list) -> list:
    """Coefficients of the product of two power series, to the length of ``a``."""
    return [sum(a[i] * b[k - i] for i in range(k + 1)) for k in range(len(a))]


def _quotient(a: list, b: list) -> list:
    """Coefficients of the power series a / b (b[0] != 0), to the length of ``a``."""
    q: list = []
    for k in range(len(a)):
        q.append((a[k] - sum(q[i] * b[k - i] for i in range(k))) / b[0])
    return q


def stretch_series(rb_sum: float, cos_t: float, sin_t: float, terms: int) -> list:
    """Taylor coefficients (powers 0..terms-1 of the stretch s = L - L_t, m) of alpha - alpha_t
    (rad), (rb1 + rb2)(inv alpha - inv alpha_t) (m) and L sin(alpha) (m), concatenated; L_t =
    rb_sum / cos_t the centre distance of pressure angle alpha_t (docs/model.md §2).

    From l = L sin(alpha) = sqrt(L^2 - R^2) (R = rb_sum): l^2 = T^2 + 2 L_t s + s^2 with T =
    L_t sin(alpha_t), d(alpha)/dL = R / (L l) and d(R inv alpha)/dL = l / L; every
    coefficient is formed from sums of products, none as a difference of close numbers.
    """
    standard = rb_sum / cos_t
    centre = [standard, 1.0] + [0.0] * (terms - 2)
    line = [standard * sin_t]  # the square root of l^2, term by term
    squared = [line[0] ** 2, 2.0 * standard, 1.0] + [0.0] * (terms - 3)
    for k in range(1, terms):
        line.append((squared[k] - sum(line[i] * line[k - i] for i in range(1, k))) / (2.0 * line[0]))
    angle_rate = _quotient([rb_sum] + [0.0] * (terms - 1), _product(centre, line))
    opening_rate = _quotient(line, centre)
    angle = [0.0] + [angle_rate[k - 1] / k for k in range(1, terms)]
    opening = [0.0] + [opening_rate[k - 1] / k for k in range(1, terms)]
    return angle + opening + line


@dataclass(frozen=True)
class GearGeometry:
    """Geometry of an unshifted standard spur gear pair.

    The reference geometry (path of contact, zones, contact ratio) is that of the nominal
    centre distance r1 + r2 with pressure angle alpha_t; the deviation e_a, eccentricity and
    vibration move the centre distance, and the kernel follows them (docs/model.md §2).

    Attributes (SI): ``z1, z2`` teeth; ``module`` m; ``pressure_angle`` alpha_t (rad);
    pitch, base, tip and root radii ``r*, rb*, ra*, rf*`` (m); ``center_distance`` l (m,
    nominal plus e_a); ``working_pressure_angle`` alpha_w at l (rad); ``base_pitch`` p_b (m);
    ``line_of_action`` |T1T2| (m); ``start_of_action`` and ``end_of_action`` (m from T1);
    ``contact_length`` (m); ``contact_ratio`` epsilon.
    """

    z1: int
    z2: int
    module: float
    pressure_angle: float
    addendum_coefficient: float = 1.0
    dedendum_coefficient: float = 1.25
    center_distance_deviation: float = 0.0

    @classmethod
    def from_config(cls, gp) -> "GearGeometry":
        return cls(
            z1=gp.teeth[0],
            z2=gp.teeth[1],
            module=gp.module,
            pressure_angle=gp.pressure_angle,
            addendum_coefficient=gp.addendum_coefficient,
            dedendum_coefficient=gp.dedendum_coefficient,
            center_distance_deviation=gp.center_distance_deviation,
        )

    # radii -----------------------------------------------------------------------------
    @property
    def r1(self) -> float:
        return self.module * self.z1 / 2.0

    @property
    def r2(self) -> float:
        return self.module * self.z2 / 2.0

    @property
    def rb1(self) -> float:
        return self.r1 * math.cos(self.pressure_angle)

    @property
    def rb2(self) -> float:
        return self.r2 * math.cos(self.pressure_angle)

    @property
    def ra1(self) -> float:
        return self.r1 + self.addendum_coefficient * self.module

    @property
    def ra2(self) -> float:
        return self.r2 + self.addendum_coefficient * self.module

    @property
    def rf1(self) -> float:
        return self.r1 - self.dedendum_coefficient * self.module

    @property
    def rf2(self) -> float:
        return self.r2 - self.dedendum_coefficient * self.module

    # working geometry ------------------------------------------------------------------
    @property
    def nominal_center_distance(self) -> float:
        return self.r1 + self.r2

    @property
    def center_distance(self) -> float:
        return self.nominal_center_distance + self.center_distance_deviation

    @property
    def working_pressure_angle(self) -> float:
        return math.acos((self.rb1 + self.rb2) / self.center_distance)

    @property
    def base_pitch(self) -> float:
        return math.pi * self.module * math.cos(self.pressure_angle)

    @property
    def angular_pitch1(self) -> float:
        """Gear 1's rotation per tooth, 2 pi / z1 (rad)."""
        return 2.0 * math.pi / self.z1

    def line_of_action_at(self, center_distance: float) -> float:
        """|T1T2| (m) at a given centre distance."""
        return math.sqrt(center_distance**2 - (self.rb1 + self.rb2) ** 2)

    @property
    def line_of_action(self) -> float:
        """|T1T2| (m) at the nominal centre distance (the reference geometry)."""
        return self.line_of_action_at(self.nominal_center_distance)

    def start_of_action_at(self, center_distance: float) -> float:
        """Distance from T1 (m) where gear 2's tip circle cuts the line of action."""
        return self.line_of_action_at(center_distance) - math.sqrt(self.ra2**2 - self.rb2**2)

    @property
    def start_of_action(self) -> float:
        """At the nominal centre distance; the kernel moves it with the dynamic one."""
        return self.start_of_action_at(self.nominal_center_distance)

    @property
    def end_of_action(self) -> float:
        """Distance from T1 (m) where gear 1's tip circle cuts the line of action."""
        return math.sqrt(self.ra1**2 - self.rb1**2)

    @property
    def contact_length(self) -> float:
        return self.end_of_action - self.start_of_action

    @property
    def contact_ratio(self) -> float:
        return self.contact_length / self.base_pitch

    @property
    def roll_start(self) -> float:
        """Gear 1's roll angle tan(a_s) at the start of action (rad)."""
        return self.start_of_action / self.rb1

    @property
    def roll_end(self) -> float:
        """Gear 1's roll angle at the end of action (rad)."""
        return self.end_of_action / self.rb1

    @property
    def single_contact_zone(self) -> tuple[float, float]:
        """Where one pair carries the load, in m from the start of action: between the two
        double-contact zones (drawn by the Rerun log)."""
        return (self.contact_length - self.base_pitch, self.base_pitch)

    def roll2_from_roll1(self, roll1: float) -> float:
        """Gear 2's roll angle at the contact point of gear 1's roll ``roll1`` (rad)."""
        return (self.line_of_action - self.rb1 * roll1) / self.rb2
