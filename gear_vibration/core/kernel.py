"""Compiled 10-DOF lateral-torsional-rocking gear pair dynamics and its RK4 block stepper.

The equations are MODEL.md §5 with the sign conventions of ``layout``. The mesh enters
through one potential, V = 1/2 k~ f(b~, Delta)^2, and every mesh force projection is its
gradient, Q_k = -F_m df/dq_k (MODEL.md §5, "Signs"):

* Delta = (y1 - y2) cos(alpha_t) + rb1 thz1 + rb2 thz2
          + tau [(thy1 - thy2) sin(alpha_t) - (thx1 - thx2) cos(alpha_t)],
  the approach of the flanks along the line of action from the middle of the gap;
* the motion along the centre line enters through the dynamic centre distance L, hence the
  dynamic backlash b~(L) (MODEL.md §2), with db~/dL = sin(alpha): a separation of the
  centres opens the gap on both flanks, and the mesh force pushes the centres apart on
  either flank. MODEL.md's Delta also holds (x1 - x2) sin(Phi); with b~(L) that would count
  the centre-line motion twice and pull the centres together in back-side contact, so it
  is left out here (README, model section).

The kernel imports nothing but numba and math, allocates nothing in its step loop
and is driven through :func:`run_block`.
"""

import math

from numba import njit

from .layout import (
    ACOS_C1, ACOS_C2, ACOS_C3, ALPHA_REF, ALPHA_T, BACKLASH, BLOWUP, CB1, CB2, CD, COS_AT, COS_REF,
    CR1, CR2, ECC1, ECC2, GYRO, INV_ALPHA_T, INV_IR1, INV_IR2, INV_IZ1, INV_IZ2, INV_M1, INV_M2,
    INV_PITCH1, INV_RB1, INV_RB2, IZ1, IZ2, KB1, KB2, KR1, KR2, K_CONST, MESH_MASS, MESH_ROLL_START,
    MESH_SHIFT, MESH_XI, NMESH, NOUT, NSTATE, OUT_BACKLASH, OUT_CASE, OUT_CENTER, OUT_DEFLECTION,
    OUT_DTE, OUT_FORCE, OUT_PRESSURE, OUT_STIFFNESS, PITCH1, PSI1, PSI2, RATIO, RB1, RB2,
    RIGID_INV_MASS, RIGID_W1, RIGID_W2, ROLL_END, ROLL_REF, SIN_AT, STATUS_BLOWUP, STATUS_OK, TAU,
    TIP2_REACH, WRAP1,
)
from .mesh import (
    MAX_PAIRS, contact_case, load_sharing, pairs_in_contact, small_deflection_stiffness,
    wrap_positive,
)


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
def load_torque(torque1, accel1, P):
    """Load torque T2 (N m) that leaves the torsional rigid-body mode undriven (MODEL.md §5).

    T2 = (T1 - Iz1 dOmega1/dt) rb2/rb1 - Iz2 dOmega2/dt, with dOmega2/dt = dOmega1/dt z1/z2.
    """
    return (torque1 - P[IZ1] * accel1) * P[RB2] / P[RB1] - P[IZ2] * accel1 * P[RATIO]


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
def _rotate(c, s, d):
    """(cos, sin) of (a + d) from those of a; a series for the small d of one RK4 stage."""
    if abs(d) < 0.05:
        # Taylor series to d^8 (cos) and d^9 (sin): error < 1e-16 for |d| < 0.05.
        d2 = d * d
        cd = 1.0 + d2 * (-0.5 + d2 * (1.0 / 24.0 + d2 * (-1.0 / 720.0 + d2 * (1.0 / 40320.0))))
        sd = d * (1.0 + d2 * (-1.0 / 6.0 + d2 * (1.0 / 120.0 + d2 * (-1.0 / 5040.0 + d2 * (1.0 / 362880.0)))))
    else:
        cd, sd = math.cos(d), math.sin(d)
    return c * cd - s * sd, s * cd + c * sd


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
def _acos_near(c, P):
    """acos(c) by its cubic Taylor series about COS_REF (error ~ d^4, below 1e-12 rad for
    the centre distance changes of a running pair); exact acos when far from it."""
    d = c - P[COS_REF]
    if abs(d) > 1e-3:
        return math.acos(c)
    return P[ALPHA_REF] - d * (P[ACOS_C1] + d * (P[ACOS_C2] + d * P[ACOS_C3]))


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
def _atan_small(t):
    """atan(t), by its series for the tiny centre-line angles of a running pair."""
    if abs(t) > 1e-3:
        return math.atan(t)
    t2 = t * t
    return t * (1.0 + t2 * (-1.0 / 3.0 + t2 * (1.0 / 5.0 - t2 * (1.0 / 7.0))))


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False)
def nominal_rotation(angle1, P, rot):
    """rot = [cos, sin] of gear 1's and gear 2's nominal angle plus eccentricity phase."""
    a1 = angle1 + P[PSI1]
    a2 = -angle1 * P[RATIO] + P[PSI2]
    rot[0], rot[1] = math.cos(a1), math.sin(a1)
    rot[2], rot[3] = math.cos(a2), math.sin(a2)


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False)
def derivatives(y, angle1, rot, speed1, accel1, torque1, P, table, k, relief, zone, dydt, mesh):
    """Right-hand side dy/dt of the 20-state system; fills ``mesh`` with the mesh outputs.

    angle1, speed1, accel1: gear 1's nominal rotation (rad), speed (rad/s) and angular
    acceleration (rad/s^2); rot: see :func:`nominal_rotation` at angle1; torque1: input
    torque T1 (N m).
    """
    x1, y1, tx1, ty1, tz1 = y[0], y[1], y[2], y[3], y[4]
    x2, y2, tx2, ty2, tz2 = y[5], y[6], y[7], y[8], y[9]
    vx1, vy1, vtx1, vty1, vtz1 = y[10], y[11], y[12], y[13], y[14]
    vx2, vy2, vtx2, vty2, vtz2 = y[15], y[16], y[17], y[18], y[19]

    ratio = P[RATIO]
    e1, e2 = P[ECC1], P[ECC2]
    rb1, rb2 = P[RB1], P[RB2]
    rbsum = rb1 + rb2
    tau = P[TAU]

    # Total angles, counter-clockwise: gear 2 turns clockwise at speed1 * z1/z2.
    w1 = speed1 + vtz1
    w2 = -speed1 * ratio + vtz2
    c1, s1 = _rotate(rot[0], rot[1], tz1)
    c2, s2 = _rotate(rot[2], rot[3], tz2)

    # Geometric centres: dynamic centre distance, pressure angle, position angle, backlash.
    u = P[CD] + x2 - x1 + e2 * c2 - e1 * c1
    v = y2 - y1 + e2 * s2 - e1 * s1
    du = vx2 - vx1 - e2 * w2 * s2 + e1 * w1 * s1
    dv = vy2 - vy1 + e2 * w2 * c2 - e1 * w1 * c1
    L = math.sqrt(u * u + v * v)
    inv_L = 1.0 / L
    cg, sg = u * inv_L, v * inv_L
    cos_a = rbsum * inv_L
    if cos_a >= 1.0:  # centres closer than rb1 + rb2: no involute action exists
        cos_a = 1.0 - 1e-12
    sin_a = math.sqrt(1.0 - cos_a * cos_a)
    alpha = _acos_near(cos_a, P)
    backlash = P[BACKLASH] + rbsum * (sin_a / cos_a - alpha - P[INV_ALPHA_T])
    dL = cg * du + sg * dv
    dbacklash = sin_a * dL
    gamma = _atan_small(v / u)
    # dL/dthz_i through the eccentric geometric centres
    dL_tz1 = e1 * (cg * s1 - sg * c1)
    dL_tz2 = e2 * (sg * c2 - cg * s2)

    ca0, sa0 = P[COS_AT], P[SIN_AT]
    dte = (y1 - y2) * ca0 + rb1 * tz1 + rb2 * tz2 + tau * ((ty1 - ty2) * sa0 - (tx1 - tx2) * ca0)
    ddte = (vy1 - vy2) * ca0 + rb1 * vtz1 + rb2 * vtz2 + tau * ((vty1 - vty2) * sa0 - (vtx1 - vtx2) * ca0)

    # Mesh position: nominal rotation plus the roll shift of the moving line of action,
    # Phi - Phi_ref with Phi = alpha - gamma.
    shift = (alpha - P[ALPHA_T]) - gamma
    roll_newest = P[ROLL_REF] + wrap_positive(angle1 + shift, P[PITCH1], P[INV_PITCH1])
    roll_start = (L * sin_a - P[TIP2_REACH]) * P[INV_RB1]
    tooth_newest = math.floor((angle1 + shift) * P[INV_PITCH1])  # which tooth of gear 1 (per-tooth faults)
    n = pairs_in_contact(roll_newest, roll_start, P, table, k, relief, zone, tooth_newest)

    # Dead-zone force law with load sharing (MODEL.md §4).
    side = 0.0
    f = 0.0
    df = 0.0
    if dte > backlash:
        side = 1.0
        f = dte - backlash
        df = ddte - dbacklash
    elif dte < -backlash:
        side = -1.0
        f = dte + backlash
        df = ddte + dbacklash
    force = 0.0
    case = 0.0
    elastic = side * load_sharing(side * f, k, relief, n) if side != 0.0 else 0.0
    if elastic != 0.0:
        stiffness = elastic / f
        damping = P[MESH_XI] * math.sqrt(stiffness * P[MESH_MASS])
        force = elastic + damping * df
        case = side * contact_case(n, zone)
    else:  # no contact: report the stiffness the mesh would have at first touch
        stiffness = small_deflection_stiffness(k, relief, n)

    mesh[OUT_FORCE] = force
    mesh[OUT_DTE] = dte
    mesh[OUT_STIFFNESS] = stiffness
    mesh[OUT_BACKLASH] = backlash
    mesh[OUT_PRESSURE] = alpha
    mesh[OUT_CENTER] = L
    mesh[OUT_CASE] = case
    mesh[OUT_DEFLECTION] = f
    mesh[MESH_SHIFT] = shift
    mesh[MESH_ROLL_START] = roll_start

    # Generalized mesh forces -F df/dq (df/dq = dDelta/dq - side db~/dL dL/dq).
    fs = force * side * sin_a
    qx1 = -fs * cg
    qx2 = fs * cg
    qy1 = -force * ca0 - fs * sg
    qy2 = force * ca0 + fs * sg
    qtx1 = force * tau * ca0
    qtx2 = -qtx1
    qty1 = -force * tau * sa0
    qty2 = -qty1
    qtz1 = -force * rb1 + fs * dL_tz1 + torque1
    qtz2 = -force * rb2 + fs * dL_tz2 + load_torque(torque1, accel1, P)

    # Supports.
    qx1 -= P[KB1] * x1 + P[CB1] * vx1
    qy1 -= P[KB1] * y1 + P[CB1] * vy1
    qx2 -= P[KB2] * x2 + P[CB2] * vx2
    qy2 -= P[KB2] * y2 + P[CB2] * vy2
    qtx1 -= P[KR1] * tx1 + P[CR1] * vtx1
    qty1 -= P[KR1] * ty1 + P[CR1] * vty1
    qtx2 -= P[KR2] * tx2 + P[CR2] * vtx2
    qty2 -= P[KR2] * ty2 + P[CR2] * vty2

    # Gyroscopic moments: standard rotor form couples the rocking rates; the study's form
    # acts on each rate like damping (with the spin magnitude).
    gyro = P[GYRO]
    if gyro == 1.0:
        qtx1 -= P[IZ1] * w1 * vty1
        qty1 += P[IZ1] * w1 * vtx1
        qtx2 -= P[IZ2] * w2 * vty2
        qty2 += P[IZ2] * w2 * vtx2
    elif gyro == 2.0:
        qtx1 -= P[IZ1] * abs(w1) * vtx1
        qty1 -= P[IZ1] * abs(w1) * vty1
        qtx2 -= P[IZ2] * abs(w2) * vtx2
        qty2 -= P[IZ2] * abs(w2) * vty2

    # x, y, thz of each gear are coupled through the eccentric mass: exact solution of the
    # 3x3 mass system (Schur complement on the diagonal lateral block).
    acc_n1 = accel1
    acc_n2 = -accel1 * ratio
    ddphi1 = (qtz1 + e1 * (qx1 * s1 - qy1 * c1)) * P[INV_IZ1]
    ddphi2 = (qtz2 + e2 * (qx2 * s2 - qy2 * c2)) * P[INV_IZ2]

    for i in range(10):
        dydt[i] = y[10 + i]
    im1, im2 = P[INV_M1], P[INV_M2]
    dydt[10] = qx1 * im1 + e1 * (w1 * w1 * c1 + ddphi1 * s1)
    dydt[11] = qy1 * im1 + e1 * (w1 * w1 * s1 - ddphi1 * c1)
    dydt[12] = qtx1 * P[INV_IR1]
    dydt[13] = qty1 * P[INV_IR1]
    dydt[14] = ddphi1 - acc_n1
    dydt[15] = qx2 * im2 + e2 * (w2 * w2 * c2 + ddphi2 * s2)
    dydt[16] = qy2 * im2 + e2 * (w2 * w2 * s2 - ddphi2 * c2)
    dydt[17] = qtx2 * P[INV_IR2]
    dydt[18] = qty2 * P[INV_IR2]
    dydt[19] = ddphi2 - acc_n2


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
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


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
def _remove_rigid_rotation(y, P):
    """Project out the torsional rigid-body mode (thz1/rb1, -thz2/rb2), mass-weighted.

    The mode has no stiffness, and the nominal rotation is imposed, so its position only
    accumulates round-off; removing it leaves Delta unchanged and keeps hours of online
    running from drifting.
    """
    # With w_i = I_i / rb_i, the rigid-body coordinate is r = (w1 thz1 - w2 thz2) / (w1/rb1 + w2/rb2).
    w1, w2, inv_mass = P[RIGID_W1], P[RIGID_W2], P[RIGID_INV_MASS]
    inv_rb1, inv_rb2 = P[INV_RB1], P[INV_RB2]
    for j in (4, 14):
        r = (w1 * y[j] - w2 * y[j + 5]) * inv_mass
        y[j] -= r * inv_rb1
        y[j + 5] += r * inv_rb2


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
def _advance_rotation(rot_a, d1, ratio, rot_out):
    """rot at the nominal angle advanced by d1 (rad) of gear 1 from rot_a."""
    rot_out[0], rot_out[1] = _rotate(rot_a[0], rot_a[1], d1)
    rot_out[2], rot_out[3] = _rotate(rot_a[2], rot_a[3], -d1 * ratio)


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False)
def _rk4(y, angle, rot, w0, w1, t0, t1, h, k1, P, table, ws):
    """One classical RK4 step of length h (s) from y (in place), k1 = f(y) given.

    Speed is linear from w0 to w1 over the step (so the nominal rotation is its exact
    integral) and torque from t0 to t1. ``ws`` is scratch (see run_block).
    """
    k, relief, zone = ws[0], ws[1], ws[2]
    k2, k3, k4, tmp, mesh = ws[3], ws[4], ws[5], ws[6], ws[7]
    rot_m, rot_b = ws[8], ws[9]
    ratio = P[RATIO]
    acc = (w1 - w0) / h
    w_m = 0.5 * (w0 + w1)
    t_m = 0.5 * (t0 + t1)
    d_m = 0.5 * h * w0 + 0.125 * h * (w1 - w0)
    d_b = 0.5 * h * (w0 + w1)
    _advance_rotation(rot, d_m, ratio, rot_m)
    _advance_rotation(rot, d_b, ratio, rot_b)
    n = y.shape[0]
    for i in range(n):
        tmp[i] = y[i] + 0.5 * h * k1[i]
    derivatives(tmp, angle + d_m, rot_m, w_m, acc, t_m, P, table, k, relief, zone, k2, mesh)
    for i in range(n):
        tmp[i] = y[i] + 0.5 * h * k2[i]
    derivatives(tmp, angle + d_m, rot_m, w_m, acc, t_m, P, table, k, relief, zone, k3, mesh)
    for i in range(n):
        tmp[i] = y[i] + h * k3[i]
    derivatives(tmp, angle + d_b, rot_b, w1, acc, t1, P, table, k, relief, zone, k4, mesh)
    for i in range(n):
        y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    for i in range(4):
        rot[i] = rot_b[i]
    return angle + d_b


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
def _next_event(phase_a, phase_b, event, pitch, inv_pitch):
    """First phase in (phase_a, phase_b] congruent to ``event`` mod pitch, or NaN if none."""
    lo, hi = (phase_a, phase_b) if phase_b >= phase_a else (phase_b, phase_a)
    first = event + pitch * math.ceil((lo - event) * inv_pitch)
    if first == lo:
        first += pitch
    if first <= hi and first > lo:
        return first
    return math.nan


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False, inline="always")
def _time_to_angle(delta, w0, w1, h):
    """Time (s) after which the nominal angle has advanced ``delta``, speed linear w0 -> w1 over h."""
    acc = (w1 - w0) / h
    if abs(acc * h) <= 1e-9 * max(abs(w0), 1e-300):
        return delta / w0
    disc = w0 * w0 + 2.0 * acc * delta
    root = math.sqrt(disc) if disc > 0.0 else 0.0
    if w0 < 0.0:
        root = -root
    return 2.0 * delta / (w0 + root)  # the stable form of (-w0 + root) / acc


WORK_SIZE = 3 * MAX_PAIRS + 6 * NSTATE + NMESH + 12  # float64 scratch run_block needs


@njit(cache=True, nogil=True, error_model="numpy", _nrt=False)
def run_block(y, angle1, speed_knots, torque_knots, dt, n_steps, stride, P, table, out, work, resync):
    """Advance the state ``y`` (in place) by ``n_steps`` RK4 steps of ``dt`` seconds.

    speed_knots (rad/s) and torque_knots (N m) are gear 1's speed and input torque at
    uniformly spaced steps, n_steps / (len - 1) apart (one value: constant); they are linear
    between knots, and the nominal rotation is their exact integral. The sines of the
    nominal rotation are re-evaluated exactly every ``resync`` steps (a block: one call of
    several blocks then computes exactly what one call per block computes). Every ``stride``-th step the mesh outputs of
    the new state go into a row of ``out`` (shape (>= n_steps // stride, NOUT)); ``work``
    is float64 scratch of WORK_SIZE.

    Mesh events: a tooth pair entering or leaving contact makes the stiffness jump, which
    RK4 only integrates to first order when the jump falls inside a step. A step that
    contains one is split at the event (located from the nominal rotation and the line of
    action's current shift), so the grid of output samples stays regular.

    Returns (status, steps_done, rows_written, angle1): STATUS_OK, or STATUS_BLOWUP when the
    state became non-finite or its DTE or a displacement exceeded P[BLOWUP]; then ``y``
    holds the last good state and angle1 its nominal angle.
    """
    k = work[0:MAX_PAIRS]
    relief = work[MAX_PAIRS:2 * MAX_PAIRS]
    zone = work[2 * MAX_PAIRS:3 * MAX_PAIRS]
    b = 3 * MAX_PAIRS
    k1 = work[b:b + NSTATE]
    k2 = work[b + NSTATE:b + 2 * NSTATE]
    k3 = work[b + 2 * NSTATE:b + 3 * NSTATE]
    k4 = work[b + 3 * NSTATE:b + 4 * NSTATE]
    tmp = work[b + 4 * NSTATE:b + 5 * NSTATE]
    last = work[b + 5 * NSTATE:b + 6 * NSTATE]
    b += 6 * NSTATE
    mesh = work[b:b + NMESH]
    rot = work[b + NMESH:b + NMESH + 4]
    rot_m = work[b + NMESH + 4:b + NMESH + 8]
    rot_b = work[b + NMESH + 8:b + NMESH + 12]
    ws = (k, relief, zone, k2, k3, k4, tmp, mesh, rot_m, rot_b)
    limit = P[BLOWUP]
    wrap = P[WRAP1]
    inv_wrap = 1.0 / wrap
    pitch = P[PITCH1]
    inv_pitch = P[INV_PITCH1]
    n_knots = max(speed_knots.shape[0], torque_knots.shape[0])
    spacing = n_steps // (n_knots - 1) if n_knots > 1 else n_steps
    inv_spacing = 1.0 / spacing
    inv_dt = 1.0 / dt
    exit_phase = P[ROLL_END] - P[ROLL_REF] - pitch
    events = P[K_CONST] <= 0.0
    rb1, rb2 = P[RB1], P[RB2]
    rows = 0
    pending = False
    nominal_rotation(angle1, P, rot)
    seg_a, pos_a = 0, 0  # knot interval and steps into it, kept without integer division
    for step in range(n_steps):
        seg_b, pos_b = (seg_a, pos_a + 1) if pos_a + 1 < spacing else (seg_a + 1, 0)
        w_a = _knot(speed_knots, seg_a, pos_a, inv_spacing)
        w_b = _knot(speed_knots, seg_b, pos_b, inv_spacing)
        t_a = _knot(torque_knots, seg_a, pos_a, inv_spacing)
        t_b = _knot(torque_knots, seg_b, pos_b, inv_spacing)
        seg_a, pos_a = seg_b, pos_b
        for i in range(NSTATE):
            last[i] = y[i]
        acc = (w_b - w_a) * inv_dt
        derivatives(y, angle1, rot, w_a, acc, t_a, P, table, k, relief, zone, k1, mesh)
        if pending:
            for c in range(NOUT):
                out[rows, c] = mesh[c]
            rows += 1
            pending = False

        split = math.nan
        if events:
            phase = angle1 + mesh[MESH_SHIFT]
            advance = 0.5 * dt * (w_a + w_b)
            entry = _next_event(phase, phase + advance, mesh[MESH_ROLL_START] - P[ROLL_REF], pitch, inv_pitch)
            leave = _next_event(phase, phase + advance, exit_phase, pitch, inv_pitch)
            first = entry
            if math.isnan(first) or (not math.isnan(leave) and abs(leave - phase) < abs(first - phase)):
                first = leave
            if not math.isnan(first):
                split = _time_to_angle(first - phase, w_a, w_b, dt)
                if not (split > 1e-3 * dt and split < (1.0 - 1e-3) * dt):
                    split = math.nan
        if math.isnan(split):
            angle = _rk4(y, angle1, rot, w_a, w_b, t_a, t_b, dt, k1, P, table, ws)
        else:
            frac = split / dt
            w_s = w_a + (w_b - w_a) * frac
            t_s = t_a + (t_b - t_a) * frac
            angle = _rk4(y, angle1, rot, w_a, w_s, t_a, t_s, split, k1, P, table, ws)
            derivatives(y, angle, rot, w_s, acc, t_s, P, table, k, relief, zone, k1, mesh)
            angle = _rk4(y, angle, rot, w_s, w_b, t_s, t_b, dt - split, k1, P, table, ws)
        _remove_rigid_rotation(y, P)

        total = 0.0
        for i in range(NSTATE):
            total += y[i]
        bad = not math.isfinite(total)  # a NaN or inf anywhere makes the sum non-finite
        torsion = rb1 * y[4] + rb2 * y[9]
        if abs(torsion) > limit or abs(y[0]) > limit or abs(y[1]) > limit:
            bad = True
        if abs(y[5]) > limit or abs(y[6]) > limit:
            bad = True
        if bad:
            for i in range(NSTATE):
                y[i] = last[i]
            return STATUS_BLOWUP, step, rows, angle1

        angle1 = wrap_positive(angle, wrap, inv_wrap)
        if (step + 1) % resync == 0 or angle1 != angle:
            nominal_rotation(angle1, P, rot)

        # A sample is due: the next step's first stage evaluates the mesh at this very state
        # (outputs do not depend on the input rates), so it is written from there.
        pending = (step + 1) % stride == 0 and rows < out.shape[0]
    if pending:
        derivatives(y, angle1, rot, speed_knots[-1], 0.0, torque_knots[-1], P, table, k, relief, zone, tmp, mesh)
        for c in range(NOUT):
            out[rows, c] = mesh[c]
        rows += 1
    return STATUS_OK, n_steps, rows, angle1
