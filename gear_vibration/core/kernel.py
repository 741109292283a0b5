"""Compiled 10-DOF lateral-torsional-rocking gear pair dynamics and its RK4 block stepper.

The equations are docs/model.md §5 with the sign conventions of ``layout``. The mesh enters
through one potential, V = 1/2 k~ f(b~, Delta)^2, and every mesh force projection is its
gradient, Q_k = -F_m df/dq_k (docs/model.md §5, "Signs"):

* Delta = (y1 - y2 + e1 sin phi1 - e2 sin phi2) cos(alpha_t) + rb1 thz1 + rb2 thz2
          - tau (thx1 - thx2) cos(alpha_t),
  the approach of the flanks along the line of action from the middle of the gap: the
  geometric centres' motion across the centre line, eccentricity included (docs/model.md §7.3),
  the torsion, and the rocking about x that moves the load point (at tau from mid-face)
  across the centre line;
* the motion along the centre line enters through the dynamic centre distance L, hence the
  dynamic backlash b~(L) (docs/model.md §2), with db~/dL = sin(alpha): a separation of the
  centres opens the gap on both flanks, and the mesh force pushes the centres apart on
  either flank. L is taken at the load point, so the rocking about y, which moves it along
  the centre line by tau (thy2 - thy1), is in L too (docs/model.md §7, smaller items).
  docs/model.md's Delta also holds (x1 - x2) sin(Phi); with b~(L) that would count the
  centre-line motion twice and pull the centres together in back-side contact, so it is
  left out here (docs/model.md §5).
* A flank only pushes (docs/model.md §7.1): the force k~ f + c df/dt is clipped to >= 0 on the
  drive flanks and <= 0 on the back flanks; where the clip acts the flanks are parting,
  and the sample counts as separation (contact case 0).

The kernel imports nothing but numba and math, allocates nothing in its step loop
and is driven through :func:`run_block`.
"""

import math

from .jit import compiled, inlined

from .layout import (
    ALPHA_T, BACKLASH, BACK_PHASE, BLOWUP, CB1, CB2, CD, COS_AT, CR1, CR2, DAMPING_FORM, DAMPING_STUDY,
    DAMPING_TABLE, ECC1, ECC2, GYRO, GYRO_STANDARD, GYRO_STUDY, INV_DAMPING_TORQUE_STEP, INV_IR1, INV_IR2, INV_IZ1,
    INV_IZ2, INV_M1, INV_M2, INV_PITCH1, INV_RB1, INV_RB2, IZ1, IZ2, KB1, KB2, KR1, KR2, K_CONST, MESH_DIRECTION,
    MESH_MASS, MESH_PHASE, MESH_ROLL_START, MESH_XI, NMESH, NOUT, N_STRETCH_TERMS, NQ, NSTATE, N_DAMPING, OUT_ATE, OUT_BACKLASH,
    OUT_BEARING_X1, OUT_BEARING_X2, OUT_BEARING_Y1, OUT_BEARING_Y2, OUT_CASE, OUT_CENTER, OUT_DEFLECTION, OUT_DTE,
    OUT_FORCE, OUT_PRESSURE, OUT_STIFFNESS, PITCH1, PSI1, PSI2, RATIO, RB1, RB2, RIGID_INV_MASS, RIGID_W1, RIGID_W2,
    ROLL_END, ROLL_REF, SIN_AT, STATUS_BLOWUP, STATUS_OK, STRETCH_SERIES, STRETCH_SERIES_REACH, TAU, TIP2_REACH, TX1, TX2, TY1, TY2, TZ1, TZ2, VTX1, VTX2, VTY1,
    VTY2, VTZ1, VTZ2, VX1, VX2, VY1, VY2, WRAP1, X1, X2, Y1, Y2,
)
from .mesh import (
    MAX_PAIRS, contact_case, load_sharing, pairs_in_contact, small_deflection_stiffness,
    wrap_positive,
)


@compiled
def load_torque(torque1, accel1, P):
    """Load torque T2 (N m) that leaves the torsional rigid-body mode undriven (docs/model.md §5).

    T2 = (T1 - Iz1 dOmega1/dt) rb2/rb1 - Iz2 dOmega2/dt, with dOmega2/dt = dOmega1/dt z1/z2.
    """
    return (torque1 - P[IZ1] * accel1) * P[RB2] / P[RB1] - P[IZ2] * accel1 * P[RATIO]


@compiled
def rotate(c, s, d):
    """(cos, sin) of (a + d) from those of a; a series for the small d of one RK4 stage.

    The series instead of math.cos and math.sin (sixteen calls a step) is worth 36 %: with
    the calls a step took 1.36 times as long (median of 3 alternating rounds, 1.24-1.37;
    issue 20)."""
    d2 = d * d
    if d2 < 2.5e-5:
        # |d| < 5e-3, the vibratory angle of a loaded pair (static deflection included) plus
        # a stage's nominal advance: to d^4 (cos) and d^5 (sin), error < d^6/720 < 2.2e-17,
        # a tenth of the last bit of cos (about 1), d^7/5040 < 1.6e-20 of sin.
        cd = 1.0 + d2 * (-0.5 + d2 * (1.0 / 24.0))
        sd = d * (1.0 + d2 * (-1.0 / 6.0 + d2 * (1.0 / 120.0)))
    elif d2 < 0.0025:
        # |d| < 0.05: to d^8 (cos) and d^9 (sin), error < 1e-16.
        cd = 1.0 + d2 * (-0.5 + d2 * (1.0 / 24.0 + d2 * (-1.0 / 720.0 + d2 * (1.0 / 40320.0))))
        sd = d * (1.0 + d2 * (-1.0 / 6.0 + d2 * (1.0 / 120.0 + d2 * (-1.0 / 5040.0 + d2 * (1.0 / 362880.0)))))
    else:
        cd, sd = math.cos(d), math.sin(d)
    return c * cd - s * sd, s * cd + c * sd


@compiled
def _asin_small(x):
    """asin(x), by its series for the tiny angles of a running pair (centre line, pressure
    angle change: error < 35 x^9 / 1152 < 1e-28 for |x| < 1e-3); exact asin beyond.
    Instead of math.atan2 for the centre line: worth 5 % (a step 1.05 times as long with
    atan2, median of 3 alternating rounds, 0.89-1.16; issue 20)."""
    if abs(x) > 1e-3:
        return math.asin(x)
    x2 = x * x
    return x * (1.0 + x2 * (1.0 / 6.0 + x2 * (3.0 / 40.0 + x2 * (5.0 / 112.0))))


@compiled
def _sin_less_angle(x):
    """sin(x) - x (rad), by its series where the two nearly cancel (|x| < 0.1: the next
    term, x^13/13!, is below 1e-19 of the first); directly beyond."""
    if abs(x) >= 0.1:
        return math.sin(x) - x
    x2 = x * x
    return -x * x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0 * (1.0 - x2 / 110.0))))


@inlined
def backlash_geometry(stretch, P):
    """Dynamic pressure angle and backlash at the centre distance L = L_t + ``stretch`` (m),
    L_t = (rb1 + rb2) / cos(alpha_t) the distance at which the pressure angle is alpha_t
    (docs/model.md §2). Returns (alpha - alpha_t (rad), b~ - b (m), L sin(alpha) (m)).

    b~ = b + (rb1 + rb2)(inv alpha - inv alpha_t), inv x = tan x - x, evaluated as written
    is the small difference of nearly equal numbers, with alpha from an acos near
    cos(alpha_t): a 1e-12 m stretch kept 5 of its 16 digits. Here every difference is
    formed from the stretch itself (R = rb1 + rb2, T = L_t sin(alpha_t), delta = alpha - alpha_t):

    * L sin(alpha) = sqrt(L^2 - R^2) = sqrt(T^2 + stretch (L + L_t));
    * sin(delta) = cos(alpha_t) (L sin(alpha) - T) / L
                 = cos(alpha_t) stretch (L + L_t) / (L (L sin(alpha) + T));
    * R (inv alpha - inv alpha_t) = R (sin(delta) / (cos(alpha) cos(alpha_t)) - delta)
                 = (delta (L_t sin^2(alpha_t) + stretch) + L (sin(delta) - delta)) / cos(alpha_t),
      from cos(alpha) = R / L and 1 - cos(alpha) cos(alpha_t) = (L_t sin^2(alpha_t) + stretch) / L.

    Within STRETCH_SERIES_REACH of L_t, where a running pair stays (eccentricity and
    vibration), the three come from their Taylor series in the stretch instead (layout
    STRETCH_SERIES, model.geometry.stretch_series): no square root, division or branch.
    Their radius of convergence is L_t - R (about 12 mm at 20 deg), so nine terms leave a
    relative error of about 1e-15 at the reach, below 5e-16 within 0.2 mm. The series instead
    of the exact form is worth 15 %: with the exact form a step took 1.15 times as long (median
    of 30 finely interleaved rounds, quartiles 1.11-1.18; issue 20).
    """
    if abs(stretch) < STRETCH_SERIES_REACH:
        delta, opening, line = 0.0, 0.0, 0.0
        for k in range(N_STRETCH_TERMS - 1, -1, -1):  # Horner, from the highest power
            delta = delta * stretch + P[STRETCH_SERIES + k]
            opening = opening * stretch + P[STRETCH_SERIES + N_STRETCH_TERMS + k]
            line = line * stretch + P[STRETCH_SERIES + 2 * N_STRETCH_TERMS + k]
        return delta, opening, line
    return _backlash_exact(stretch, P)


@compiled
def _backlash_exact(stretch, P):
    """:func:`backlash_geometry` beyond its series' reach, in the well-conditioned exact form
    of its docstring. Compiled on its own, not copied by numba into each of the stages that
    inline the series (a running pair never takes it; LLVM may still inline it behind the
    branch)."""
    rbsum = P[RB1] + P[RB2]
    cos_t, sin_t = P[COS_AT], P[SIN_AT]
    standard = rbsum / cos_t
    if stretch < rbsum - standard:  # centres closer than rb1 + rb2: no involute action exists
        stretch = rbsum - standard
    centre = standard + stretch
    reach = standard * sin_t
    line = math.sqrt(max(reach * reach + stretch * (centre + standard), 0.0))
    sin_delta = cos_t * stretch * (centre + standard) / (centre * (line + reach))
    delta = _asin_small(sin_delta)
    opening = (delta * (standard * sin_t * sin_t + stretch) + centre * _sin_less_angle(delta)) / cos_t
    return delta, opening, line


@compiled
def nominal_rotation(angle1, P, rot):
    """rot = [cos, sin] of gear 1's and gear 2's nominal angle plus eccentricity phase."""
    a1 = angle1 + P[PSI1]
    a2 = -angle1 * P[RATIO] + P[PSI2]
    rot[0], rot[1] = math.cos(a1), math.sin(a1)
    rot[2], rot[3] = math.cos(a2), math.sin(a2)


@inlined
def _centre_geometry(y, c1, s1, c2, s2, spin1, spin2, P):
    """Dynamic centre distance, pressure angle, position angle and backlash (docs/model.md §2).

    From the geometric centres (bearing centre plus eccentricity at the total angles, whose
    cos/sin are c_i, s_i, spinning at spin_i rad/s). Returns (L (m), cos and sin of the
    centre line's angle, sin of the dynamic pressure angle alpha, alpha - alpha_t (rad),
    gamma (rad), b~ (m), db~/dt (m/s), dL/dthz1 and dL/dthz2 (m/rad)).
    """
    e1, e2 = P[ECC1], P[ECC2]
    tau = P[TAU]
    # along the centre line at the load point: the rocking about y moves it by tau thy
    shift = y[X2] - y[X1] + e2 * c2 - e1 * c1 - tau * (y[TY1] - y[TY2])
    u = P[CD] + shift
    v = y[Y2] - y[Y1] + e2 * s2 - e1 * s1
    du = y[VX2] - y[VX1] - e2 * spin2 * s2 + e1 * spin1 * s1 - tau * (y[VTY1] - y[VTY2])
    dv = y[VY2] - y[VY1] + e2 * spin2 * c2 - e1 * spin1 * c1
    L = math.sqrt(u * u + v * v)
    inv_L = 1.0 / L
    cg, sg = u * inv_L, v * inv_L
    # L less the distance of alpha = alpha_t, from its parts (L - u = v^2 / (L + u)), not
    # as the difference of two distances of 0.2 m (backlash_geometry)
    stretch = (P[CD] - (P[RB1] + P[RB2]) / P[COS_AT]) + shift + v * v / (L + u)
    delta, opening, line = backlash_geometry(stretch, P)
    backlash = P[BACKLASH] + opening
    sin_a = line * inv_L
    dL = cg * du + sg * dv
    dbacklash = sin_a * dL
    gamma = _asin_small(sg)  # = atan(v / u) for u > 0
    # dL/dthz_i through the eccentric geometric centres
    dL_tz1 = e1 * (cg * s1 - sg * c1)
    dL_tz2 = e2 * (sg * c2 - cg * s2)
    return L, cg, sg, sin_a, delta, gamma, backlash, dbacklash, dL_tz1, dL_tz2


@compiled
def _transmission_error(y, c1, s1, c2, s2, spin1, spin2, P):
    """Delta (m) and dDelta/dt (m/s): the approach of the flanks along the line of action,
    from the middle of the gap (docs/model.md §4, §7.3; the centre-line part is in b~, module
    docstring). c_i, s_i: cos/sin of the total angles, spin_i their rates (rad/s)."""
    ca0 = P[COS_AT]
    rb1, rb2, tau = P[RB1], P[RB2], P[TAU]
    e1, e2 = P[ECC1], P[ECC2]
    across = y[Y1] - y[Y2] + e1 * s1 - e2 * s2 - tau * (y[TX1] - y[TX2])
    d_across = y[VY1] - y[VY2] + e1 * spin1 * c1 - e2 * spin2 * c2 - tau * (y[VTX1] - y[VTX2])
    dte = across * ca0 + rb1 * y[TZ1] + rb2 * y[TZ2]
    ddte = d_across * ca0 + rb1 * y[VTZ1] + rb2 * y[VTZ2]
    return dte, ddte


@inlined
def _mesh_position(angle1, back, L, sin_a, delta, gamma, P, table, k_pairs, relief, zone):
    """Where the mesh is (docs/model.md §3.1): fills the pairs in contact.

    Drive flanks: gear 1's roll of the newest pair is ROLL_REF + angle1 + (Phi - Phi_ref),
    Phi = alpha - gamma (``delta`` = alpha - alpha_t). Back flanks (``back``) mesh along the other line of action, the
    mirror image about the centre line (Phi_b = alpha + gamma), and their contact point
    moves against the rotation: roll = ROLL_REF + BACK_PHASE - angle1 + (alpha - alpha_t)
    + gamma (docs/model.md §3.2). Symmetric teeth: the same stiffness table and reliefs.

    Returns (phase: the roll less ROLL_REF, unwrapped (rad); its direction d(phase)/d(angle1);
    gear 1 roll at the start of action for the current centre distance (rad); number of
    pairs in contact).
    """
    if back:
        phase = P[BACK_PHASE] - angle1 + delta + gamma
        direction = -1.0
    else:
        phase = angle1 + (delta - gamma)
        direction = 1.0
    roll_newest = P[ROLL_REF] + wrap_positive(phase, P[PITCH1], P[INV_PITCH1])
    roll_start = (L * sin_a - P[TIP2_REACH]) * P[INV_RB1]
    # Which tooth of gear 1 the newest pair is (pitches turned), for per-tooth data (seeded
    # faults, pitch errors). On the back flanks the count follows the back phase: a soft tooth
    # is soft there too, but which back contact is that tooth is not matched to the drive
    # side, so the pitch errors (flank offsets) act on the drive flanks only.
    # (pairs_in_contact is inlined here: numba's cache of this file must see its changes;
    # layout edited for the fault table after the per-tooth data, issue 26; then each gear's own tip
    # relief shape, length and amount, layout.RELIEF_*2, issue 27.)
    tooth_newest = math.floor(phase * P[INV_PITCH1])
    n_pairs = pairs_in_contact(roll_newest, roll_start, P, table, k_pairs, relief, zone, tooth_newest, not back)
    return phase, direction, roll_start, n_pairs


@compiled
def _constant_mesh_damping(torque1, P):
    """Constant form's mesh damping coefficient c_m = 2 zeta_m sqrt(kbar m_e) (N s/m) at
    input torque ``torque1`` (N m), from the table over |T1| (linear between its points,
    constant beyond its end; docs/model.md §7.2, layout DAMPING_*)."""
    u = abs(torque1) * P[INV_DAMPING_TORQUE_STEP]
    if u >= N_DAMPING - 1:
        return P[DAMPING_TABLE + N_DAMPING - 1]
    i = int(u)
    w = u - i
    return P[DAMPING_TABLE + i] * (1.0 - w) + P[DAMPING_TABLE + i + 1] * w


@compiled
def _torque_terms(torque1, accel1, P):
    """What a stage needs of the input torque T1 (N m) and gear 1's acceleration (rad/s^2):
    the load torque T2 (N m) and the constant form's mesh damping c_m (N s/m). Computed
    once for the RK4 stages that share them, not in each."""
    return load_torque(torque1, accel1, P), _constant_mesh_damping(torque1, P)


@compiled
def _flank_deflection(dte, ddte, backlash, dbacklash):
    """Which flanks close the gap (side +1 drive, -1 back, 0 none), the elastic deflection
    f(b~, Delta) (m) and its rate (m/s) (docs/model.md §4, dead zone of half-width b~)."""
    if dte > backlash:
        return 1.0, dte - backlash, ddte - dbacklash
    if dte < -backlash:
        return -1.0, dte + backlash, ddte + dbacklash
    return 0.0, 0.0, 0.0


@inlined
def _mesh_force(side, f, df, constant_damping, P, k_pairs, relief, zone, n_pairs, record):
    """Force law with load sharing (docs/model.md §4), flanks that only push (§7.1).

    Mesh damping (docs/model.md §7.2, layout DAMPING_*): the constant form's ``constant_damping``
    (N s/m, :func:`_torque_terms`), or the study form's xi sqrt(k~ m1 m2 / (m1 + m2)).
    Returns (F_m (N), k~ (N/m), contact case (signed, 0: no contact or flanks parting));
    without ``record`` the constant form leaves k~ 0 (a division nobody reads).
    """
    force = 0.0
    case = 0.0
    stiffness = 0.0
    elastic = side * load_sharing(side * f, k_pairs, relief, n_pairs) if side != 0.0 else 0.0
    if elastic != 0.0:
        study = P[DAMPING_FORM] == DAMPING_STUDY
        if record or study:
            stiffness = elastic / f
        if study:
            damping = P[MESH_XI] * math.sqrt(stiffness * P[MESH_MASS])
        else:
            damping = constant_damping
        force = elastic + damping * df
        if force * side > 0.0:
            case = side * contact_case(n_pairs, zone)
        else:  # the damping would pull the parting flanks together: they separate
            force = 0.0
    elif record:  # no contact: report the stiffness the mesh would have at first touch
        stiffness = small_deflection_stiffness(k_pairs, relief, n_pairs)
    return force, stiffness, case


@compiled
def _mesh_loads(force, side, sin_a, cg, sg, dL_tz1, dL_tz2, c1, c2, P):
    """Generalized mesh forces Q_k = -F_m df/dq_k, df/dq = dDelta/dq - side db~/dL dL/dq
    (docs/model.md §5, "Signs"), in the order of the coordinates x1..thz2."""
    ca0 = P[COS_AT]
    tau = P[TAU]
    fs = force * side * sin_a
    qx1 = -fs * cg
    qx2 = fs * cg
    qy1 = -force * ca0 - fs * sg
    qy2 = force * ca0 + fs * sg
    qtx1 = force * tau * ca0
    qtx2 = -qtx1
    qty1 = -fs * tau * cg  # dL/dthy1 = -tau cos(gamma)
    qty2 = -qty1
    # dDelta/dthz_i holds rb_i and the eccentric centre's motion across the centre line
    qtz1 = -force * (P[RB1] + P[ECC1] * c1 * ca0) + fs * dL_tz1
    qtz2 = -force * (P[RB2] - P[ECC2] * c2 * ca0) + fs * dL_tz2
    return qx1, qy1, qtx1, qty1, qtz1, qx2, qy2, qtx2, qty2, qtz2


@compiled
def _support_loads(y, P):
    """Bearing and rocking support forces (N, N m) on each gear, to be subtracted from Q
    (docs/model.md §5, K_i q_i + C_i dq_i/dt; diagonal supports): x1, y1, thx1, thy1, x2, ..."""
    return (P[KB1] * y[X1] + P[CB1] * y[VX1], P[KB1] * y[Y1] + P[CB1] * y[VY1],
            P[KR1] * y[TX1] + P[CR1] * y[VTX1], P[KR1] * y[TY1] + P[CR1] * y[VTY1],
            P[KB2] * y[X2] + P[CB2] * y[VX2], P[KB2] * y[Y2] + P[CB2] * y[VY2],
            P[KR2] * y[TX2] + P[CR2] * y[VTX2], P[KR2] * y[TY2] + P[CR2] * y[VTY2])


@compiled
def _gyroscopic_moments(y, spin1, spin2, P):
    """Gyroscopic moments (N m) to be subtracted from Q_thx1, Q_thy1, Q_thx2, Q_thy2 (docs/model.md §5).

    Standard rotor form: +Iz Omega dthy/dt in the thx equation, -Iz Omega dthx/dt in the thy
    equation; the study's form acts on each rocking rate like damping (with |Omega|).
    """
    gyro = P[GYRO]
    if gyro == GYRO_STANDARD:
        return (P[IZ1] * spin1 * y[VTY1], -P[IZ1] * spin1 * y[VTX1],
                P[IZ2] * spin2 * y[VTY2], -P[IZ2] * spin2 * y[VTX2])
    if gyro == GYRO_STUDY:
        return (P[IZ1] * abs(spin1) * y[VTX1], P[IZ1] * abs(spin1) * y[VTY1],
                P[IZ2] * abs(spin2) * y[VTX2], P[IZ2] * abs(spin2) * y[VTY2])
    return 0.0, 0.0, 0.0, 0.0


@compiled
def derivatives(y, angle1, rot, speed1, accel1, torque1, P, table, k_pairs, relief, zone, dydt, mesh):
    """Right-hand side dy/dt of the 20-state system; fills ``mesh`` with the mesh outputs.

    angle1, speed1, accel1: gear 1's nominal rotation (rad), speed (rad/s) and angular
    acceleration (rad/s^2); rot: see :func:`nominal_rotation` at angle1; torque1: input
    torque T1 (N m). k_pairs, relief, zone: scratch of MAX_PAIRS for the pairs in contact.
    """
    load2, constant_damping = _torque_terms(torque1, accel1, P)
    _derivatives(y, angle1, rot, 0.0, speed1, accel1, torque1, load2, constant_damping, P, table, k_pairs, relief, zone,
                 dydt, mesh, True)


@inlined
def _derivatives(y, angle1, rot, advance1, speed1, accel1, torque1, load2, constant_damping, P, table, k_pairs, relief,
                 zone, dydt, mesh, record):
    """:func:`derivatives`, compiled into each caller (a call passes some 60 words of array
    descriptors), with the torque terms given (``load2``, ``constant_damping``: see
    :func:`_torque_terms`); ``rot`` is taken at the nominal angle ``angle1 - advance1`` (rad);
    ``record`` False skips filling ``mesh`` (the inner RK4 stages, whose mesh values nobody
    reads)."""
    ratio = P[RATIO]
    e1, e2 = P[ECC1], P[ECC2]

    # Total angles, counter-clockwise: gear 2 turns clockwise at speed1 * z1/z2.
    spin1 = speed1 + y[VTZ1]
    spin2 = -speed1 * ratio + y[VTZ2]
    # rot is at the nominal angle angle1 - advance1: one rotation by the advance and the
    # vibratory angle together (the RK4 stages within a step share the step start's rot)
    c1, s1 = rotate(rot[0], rot[1], advance1 + y[TZ1])
    c2, s2 = rotate(rot[2], rot[3], y[TZ2] - advance1 * ratio)

    L, cg, sg, sin_a, delta, gamma, backlash, dbacklash, dL_tz1, dL_tz2 = _centre_geometry(
        y, c1, s1, c2, s2, spin1, spin2, P)
    dte, ddte = _transmission_error(y, c1, s1, c2, s2, spin1, spin2, P)
    side, f, df = _flank_deflection(dte, ddte, backlash, dbacklash)
    # the flanks in contact, or in the gap the nearer ones
    phase, direction, roll_start, n_pairs = _mesh_position(
        angle1, side < 0.0 or (side == 0.0 and dte < 0.0), L, sin_a, delta, gamma, P, table, k_pairs, relief, zone)
    force, stiffness, case = _mesh_force(side, f, df, constant_damping, P, k_pairs, relief, zone, n_pairs, record)
    sx1, sy1, stx1, sty1, sx2, sy2, stx2, sty2 = _support_loads(y, P)

    if record:
        mesh[OUT_FORCE] = force
        mesh[OUT_DTE] = dte
        mesh[OUT_STIFFNESS] = stiffness
        mesh[OUT_BACKLASH] = backlash
        mesh[OUT_PRESSURE] = P[ALPHA_T] + delta
        mesh[OUT_CENTER] = L
        mesh[OUT_CASE] = case
        mesh[OUT_DEFLECTION] = f
        mesh[OUT_ATE] = P[RB1] * y[TZ1] + P[RB2] * y[TZ2]
        mesh[OUT_BEARING_X1] = sx1
        mesh[OUT_BEARING_Y1] = sy1
        mesh[OUT_BEARING_X2] = sx2
        mesh[OUT_BEARING_Y2] = sy2
        mesh[MESH_PHASE] = phase
        mesh[MESH_DIRECTION] = direction
        mesh[MESH_ROLL_START] = roll_start

    # Generalized forces: mesh, input and load torques, supports, gyroscopic moments (§5).
    qx1, qy1, qtx1, qty1, qtz1, qx2, qy2, qtx2, qty2, qtz2 = _mesh_loads(
        force, side, sin_a, cg, sg, dL_tz1, dL_tz2, c1, c2, P)
    qtz1 += torque1
    qtz2 += load2
    qx1 -= sx1
    qy1 -= sy1
    qx2 -= sx2
    qy2 -= sy2
    qtx1 -= stx1
    qty1 -= sty1
    qtx2 -= stx2
    qty2 -= sty2
    gx1, gy1, gx2, gy2 = _gyroscopic_moments(y, spin1, spin2, P)
    qtx1 -= gx1
    qty1 -= gy1
    qtx2 -= gx2
    qty2 -= gy2

    # x, y, thz of each gear are coupled through the eccentric mass (§5): exact solution of
    # the 3x3 mass system (Schur complement on the diagonal lateral block).
    ddphi1 = (qtz1 + e1 * (qx1 * s1 - qy1 * c1)) * P[INV_IZ1]
    ddphi2 = (qtz2 + e2 * (qx2 * s2 - qy2 * c2)) * P[INV_IZ2]

    for i in range(NQ):
        dydt[i] = y[NQ + i]
    im1, im2 = P[INV_M1], P[INV_M2]
    dydt[VX1] = qx1 * im1 + e1 * (spin1 * spin1 * c1 + ddphi1 * s1)
    dydt[VY1] = qy1 * im1 + e1 * (spin1 * spin1 * s1 - ddphi1 * c1)
    dydt[VTX1] = qtx1 * P[INV_IR1]
    dydt[VTY1] = qty1 * P[INV_IR1]
    dydt[VTZ1] = ddphi1 - accel1  # the vibratory angle: total less the nominal acceleration
    dydt[VX2] = qx2 * im2 + e2 * (spin2 * spin2 * c2 + ddphi2 * s2)
    dydt[VY2] = qy2 * im2 + e2 * (spin2 * spin2 * s2 - ddphi2 * c2)
    dydt[VTX2] = qtx2 * P[INV_IR2]
    dydt[VTY2] = qty2 * P[INV_IR2]
    dydt[VTZ2] = ddphi2 + accel1 * ratio


@compiled
def _knot(values, segment, position, inv_spacing):
    """Input ``position`` steps into knot interval ``segment``, linear between the knots.

    Integer positions make a call over several blocks interpolate exactly as one call per
    block would; v0 + (v1 - v0) w returns v0 exactly when the knots are equal.
    """
    m = values.shape[0]
    if m == 1:
        return values[0]
    if segment >= m - 1:
        return values[m - 1]
    return values[segment] + (values[segment + 1] - values[segment]) * (position * inv_spacing)


@compiled
def _remove_rigid_rotation(y, P):
    """Project out the torsional rigid-body mode (thz1/rb1, -thz2/rb2), mass-weighted (§5).

    The mode has no stiffness, and the nominal rotation is imposed, so its position only
    accumulates round-off; removing it leaves Delta unchanged and keeps hours of online
    running from drifting.
    """
    # With weight_i = I_i / rb_i, the rigid-body coordinate is
    # r = (weight1 thz1 - weight2 thz2) / (weight1/rb1 + weight2/rb2).
    weight1, weight2, inv_mass = P[RIGID_W1], P[RIGID_W2], P[RIGID_INV_MASS]
    inv_rb1, inv_rb2 = P[INV_RB1], P[INV_RB2]
    for j1, j2 in ((TZ1, TZ2), (VTZ1, VTZ2)):  # the angles, then their rates
        r = (weight1 * y[j1] - weight2 * y[j2]) * inv_mass
        y[j1] -= r * inv_rb1
        y[j2] += r * inv_rb2


@inlined
def _advance_rotation(rot_a, d1, ratio, rot_out):
    """rot at the nominal angle advanced by d1 (rad) of gear 1 from rot_a."""
    rot_out[0], rot_out[1] = rotate(rot_a[0], rot_a[1], d1)
    rot_out[2], rot_out[3] = rotate(rot_a[2], rot_a[3], -d1 * ratio)


# Scratch layout of run_block's ``work`` (float64): the start offset of each array.
WORK_PAIR_K = 0                                # stiffness of the pairs in contact (N/m)
WORK_PAIR_RELIEF = WORK_PAIR_K + MAX_PAIRS     # their relief (m)
WORK_PAIR_ZONE = WORK_PAIR_RELIEF + MAX_PAIRS  # their relief zone codes
WORK_STAGE1 = WORK_PAIR_ZONE + MAX_PAIRS       # RK4 stage slopes k1..k4 (NSTATE each)
WORK_STAGE2 = WORK_STAGE1 + NSTATE
WORK_STAGE3 = WORK_STAGE2 + NSTATE
WORK_STAGE4 = WORK_STAGE3 + NSTATE
WORK_TRIAL = WORK_STAGE4 + NSTATE              # the state at which a stage is evaluated
WORK_LAST = WORK_TRIAL + NSTATE                # the last good state (blow-up recovery)
WORK_MESH = WORK_LAST + NSTATE                 # mesh outputs and internal mesh values
WORK_ROT = WORK_MESH + NMESH                   # cos/sin of the nominal angles: step start,
WORK_ROT_END = WORK_ROT + 4                    # step end
WORK_SIZE = WORK_ROT_END + 4                   # float64 scratch run_block needs


@inlined
def _rk4_stages(y, angle, rot, speed_a, speed_b, torque_a, torque_b, accel, load_a, damping_a, h, P, table, work):
    """One classical RK4 step of length h (s) from y (in place), its first slope f(y) given
    in work's WORK_STAGE1; returns the nominal angle at the step's end (rad).

    Speed is linear from speed_a to speed_b (rad/s) over the step, at ``accel`` (rad/s^2), so
    the nominal rotation is its exact integral; torque is linear from torque_a to torque_b
    (N m), and (load_a, damping_a) are the torque terms at torque_a (:func:`_torque_terms`).
    ``work`` is run_block's scratch, sliced here.
    """
    k_pairs = work[WORK_PAIR_K:WORK_PAIR_RELIEF]
    relief = work[WORK_PAIR_RELIEF:WORK_PAIR_ZONE]
    zone = work[WORK_PAIR_ZONE:WORK_STAGE1]
    stage1 = work[WORK_STAGE1:WORK_STAGE2]
    stage2 = work[WORK_STAGE2:WORK_STAGE3]
    stage3 = work[WORK_STAGE3:WORK_STAGE4]
    stage4 = work[WORK_STAGE4:WORK_TRIAL]
    trial = work[WORK_TRIAL:WORK_LAST]
    mesh = work[WORK_MESH:WORK_ROT]
    rot_end = work[WORK_ROT_END:WORK_SIZE]
    ratio = P[RATIO]
    speed_mid = 0.5 * (speed_a + speed_b)
    torque_mid = 0.5 * (torque_a + torque_b)
    advance_mid = 0.5 * h * speed_a + 0.125 * h * (speed_b - speed_a)
    advance_end = 0.5 * h * (speed_a + speed_b)
    _advance_rotation(rot, advance_end, ratio, rot_end)
    if torque_mid == torque_a:  # constant torque: every stage shares the torque terms
        load_mid, damping_mid = load_a, damping_a
    else:  # stages 2 and 3
        load_mid, damping_mid = _torque_terms(torque_mid, accel, P)
    if torque_b == torque_mid:
        load_b, damping_b = load_mid, damping_mid
    else:
        load_b, damping_b = _torque_terms(torque_b, accel, P)
    # the inner stages' mesh values are never read: record=False leaves ``mesh`` alone
    for i in range(NSTATE):
        trial[i] = y[i] + 0.5 * h * stage1[i]
    _derivatives(trial, angle + advance_mid, rot, advance_mid, speed_mid, accel, torque_mid, load_mid, damping_mid, P,
                 table, k_pairs, relief, zone, stage2, mesh, False)
    for i in range(NSTATE):
        trial[i] = y[i] + 0.5 * h * stage2[i]
    _derivatives(trial, angle + advance_mid, rot, advance_mid, speed_mid, accel, torque_mid, load_mid, damping_mid, P,
                 table, k_pairs, relief, zone, stage3, mesh, False)
    for i in range(NSTATE):
        trial[i] = y[i] + h * stage3[i]
    _derivatives(trial, angle + advance_end, rot, advance_end, speed_b, accel, torque_b, load_b, damping_b, P, table,
                 k_pairs, relief, zone, stage4, mesh, False)
    for i in range(NSTATE):
        y[i] += h / 6.0 * (stage1[i] + 2.0 * stage2[i] + 2.0 * stage3[i] + stage4[i])
    for i in range(4):
        rot[i] = rot_end[i]
    return angle + advance_end


@compiled
def _next_event(phase_a, phase_b, event, pitch, inv_pitch):
    """First phase in (phase_a, phase_b] congruent to ``event`` mod pitch, or NaN if none."""
    lo, hi = (phase_a, phase_b) if phase_b >= phase_a else (phase_b, phase_a)
    first = event + pitch * math.ceil((lo - event) * inv_pitch)
    if first == lo:
        first += pitch
    if first <= hi and first > lo:
        return first
    return math.nan


@compiled
def _time_to_angle(delta, speed_a, speed_b, h):
    """Time (s) after which the nominal angle has advanced ``delta``, speed linear speed_a -> speed_b over h."""
    accel = (speed_b - speed_a) / h
    if abs(accel * h) <= 1e-9 * max(abs(speed_a), 1e-300):
        return delta / speed_a
    disc = speed_a * speed_a + 2.0 * accel * delta
    root = math.sqrt(disc) if disc > 0.0 else 0.0
    if speed_a < 0.0:
        root = -root
    return 2.0 * delta / (speed_a + root)  # the stable form of (-speed_a + root) / accel


@inlined
def event_split(phase, direction, entry_event, leave_event, pitch, inv_pitch, speed_a, speed_b, dt):
    """Time (s) into a step of ``dt`` at which a tooth pair enters or leaves contact, or NaN.

    ``phase``: the phase of the flanks in contact at the step's start (rad, roll less
    ROLL_REF), which moves with the nominal rotation (``direction`` +1, drive flanks) or
    against it (-1, back flanks); a pair enters at ``entry_event`` and leaves at
    ``leave_event`` (mod ``pitch``). Events within 1e-3 dt of either end are not split (NaN).
    """
    advance = 0.5 * dt * (speed_a + speed_b)
    entry = _next_event(phase, phase + direction * advance, entry_event, pitch, inv_pitch)
    leave = _next_event(phase, phase + direction * advance, leave_event, pitch, inv_pitch)
    first = entry
    if math.isnan(first) or (not math.isnan(leave) and abs(leave - phase) < abs(first - phase)):
        first = leave
    if math.isnan(first):
        return math.nan
    split = _time_to_angle(abs(first - phase), speed_a, speed_b, dt)
    if not (split > 1e-3 * dt and split < (1.0 - 1e-3) * dt):
        return math.nan
    return split


@inlined
def _mesh_event_split(mesh, speed_a, speed_b, dt, P):
    """:func:`event_split` of the step whose start's mesh values are ``mesh``."""
    pitch = P[PITCH1]
    return event_split(mesh[MESH_PHASE], mesh[MESH_DIRECTION], mesh[MESH_ROLL_START] - P[ROLL_REF],
                       P[ROLL_END] - P[ROLL_REF] - pitch, pitch, P[INV_PITCH1], speed_a, speed_b, dt)


@inlined
def _blown_up(y, P):
    """True when the state is non-finite, or its torsional DTE or a bearing displacement
    exceeds P[BLOWUP] (m)."""
    for i in range(NSTATE):
        if not math.isfinite(y[i]):
            return True
    limit = P[BLOWUP]
    torsion = P[RB1] * y[TZ1] + P[RB2] * y[TZ2]
    if abs(torsion) > limit or abs(y[X1]) > limit or abs(y[Y1]) > limit:
        return True
    return abs(y[X2]) > limit or abs(y[Y2]) > limit


@inlined
def _step(y, angle, rot, speed_a, speed_b, torque_a, torque_b, accel, load_a, damping_a, dt, events, P, table, work):
    """One RK4 step of dt (s) from y (in place); returns the nominal angle at its end (rad).

    A tooth pair entering or leaving contact makes the stiffness jump, which RK4 only
    integrates to first order when the jump falls inside a step. With ``events``, a step that
    contains one is taken in two parts, split at the event (:func:`_mesh_event_split`), so
    the grid of steps (and of output samples) stays regular. Inputs as :func:`_rk4_stages`.
    """
    k_pairs = work[WORK_PAIR_K:WORK_PAIR_RELIEF]
    relief = work[WORK_PAIR_RELIEF:WORK_PAIR_ZONE]
    zone = work[WORK_PAIR_ZONE:WORK_STAGE1]
    stage1 = work[WORK_STAGE1:WORK_STAGE2]
    mesh = work[WORK_MESH:WORK_ROT]
    # the first slope; its mesh values tell where the flanks in contact are
    _derivatives(y, angle, rot, 0.0, speed_a, accel, torque_a, load_a, damping_a, P, table, k_pairs, relief, zone,
                 stage1, mesh, True)
    split = _mesh_event_split(mesh, speed_a, speed_b, dt, P) if events else math.nan
    if math.isnan(split):
        h, speed_e, torque_e = dt, speed_b, torque_b
    else:  # the first part ends at the event
        h = split
        speed_e = speed_a + (speed_b - speed_a) * (split / dt)
        torque_e = torque_a + (torque_b - torque_a) * (split / dt)
    angle = _rk4_stages(y, angle, rot, speed_a, speed_e, torque_a, torque_e, accel, load_a, damping_a, h, P, table,
                        work)
    if not math.isnan(split):
        angle = rest_of_step(y, angle, rot, speed_e, speed_b, torque_e, torque_b, accel, dt - split, P, table, work)
    return angle


@compiled
def rest_of_step(y, angle, rot, speed_e, speed_b, torque_e, torque_b, accel, h, P, table, work):
    """The part of a split step after its mesh event (:func:`_step`): h (s) from the event's
    state y, angle (rad), speed_e (rad/s) and torque_e (N m) to the step's end. A call, not
    compiled into the step loop: it runs twice a mesh period, and a second copy of the RK4
    stages there made the first compile take 140 s of CPU instead of 40 s."""
    load_e, damping_e = _torque_terms(torque_e, accel, P)
    _derivatives(y, angle, rot, 0.0, speed_e, accel, torque_e, load_e, damping_e, P, table,
                 work[WORK_PAIR_K:WORK_PAIR_RELIEF], work[WORK_PAIR_RELIEF:WORK_PAIR_ZONE],
                 work[WORK_PAIR_ZONE:WORK_STAGE1], work[WORK_STAGE1:WORK_STAGE2], work[WORK_MESH:WORK_ROT], False)
    return _rk4_stages(y, angle, rot, speed_e, speed_b, torque_e, torque_b, accel, load_e, damping_e, h, P, table, work)


@compiled
def _step_inputs(speed_knots, torque_knots, segment, position, spacing, inv_spacing):
    """Speed (rad/s) and torque (N m) at the start and the end of the step that starts
    ``position`` steps into knot interval ``segment``, then the interval and position of its end."""
    seg_b, pos_b = (segment, position + 1) if position + 1 < spacing else (segment + 1, 0)
    speed_a = _knot(speed_knots, segment, position, inv_spacing)
    speed_b = _knot(speed_knots, seg_b, pos_b, inv_spacing)
    torque_a = _knot(torque_knots, segment, position, inv_spacing)
    torque_b = _knot(torque_knots, seg_b, pos_b, inv_spacing)
    return speed_a, speed_b, torque_a, torque_b, seg_b, pos_b


@compiled
def _write_sample(y, angle1, rot, speed1, torque1, P, table, work, out, row):
    """Row ``row`` of ``out``: the mesh outputs of the state y at gear 1's nominal angle
    angle1 (rad, ``rot`` its rotation), speed1 (rad/s) and input torque torque1 (N m).
    The outputs do not depend on the angular acceleration: none is given."""
    mesh = work[WORK_MESH:WORK_ROT]
    derivatives(y, angle1, rot, speed1, 0.0, torque1, P, table, work[WORK_PAIR_K:WORK_PAIR_RELIEF],
                work[WORK_PAIR_RELIEF:WORK_PAIR_ZONE], work[WORK_PAIR_ZONE:WORK_STAGE1], work[WORK_TRIAL:WORK_LAST], mesh)
    for c in range(NOUT):
        out[row, c] = mesh[c]


@compiled
def run_block(y, angle1, speed_knots, torque_knots, dt, n_steps, stride, P, table, out, work, resync):
    """Advance the state ``y`` (in place) by ``n_steps`` RK4 steps of ``dt`` seconds.

    speed_knots (rad/s) and torque_knots (N m) are gear 1's speed and input torque at
    uniformly spaced steps, n_steps / (len - 1) apart (one value: constant); they are linear
    between knots, and the nominal rotation is their exact integral. The sines of the
    nominal rotation are re-evaluated exactly every ``resync`` steps (a block: one call of
    several blocks then computes exactly what one call per block computes). Every
    ``stride``-th step the mesh outputs of the new state go into a row of ``out`` (shape
    (>= n_steps // stride, NOUT)); ``work`` is float64 scratch of WORK_SIZE. Steps that
    hold a mesh event are split there (:func:`_step`).

    Returns (status, steps_done, rows_written, angle1): STATUS_OK, or STATUS_BLOWUP when the
    state became non-finite or its DTE or a displacement exceeded P[BLOWUP]; then ``y``
    holds the last good state and angle1 its nominal angle.
    """
    last = work[WORK_LAST:WORK_MESH]
    rot = work[WORK_ROT:WORK_ROT_END]
    wrap = P[WRAP1]
    inv_wrap = 1.0 / wrap
    n_knots = max(speed_knots.shape[0], torque_knots.shape[0])
    spacing = n_steps // (n_knots - 1) if n_knots > 1 else n_steps
    inv_spacing = 1.0 / spacing
    inv_dt = 1.0 / dt
    events = P[K_CONST] <= 0.0  # a constant mesh stiffness has no events
    rows = 0
    nominal_rotation(angle1, P, rot)
    segment, position = 0, 0  # knot interval and steps into it, kept without integer division
    to_resync, to_sample = resync, stride  # steps left until the next resync, the next sample
    torque_terms_at = (math.nan, math.nan)  # (torque, acceleration) of load_a, damping_a
    load_a, damping_a = 0.0, 0.0
    for step in range(n_steps):
        speed_a, speed_b, torque_a, torque_b, segment, position = _step_inputs(
            speed_knots, torque_knots, segment, position, spacing, inv_spacing)
        for i in range(NSTATE):
            last[i] = y[i]
        accel = (speed_b - speed_a) * inv_dt
        if torque_a != torque_terms_at[0] or accel != torque_terms_at[1]:  # steady: as the step before
            torque_terms_at = (torque_a, accel)
            load_a, damping_a = _torque_terms(torque_a, accel, P)
        angle = _step(y, angle1, rot, speed_a, speed_b, torque_a, torque_b, accel, load_a, damping_a, dt, events, P,
                      table, work)
        _remove_rigid_rotation(y, P)
        if _blown_up(y, P):
            for i in range(NSTATE):
                y[i] = last[i]
            return STATUS_BLOWUP, step, rows, angle1

        angle1 = wrap_positive(angle, wrap, inv_wrap)
        to_resync -= 1
        if to_resync == 0 or angle1 != angle:
            nominal_rotation(angle1, P, rot)
        if to_resync == 0:
            to_resync = resync
        to_sample -= 1
        if to_sample == 0:
            to_sample = stride
            if rows < out.shape[0]:
                _write_sample(y, angle1, rot, speed_b, torque_b, P, table, work, out, rows)
                rows += 1
    return STATUS_OK, n_steps, rows, angle1
