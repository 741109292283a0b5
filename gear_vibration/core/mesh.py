"""Compiled mesh kernels: tooth pairs in contact, tip relief, load sharing.

Plain functions over floats and small arrays; no allocation. Positions along the line of
action are gear 1 roll angles (rad); see ``geometry``.
"""

import math

from .jit import compiled, inlined

from .layout import (
    FAULT_COUNT,
    FAULT_HEADER,
    FAULT_POINTS,
    FAULT_TOOTH_HEADER,
    FAULT_Z2,
    INV_PITCH1,
    INV_TABLE_DROLL,
    K_CONST,
    PITCH1,
    RB1,
    RELIEF_LEN,
    RELIEF_LEN2,
    RELIEF_PARABOLIC,
    RELIEF_SHAPE1,
    RELIEF_SHAPE2,
    RELIEF_SLOPE,
    RELIEF_SLOPE2,
    ROLL_END,
    TABLE_ROLL0,
    TOOTH_FACTORS,
)

MAX_PAIRS = 4  # pairs j = -1..2 around the newest one are checked; at most 2 touch
ZONE_NONE = 0
ZONE_GEAR1 = 1  # contact point in gear 1's relief zone (near its tip, end of action)
ZONE_GEAR2 = 2  # contact point in gear 2's relief zone (near its tip, start of action)


@compiled
def table_stiffness(roll, P, table):
    """Single-pair stiffness k_s (N/m) at gear 1 roll ``roll`` by linear interpolation."""
    u = (roll - P[TABLE_ROLL0]) * P[INV_TABLE_DROLL]
    n = table.shape[0]
    if u <= 0.0:
        return table[0]
    if u >= n - 1:
        return table[n - 1]
    i = int(u)
    w = u - i
    return table[i] * (1.0 - w) + table[i + 1] * w


@inlined
def _add_relief(relief, into, slope, shape):
    """``relief`` (m) plus a relief zone's depth ``into`` (m) from its start: linear, slope x
    into; parabolic, slope x into^2 (slope then amount / length^2; docs/relief.md). The linear
    form is the one-gear linear relief's expression: the same fused multiply-add, the same bits."""
    if shape == RELIEF_PARABOLIC:
        return relief + slope * into * into
    return relief + slope * into


@inlined
def pairs_in_contact(roll_newest, roll_start, P, table, k, relief, zone, tooth_newest=0.0, drive=True):
    """Fill stiffness, relief and relief zone of each tooth pair in contact; return their count.

    ``roll_newest`` is gear 1's roll of the pair that entered last (reference geometry),
    ``roll_start`` the roll at the start of action for the current centre distance. Each
    gear's tip relief (:func:`tip_relief`; gear 1's near the end of action, gear 2's near the
    start) grows from 0 at its length from the tip to its amount at the tip, linearly or as a
    parabola tangent to the involute where the relief starts (``RELIEF_SHAPE1``, ``..2``).
    ``tooth_newest`` counts gear 1's pitches turned (a whole number): the pair j pitches
    further along the line of action is tooth ``tooth_newest - j`` of gear 1, whose stiffness
    factor (``TOOTH_FACTORS``, if packed) scales its stiffness. On the ``drive`` flanks the
    tooth's flank offset (its pitch error, packed after the factors) adds to the pair's
    relief: a flank e_i behind its place closes e_i later, k_i max(0, d - relief_i - e_i),
    the profile deviation term of docs/model.md §4.2 taken per tooth.
    """
    if P[K_CONST] > 0.0:
        k[0] = P[K_CONST]
        relief[0] = 0.0
        zone[0] = ZONE_NONE
        return 1
    rb1 = P[RB1]
    pitch = P[PITCH1]
    roll_end = P[ROLL_END]
    length1, slope1, shape1 = P[RELIEF_LEN], P[RELIEF_SLOPE], P[RELIEF_SHAPE1]
    length2, slope2, shape2 = P[RELIEF_LEN2], P[RELIEF_SLOPE2], P[RELIEF_SHAPE2]
    # 0: no per-tooth data; else z1 stiffness factors, then z1 flank offsets (m), then perhaps
    # the fault table (layout.FAULT_HEADER, drive flanks only). TOOTH_FACTORS (= layout.NPARAM)
    # is frozen into numba's cache of this file, which only notices changes of this file: a
    # longer P must come with an edit here.
    n_teeth = 0
    faults_at = 0  # 0: no fault table (layout.FAULT_HEADER)
    if P.shape[0] > TOOTH_FACTORS:
        n_teeth = int(2.0 * math.pi * P[INV_PITCH1] + 0.5)
        if P.shape[0] > TOOTH_FACTORS + 2 * n_teeth and drive:
            faults_at = TOOTH_FACTORS + 2 * n_teeth
    n = 0
    for j in range(-1, 3):
        roll = roll_newest + j * pitch
        if roll < roll_start or roll > roll_end:
            continue
        k[n] = table_stiffness(roll, P, table)
        tooth_at = 0
        if n_teeth > 0:
            tooth = tooth_newest - j
            tooth_at = TOOTH_FACTORS + int(tooth - n_teeth * math.floor(tooth / n_teeth))
            k[n] *= P[tooth_at]
            if faults_at > 0:
                k[n] *= fault_factor(roll, tooth, n_teeth, P, faults_at)
                if k[n] <= 0.0:
                    continue  # a broken tip: this pair does not touch here
        relief_n, zone_n = 0.0, ZONE_NONE
        if length1 > 0.0 or length2 > 0.0:
            # each gear's zone by its own shape (_add_relief), x the distance into it from its start
            from_tip1 = rb1 * (roll_end - roll)
            from_tip2 = rb1 * (roll - roll_start)
            if from_tip1 < length1:
                relief_n = _add_relief(relief_n, length1 - from_tip1, slope1, shape1)
                zone_n |= ZONE_GEAR1
            if from_tip2 < length2:
                relief_n = _add_relief(relief_n, length2 - from_tip2, slope2, shape2)
                zone_n |= ZONE_GEAR2
        if n_teeth > 0 and drive:
            relief_n += P[tooth_at + n_teeth]
        relief[n] = relief_n
        zone[n] = zone_n
        n += 1
    return n


@compiled
def fault_factor(roll, tooth, z1, P, faults_at):
    """Stiffness factor of the pair at gear 1 roll ``roll`` whose gear 1 tooth is pitch count
    ``tooth`` (a whole number; gear 2's tooth is the same count mod z2), from the fault table at
    ``faults_at`` (layout.FAULT_HEADER): the product over the faulted teeth in this pair of
    their factor, linear in roll on the stiffness table's grid; 1 for a healthy pair."""
    count = int(P[faults_at + FAULT_COUNT])
    points = int(P[faults_at + FAULT_POINTS])
    z2 = P[faults_at + FAULT_Z2]
    u = (roll - P[TABLE_ROLL0]) * P[INV_TABLE_DROLL]
    if u <= 0.0:
        i, w = 0, 0.0
    elif u >= points - 1:
        i, w = points - 2, 1.0
    else:
        i = int(u)
        w = u - i
    tooth1 = tooth - z1 * math.floor(tooth / z1)
    tooth2 = tooth - z2 * math.floor(tooth / z2)
    factor = 1.0
    at = faults_at + FAULT_HEADER
    for _ in range(count):
        on_tooth = tooth1 if P[at] == 1.0 else tooth2
        if on_tooth == P[at + 1]:
            f = at + FAULT_TOOTH_HEADER + i
            factor *= P[f] * (1.0 - w) + P[f + 1] * w
        at += FAULT_TOOTH_HEADER + points
    return factor


@inlined
def load_sharing(deflection, k, relief, n):
    """Mesh force (N) at elastic deflection ``deflection`` (m, >= 0) of the mesh.

    Pair i carries ``k_i * max(0, deflection - relief_i)``: the docs/model.md §4 load sharing,
    which gives all five stiffness cases at once.
    """
    force = 0.0
    for i in range(n):
        gap = deflection - relief[i]
        if gap > 0.0:
            force += k[i] * gap
    return force


@compiled
def small_deflection_stiffness(k, relief, n):
    """Stiffness (N/m) as the deflection tends to zero: the pairs with no relief in play."""
    total = 0.0
    for i in range(n):
        if relief[i] <= 0.0:
            total += k[i]
    return total


@compiled
def contact_case(n, zone):
    """docs/model.md §4 case number 1..5 from the pairs in contact and their relief zones."""
    if n <= 1:
        return 1
    z = 0
    for i in range(n):
        z |= int(zone[i])
    if z == ZONE_NONE:
        return 2
    if z == ZONE_GEAR1:
        return 3
    if z == ZONE_GEAR2:
        return 4
    return 5


@compiled
def wrap_positive(value, period, inv_period):
    """value mod period in [0, period); inv_period = 1 / period (a multiply, not a divide)."""
    r = value - period * math.floor(value * inv_period)
    if r >= period:  # round-off at the top edge
        r -= period
    return r
