"""Lane-batched kernel: LANES independent gear pairs or operating points stepped in lockstep.

The same dynamics as :mod:`.kernel` (docs/model.md §5), each lane with its own state, nominal
angle, speed and torque knots, step length, parameter vector, per-tooth data and stiffness
table, laid out so that LLVM vectorizes across the lanes: every per-lane array is flat with
the lane innermost (row r of lane l at r * LANES + l, LANES a compile-time constant), and the
right-hand side of one stage is three loops over the lanes whose bodies are straight-line
code: the geometry up to each candidate pair's place in the stiffness table, the loads at
those places (the table, the tooth data), and the forces (:func:`rhs_lanes`; why three: the
comment at ``S_ROLL_NEWEST``). The kernel's branches become selects there (:func:`select`):
the candidate pairs j = 0 and 1 of kernel.pairs_in_contact are always evaluated, with a
mask for those in contact (j = -1, a pair entering early while the centres are closer than
nominal, and j = 2, at a contact ratio of 2 or more, flag the lane for the pass over all four);
relief zones, the flank in contact (backlash), the damping and gyroscopic forms and the
stiffness table's ends are selects. The machine code of the geometry and force loops is AVX2
(4 doubles a ymm register, fused multiply-adds); benchmarks/bench_lanes.py --asm counts it.
The step's bookkeeping (the inner stages' inputs, the event split, the rigid rotation, the
blow-up check, the angle's wrap) is lane loops of selects too; what is left scalar is
counters and what rarely happens.

Three of the kernel's branches call libm (the rotation of a large angle, the centre-line
angle beyond 1e-3 rad, the dynamic backlash beyond its series' reach); a call stops the
loop from vectorizing. The lane loop takes the series and flags the lane; the flagged
lanes (none in a running pair) are evaluated again, one by one, by the same code with the
exact branches (:func:`_rhs_exact`). Every lane computes the single-pair kernel's
expressions in its order; LLVM fuses a * b + c * d into one multiply-add on either product
and decides differently here than there, so the two agree to rounding, not bit for bit
(test/test_lanes.py).

Mesh events: a lane whose step holds one takes its first part up to the event with the
other lanes (each lane its own step length h_l), and the part after the event alone, by the
single-pair kernel's own code on the lane's parameter vector (:func:`_rest_of_step_lane`).

Imports nothing but numba, math and the core modules; reads P only by layout's names.
"""

import math

from numba import njit, types
from numba.extending import intrinsic
from numba.core.cpu import CPUTargetOptions
from numba.core.options import TargetOptions

from .jit import _OPTIONS, compiled, inlined
from .kernel import WORK_SIZE, nominal_rotation, rest_of_step, rotate
from .layout import (
    ALPHA_T, BACKLASH, BACK_PHASE, BLOWUP, CB1, CB2, CD, COS_AT, CR1, CR2, DAMPING_FORM, DAMPING_STUDY,
    DAMPING_TABLE, ECC1, ECC2, GYRO, GYRO_STANDARD, GYRO_STUDY, INV_DAMPING_TORQUE_STEP, INV_IR1, INV_IR2, INV_IZ1,
    INV_IZ2, INV_M1, INV_M2, INV_PITCH1, INV_RB1, INV_RB2, INV_TABLE_DROLL, IZ1, IZ2, KB1, KB2, KR1, KR2, K_CONST,
    MESH_DIRECTION, MESH_MASS, MESH_PHASE, MESH_ROLL_START, MESH_XI, NMESH, NOUT, NQ, NSTATE, N_DAMPING, N_STRETCH_TERMS,
    OUT_ATE, OUT_BACKLASH, OUT_BEARING_X1, OUT_BEARING_X2, OUT_BEARING_Y1, OUT_BEARING_Y2, OUT_CASE, OUT_CENTER,
    OUT_DEFLECTION, OUT_DTE, OUT_FORCE, OUT_PRESSURE, OUT_STIFFNESS, PITCH1, PSI1, PSI2, RATIO, RB1, RB2,
    RELIEF_LEN, RELIEF_SLOPE, RIGID_INV_MASS, RIGID_W1, RIGID_W2, ROLL_END, ROLL_REF, SIN_AT, STATUS_BLOWUP,
    STATUS_OK, STRETCH_SERIES, STRETCH_SERIES_REACH, TABLE_ROLL0, TAU, TIP2_REACH, TOOTH_FACTORS, TX1, TX2, TY1,
    TY2, TZ1, TZ2, VTX1, VTX2, VTY1, VTY2, VTZ1, VTZ2, VX1, VX2, VY1, VY2, WRAP1, X1, X2, Y1, Y2,
)

# The lane loops read several parameter and table rows at indices computed per lane (the
# stiffness table, the tooth factors), whose addresses LLVM cannot bound: it vectorizes such a
# loop only when told that the arrays it writes overlap none it reads. Numba has that flag
# (its parallel loops set it) but does not expose it to @njit; this names it. Every caller of a
# ``vectorized`` function passes output arrays that share no element with the inputs.
if not hasattr(CPUTargetOptions, "noalias"):
    CPUTargetOptions.noalias = TargetOptions.Mapping("noalias")
vectorized = njit(**_OPTIONS, noalias=True)
# The step's small lane loops, called once or a few times a lockstep step, are inlined by LLVM
# (its alwaysinline: numba's forceinline option), not by numba: numba's ``inline`` copies the
# callee's IR into the caller, where its arrays are slices of the caller's and the noalias of
# its arguments is lost; LLVM's inliner keeps it, as scopes. A call passes every array as a
# descriptor of seven words, pushed on the stack: the calls of the step's bookkeeping took
# about a tenth of a lockstep step (a step 1.03-1.12 times as fast inlined, six runs of
# persistent processes taking turns). rhs_lanes stays a call: five copies of it did not fit the
# instruction cache (a step 0.98 times as fast).
vectorized_inline = njit(**_OPTIONS, noalias=True, forceinline=True)
compiled_inline = njit(**_OPTIONS, forceinline=True)

# Lanes per batch, a compile-time constant: every per-lane array is flat, row r of lane l at
# r * LANES + l, so LLVM knows that two rows never overlap (with the row length a run-time
# value it wanted hundreds of overlap checks and did not vectorize). Four doubles fill one
# AVX2 register; eight keep two in flight, which the long dependency chains of a stage need.
LANES = 8

# Per-lane inputs of one right-hand side evaluation: rows of a flat (N_INPUTS, LANES) array.
IN_ANGLE = 0    # gear 1 nominal angle (rad)
IN_ADVANCE = 1  # nominal advance since the step start, at which ``rot`` is taken (rad)
IN_SPEED = 2    # gear 1 speed (rad/s)
IN_ACCEL = 3    # its angular acceleration (rad/s^2)
IN_TORQUE = 4   # input torque T1 (N m)
IN_LOAD = 5     # load torque T2 (N m), kernel._torque_terms
IN_DAMPING = 6  # constant form's mesh damping c_m (N s/m)
N_INPUTS = 7

# Rows of the per-lane step scalars (a flat (N_STEP, LANES) array).
ST_SPEED_A, ST_SPEED_B, ST_TORQUE_A, ST_TORQUE_B, ST_ACCEL, ST_H, ST_SPLIT, ST_SPEED_E, ST_TORQUE_E, \
    ST_ANGLE = range(10)
N_STEP = 10

# Per-lane integer counters (an (N_COUNTERS, LANES) int64 array), kept between calls of run_lanes.
C_ACTIVE = 0    # 1: the lane is stepping a block; 0: parked (finished, blown up or empty)
C_DONE = 1      # steps of its block done
C_STEPS = 2     # steps of its block
C_STRIDE = 3    # a sample every C_STRIDE steps
C_ROWS = 4      # rows written
C_SEGMENT = 5   # knot interval and steps into it
C_POSITION = 6
C_RESYNC = 7    # steps left until the nominal rotation is evaluated exactly
C_SAMPLE = 8    # steps left until the next sample
C_STATUS = 9    # STATUS_OK or STATUS_BLOWUP
C_FRESH = 10    # 1: the block has not started (run_lanes initializes it)
C_PENDING = 11  # row + 1 of a sample the next first slope writes (0: none)
C_SPACING = 12  # steps between the block's knots
N_COUNTERS = 13


# -- the right-hand side, one lane ------------------------------------------------------------------------------

@intrinsic
def select(typingctx, cond, a, b):
    """``a if cond else b`` (float64) as one LLVM select: both sides are evaluated, no branch,
    which a lane loop needs to vectorize (a Python conditional becomes control flow that
    LLVM does not always turn back into a select, e.g. when a load sits in one arm)."""
    sig = types.float64(cond, a, b)

    def codegen(context, builder, signature, args):
        c, x, y = args
        c = context.cast(builder, c, signature.args[0], types.boolean)
        x = context.cast(builder, x, signature.args[1], types.float64)
        y = context.cast(builder, y, signature.args[2], types.float64)
        return builder.select(c, x, y)

    return sig, codegen


@intrinsic
def floor(typingctx, x):
    """math.floor(x) as a double (LLVM's floor, one vroundpd for four lanes). Numba's math.floor
    returns an int64, and AVX2 has no packed conversion of int64 back to double: each use made
    LLVM take the lane loop apart into scalar code."""
    sig = types.float64(types.float64)

    def codegen(context, builder, signature, args):
        double = context.get_value_type(types.float64)
        return builder.call(builder.module.declare_intrinsic("llvm.floor", [double]), args)

    return sig, codegen


@inlined
def _rotate_lane(c, s, d, exact):
    """kernel.rotate: (cos, sin) of (a + d) from those of a, and whether the series does not hold."""
    d2 = d * d
    cd1 = 1.0 + d2 * (-0.5 + d2 * (1.0 / 24.0))
    sd1 = d * (1.0 + d2 * (-1.0 / 6.0 + d2 * (1.0 / 120.0)))
    cd2 = 1.0 + d2 * (-0.5 + d2 * (1.0 / 24.0 + d2 * (-1.0 / 720.0 + d2 * (1.0 / 40320.0))))
    sd2 = d * (1.0 + d2 * (-1.0 / 6.0 + d2 * (1.0 / 120.0 + d2 * (-1.0 / 5040.0 + d2 * (1.0 / 362880.0)))))
    small = d2 < 2.5e-5
    cd = select(small, cd1, cd2)
    sd = select(small, sd1, sd2)
    beyond = not (d2 < 0.0025)
    if exact and beyond:
        cd, sd = math.cos(d), math.sin(d)
    return c * cd - s * sd, s * cd + c * sd, beyond


@inlined
def _asin_lane(x, exact):
    """kernel._asin_small, and whether its series does not hold."""
    beyond = abs(x) > 1e-3
    x2 = x * x
    r = x * (1.0 + x2 * (1.0 / 6.0 + x2 * (3.0 / 40.0 + x2 * (5.0 / 112.0))))
    if exact and beyond:
        r = math.asin(x)
    return r, beyond


@inlined
def _sin_less_angle_exact(x):
    """kernel._sin_less_angle (exact path only)."""
    if abs(x) >= 0.1:
        return math.sin(x) - x
    x2 = x * x
    return -x * x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0 * (1.0 - x2 / 110.0))))


@inlined
def _backlash_lane(stretch, PL, l, exact):
    """kernel.backlash_geometry for lane l, and whether its series does not hold."""
    delta, opening, line = 0.0, 0.0, 0.0
    for k in range(N_STRETCH_TERMS - 1, -1, -1):
        delta = delta * stretch + PL[(STRETCH_SERIES + k) * LANES + l]
        opening = opening * stretch + PL[(STRETCH_SERIES + N_STRETCH_TERMS + k) * LANES + l]
        line = line * stretch + PL[(STRETCH_SERIES + 2 * N_STRETCH_TERMS + k) * LANES + l]
    beyond = not (abs(stretch) < STRETCH_SERIES_REACH)
    if exact and beyond:
        rbsum = PL[RB1 * LANES + l] + PL[RB2 * LANES + l]
        cos_t, sin_t = PL[COS_AT * LANES + l], PL[SIN_AT * LANES + l]
        standard = rbsum / cos_t
        if stretch < rbsum - standard:
            stretch = rbsum - standard
        centre = standard + stretch
        reach = standard * sin_t
        line = math.sqrt(max(reach * reach + stretch * (centre + standard), 0.0))
        sin_delta = cos_t * stretch * (centre + standard) / (centre * (line + reach))
        delta, _ = _asin_lane(sin_delta, True)
        opening = (delta * (standard * sin_t * sin_t + stretch) + centre * _sin_less_angle_exact(delta)) / cos_t
    return delta, opening, line, beyond


# Scratch rows of one right-hand side evaluation (rhs_lanes' S, flat, row r of lane l at
# r * LANES + l): what the geometry stage hands the table loads and the force stage. The
# three stages are loops of their own because a load at an index computed in the lane loop
# (the stiffness table, the tooth data) makes LLVM compute everything the index depends on
# lane by lane in scalar code and only then form vectors; with the loads in a loop of their
# own, reading the indices from memory, the geometry and the forces run four lanes a register
# (the right-hand side alone: 84 -> 36 ns a lane, benchmarks/bench_lanes.py).
(S_ROLL_NEWEST, S_ROLL_START, S_BACK, S_SIDE, S_FLANK, S_DFLANK, S_DELTA, S_BACKLASH, S_PHASE, S_CENTER, S_SIN_A,
 S_CG, S_SG, S_C1, S_S1, S_C2, S_S2, S_SPIN1, S_SPIN2, S_DTE, S_DL_TZ1, S_DL_TZ2) = range(22)
N_PAIRS = 4                    # candidate pairs j = -1..2 (row offset j + 1)
S_U = 22                       # per pair: its table coordinate (intervals from the table's start)
S_INDEX = S_U + N_PAIRS        # per pair: the interval, clamped into the table (a whole number)
S_TOOTH = S_INDEX + N_PAIRS    # per pair: gear 1's tooth in it (a whole number)
S_K_LO = S_TOOTH + N_PAIRS     # per pair, loaded: the table at the interval's start (N/m)
S_K_HI = S_K_LO + N_PAIRS      # and at its end (N/m)
S_FACTOR = S_K_HI + N_PAIRS    # per pair, loaded: the tooth's stiffness factor
S_OFFSET = S_FACTOR + N_PAIRS  # and its drive flank offset (m)
N_SCRATCH = S_OFFSET + N_PAIRS


@inlined
def _pair_constants(PL, l):
    """Lane l's gear ratio, eccentricities (m), load lever tau (m), base radii (m) and cos of
    the operating pressure angle: what every stage of the right-hand side reads."""
    return (PL[RATIO * LANES + l], PL[ECC1 * LANES + l], PL[ECC2 * LANES + l], PL[TAU * LANES + l],
            PL[RB1 * LANES + l], PL[RB2 * LANES + l], PL[COS_AT * LANES + l])


@inlined
def _geometry_lane(l, exact, per_tooth, first, last, Y, inputs, rot, PL, teeth, tn, S):
    """kernel._derivatives for lane l up to the stiffness table: centre line, backlash,
    transmission error, flank deflection, mesh position and the table interval and tooth of
    the candidate pairs first..last - 1 (of N_PAIRS), into S. Returns whether a series of the
    lane loop did not hold or a candidate left out is in contact."""
    angle1 = inputs[IN_ANGLE * LANES + l]
    advance1 = inputs[IN_ADVANCE * LANES + l]
    speed1 = inputs[IN_SPEED * LANES + l]
    ratio, e1, e2, tau, rb1, rb2, ca0 = _pair_constants(PL, l)

    spin1 = speed1 + Y[VTZ1 * LANES + l]
    spin2 = -speed1 * ratio + Y[VTZ2 * LANES + l]
    c1, s1, far1 = _rotate_lane(rot[0 * LANES + l], rot[1 * LANES + l], advance1 + Y[TZ1 * LANES + l], exact)
    c2, s2, far2 = _rotate_lane(rot[2 * LANES + l], rot[3 * LANES + l], Y[TZ2 * LANES + l] - advance1 * ratio, exact)

    # _centre_geometry
    shift = Y[X2 * LANES + l] - Y[X1 * LANES + l] + e2 * c2 - e1 * c1 - tau * (Y[TY1 * LANES + l] - Y[TY2 * LANES + l])
    u = PL[CD * LANES + l] + shift
    v = Y[Y2 * LANES + l] - Y[Y1 * LANES + l] + e2 * s2 - e1 * s1
    du = Y[VX2 * LANES + l] - Y[VX1 * LANES + l] - e2 * spin2 * s2 + e1 * spin1 * s1 - tau * (Y[VTY1 * LANES + l] - Y[VTY2 * LANES + l])
    dv = Y[VY2 * LANES + l] - Y[VY1 * LANES + l] + e2 * spin2 * c2 - e1 * spin1 * c1
    L = math.sqrt(u * u + v * v)
    inv_L = 1.0 / L
    cg, sg = u * inv_L, v * inv_L
    stretch = (PL[CD * LANES + l] - (rb1 + rb2) / ca0) + shift + v * v / (L + u)
    delta, opening, line, far3 = _backlash_lane(stretch, PL, l, exact)
    backlash = PL[BACKLASH * LANES + l] + opening
    sin_a = line * inv_L
    dL = cg * du + sg * dv
    dbacklash = sin_a * dL
    gamma, far4 = _asin_lane(sg, exact)

    # _transmission_error
    across = Y[Y1 * LANES + l] - Y[Y2 * LANES + l] + e1 * s1 - e2 * s2 - tau * (Y[TX1 * LANES + l] - Y[TX2 * LANES + l])
    d_across = Y[VY1 * LANES + l] - Y[VY2 * LANES + l] + e1 * spin1 * c1 - e2 * spin2 * c2 - tau * (Y[VTX1 * LANES + l] - Y[VTX2 * LANES + l])
    dte = across * ca0 + rb1 * Y[TZ1 * LANES + l] + rb2 * Y[TZ2 * LANES + l]
    ddte = d_across * ca0 + rb1 * Y[VTZ1 * LANES + l] + rb2 * Y[VTZ2 * LANES + l]

    # _flank_deflection
    drive_side = dte > backlash
    back_side = dte < -backlash
    side = select(drive_side, 1.0, select(back_side, -1.0, 0.0))

    # _mesh_position
    back = (side < 0.0) | ((side == 0.0) & (dte < 0.0))
    phase = select(back, PL[BACK_PHASE * LANES + l] - angle1 + delta + gamma, angle1 + (delta - gamma))
    pitch = PL[PITCH1 * LANES + l]
    wrapped = phase - pitch * floor(phase * PL[INV_PITCH1 * LANES + l])
    wrapped = select(wrapped >= pitch, wrapped - pitch, wrapped)
    roll_newest = PL[ROLL_REF * LANES + l] + wrapped
    # kernel: tooth (newest - j) mod z1 by a division per pair; here the newest's once, by the
    # reciprocal and a correction (exact for these whole numbers), and j by a select
    place0 = 0.0
    nt = teeth[l]
    if per_tooth:
        tooth_newest = floor(phase * PL[INV_PITCH1 * LANES + l])
        place0 = tooth_newest - nt * floor(tooth_newest * teeth[LANES + l])
        place0 = select(place0 >= nt, place0 - nt, select(place0 < 0.0, place0 + nt, place0))
    top = tn[l] - 1.0
    roll_start = (L * sin_a - PL[TIP2_REACH * LANES + l]) * PL[INV_RB1 * LANES + l]
    roll_end = PL[ROLL_END * LANES + l]
    # kernel.pairs_in_contact's j = -1 touches only while the centres are closer than nominal
    # (it enters early), j = 2 only at a contact ratio of 2 or more: a lane loop that leaves
    # them out flags a lane where either is in contact, for the pass over all four
    left_out = ((first > 0) & (roll_newest - pitch >= roll_start)
                | (last < N_PAIRS) & (roll_newest + 2.0 * pitch <= roll_end))
    for p in range(first, last):
        j = p - 1
        # table_stiffness: an interval valid for the loads whatever u is (NaN too)
        ut = (roll_newest + j * pitch - PL[TABLE_ROLL0 * LANES + l]) * PL[INV_TABLE_DROLL * LANES + l]
        uc = select(ut > 0.0, ut, 0.0)
        uc = select(uc < top - 1.0, uc, top - 1.0)
        S[(S_U + p) * LANES + l] = ut
        S[(S_INDEX + p) * LANES + l] = floor(uc)  # uc >= 0: int(uc)
        # the tooth of gear 1 in this pair, (newest - j) mod teeth; a non-finite phase (a lane
        # about to be reported blown up) reads tooth 0, not past the end
        place = place0 - j
        place = select(place < 0.0, place + nt, select(place >= nt, place - nt, place))
        S[(S_TOOTH + p) * LANES + l] = select((place >= 0.0) & (place < nt), place, 0.0)

    S[S_ROLL_NEWEST * LANES + l] = roll_newest
    S[S_ROLL_START * LANES + l] = roll_start
    S[S_BACK * LANES + l] = select(back, 1.0, 0.0)
    S[S_SIDE * LANES + l] = side
    S[S_FLANK * LANES + l] = select(drive_side, dte - backlash, select(back_side, dte + backlash, 0.0))
    S[S_DFLANK * LANES + l] = select(drive_side, ddte - dbacklash, select(back_side, ddte + dbacklash, 0.0))
    S[S_DELTA * LANES + l] = delta
    S[S_BACKLASH * LANES + l] = backlash
    S[S_PHASE * LANES + l] = phase
    S[S_CENTER * LANES + l] = L
    S[S_SIN_A * LANES + l] = sin_a
    S[S_CG * LANES + l] = cg
    S[S_SG * LANES + l] = sg
    S[S_C1 * LANES + l] = c1
    S[S_S1 * LANES + l] = s1
    S[S_C2 * LANES + l] = c2
    S[S_S2 * LANES + l] = s2
    S[S_SPIN1 * LANES + l] = spin1
    S[S_SPIN2 * LANES + l] = spin2
    S[S_DTE * LANES + l] = dte
    S[S_DL_TZ1 * LANES + l] = e1 * (cg * s1 - sg * c1)
    S[S_DL_TZ2 * LANES + l] = e2 * (sg * c2 - cg * s2)
    return far1 | far2 | far3 | far4 | left_out


@inlined
def _table_loads_lane(l, per_tooth, first, last, PL, teeth, TL, S):
    """The loads at the indices :func:`_geometry_lane` computed: the table interval ends of
    candidate pairs first..last - 1 and, with per-tooth data, their tooth's factor and offset,
    into S."""
    for p in range(first, last):
        i = int(S[(S_INDEX + p) * LANES + l])
        S[(S_K_LO + p) * LANES + l] = TL[i * LANES + l]
        S[(S_K_HI + p) * LANES + l] = TL[(i + 1) * LANES + l]
        if per_tooth:
            at = int(S[(S_TOOTH + p) * LANES + l])
            S[(S_FACTOR + p) * LANES + l] = PL[(TOOTH_FACTORS + at) * LANES + l]
            S[(S_OFFSET + p) * LANES + l] = PL[(TOOTH_FACTORS + int(teeth[l]) + at) * LANES + l]


@inlined
def _pair_lane(p, first, drive, kconst, per_tooth, PL, l, TL, tn, S):
    """Candidate pair j = p - 1 of kernel's pairs_in_contact for lane l: (in contact, stiffness
    (N/m), relief (m), in gear 1's relief zone, in gear 2's), as selects."""
    j = p - 1
    rb1 = PL[RB1 * LANES + l]
    roll_end = PL[ROLL_END * LANES + l]
    roll_start = S[S_ROLL_START * LANES + l]
    # a linear relief alike on both gears (simulation.lanes.lanes_can_run refuses the others)
    length = PL[RELIEF_LEN * LANES + l]
    slope = PL[RELIEF_SLOPE * LANES + l]
    roll = S[S_ROLL_NEWEST * LANES + l] + j * PL[PITCH1 * LANES + l]
    inside = not ((roll < roll_start) | (roll > roll_end))
    # table_stiffness: linear interpolation, the end values beyond the table
    u = S[(S_U + p) * LANES + l]
    w = u - S[(S_INDEX + p) * LANES + l]
    inner = S[(S_K_LO + p) * LANES + l] * (1.0 - w) + S[(S_K_HI + p) * LANES + l] * w
    top = tn[l] - 1.0
    # the table's last entry is repeated in TL's last row: a load, not a gather
    k = select(u <= 0.0, TL[0 * LANES + l], select(u >= top, TL[(TL.shape[0] // LANES - 1) * LANES + l], inner))
    if per_tooth:  # a compile-time constant: the loop without per-tooth data has no loads for it
        k *= S[(S_FACTOR + p) * LANES + l]
    from_tip1 = rb1 * (roll_end - roll)
    from_tip2 = rb1 * (roll - roll_start)
    relieved = length > 0.0
    zone1 = relieved & (from_tip1 < length)
    zone2 = relieved & (from_tip2 < length)
    # a relief zone not reached adds 0 times its depth: the kernel's fused multiply-add alike
    relief = 0.0
    relief += select(zone1, slope, 0.0) * (length - from_tip1)
    relief += select(zone2, slope, 0.0) * (length - from_tip2)
    if per_tooth:
        relief += select(drive, S[(S_OFFSET + p) * LANES + l], 0.0)
    # K_CONST > 0: one pair of constant stiffness, no relief (the modal analysis' linear system)
    inside = (kconst & (p == first)) | ((not kconst) & inside)
    k = select(kconst, PL[K_CONST * LANES + l], k)
    relief = select(kconst, 0.0, relief)
    zone1 = zone1 & (not kconst)
    zone2 = zone2 & (not kconst)
    return inside, k, relief, zone1, zone2


@inlined
def _support_loads_lane(Y, PL, l):
    """kernel._support_loads for lane l: bearing forces x1, y1 (N), tilting moments x1, y1
    (N m), then those of gear 2."""
    sx1 = PL[KB1 * LANES + l] * Y[X1 * LANES + l] + PL[CB1 * LANES + l] * Y[VX1 * LANES + l]
    sy1 = PL[KB1 * LANES + l] * Y[Y1 * LANES + l] + PL[CB1 * LANES + l] * Y[VY1 * LANES + l]
    stx1 = PL[KR1 * LANES + l] * Y[TX1 * LANES + l] + PL[CR1 * LANES + l] * Y[VTX1 * LANES + l]
    sty1 = PL[KR1 * LANES + l] * Y[TY1 * LANES + l] + PL[CR1 * LANES + l] * Y[VTY1 * LANES + l]
    sx2 = PL[KB2 * LANES + l] * Y[X2 * LANES + l] + PL[CB2 * LANES + l] * Y[VX2 * LANES + l]
    sy2 = PL[KB2 * LANES + l] * Y[Y2 * LANES + l] + PL[CB2 * LANES + l] * Y[VY2 * LANES + l]
    stx2 = PL[KR2 * LANES + l] * Y[TX2 * LANES + l] + PL[CR2 * LANES + l] * Y[VTX2 * LANES + l]
    sty2 = PL[KR2 * LANES + l] * Y[TY2 * LANES + l] + PL[CR2 * LANES + l] * Y[VTY2 * LANES + l]
    return sx1, sy1, stx1, sty1, sx2, sy2, stx2, sty2


@inlined
def _mesh_outputs_lane(l, Y, PL, S, M):
    """The mesh outputs of lane l but force, stiffness and contact case (kernel's ``record``,
    from what S holds): a loop of their own that only an evaluation whose outputs are read
    runs (an inner RK4 stage's right-hand side is 1.04 times as fast without it)."""
    sx1, sy1, _, _, sx2, sy2, _, _ = _support_loads_lane(Y, PL, l)
    M[OUT_DTE * LANES + l] = S[S_DTE * LANES + l]
    M[OUT_BACKLASH * LANES + l] = S[S_BACKLASH * LANES + l]
    M[OUT_PRESSURE * LANES + l] = PL[ALPHA_T * LANES + l] + S[S_DELTA * LANES + l]
    M[OUT_CENTER * LANES + l] = S[S_CENTER * LANES + l]
    M[OUT_DEFLECTION * LANES + l] = S[S_FLANK * LANES + l]
    M[OUT_ATE * LANES + l] = PL[RB1 * LANES + l] * Y[TZ1 * LANES + l] + PL[RB2 * LANES + l] * Y[TZ2 * LANES + l]
    M[OUT_BEARING_X1 * LANES + l] = sx1
    M[OUT_BEARING_Y1 * LANES + l] = sy1
    M[OUT_BEARING_X2 * LANES + l] = sx2
    M[OUT_BEARING_Y2 * LANES + l] = sy2
    M[MESH_PHASE * LANES + l] = S[S_PHASE * LANES + l]
    M[MESH_DIRECTION * LANES + l] = select(S[S_BACK * LANES + l] != 0.0, -1.0, 1.0)
    M[MESH_ROLL_START * LANES + l] = S[S_ROLL_START * LANES + l]


@inlined
def _forces_lane(l, per_tooth, first, last, Y, inputs, PL, TL, tn, S, dY, M):
    """kernel._derivatives for lane l from the stiffness table on, with what S holds: load
    sharing, mesh force, bearing and gyroscopic loads, dY[i * LANES + l] and the mesh force,
    stiffness and contact case M[j * LANES + l] (always: a condition would put control flow
    into the lane loop; the inner stages pass scratch)."""
    speed1 = inputs[IN_SPEED * LANES + l]
    accel1 = inputs[IN_ACCEL * LANES + l]
    torque1 = inputs[IN_TORQUE * LANES + l]
    load2 = inputs[IN_LOAD * LANES + l]
    constant_damping = inputs[IN_DAMPING * LANES + l]
    ratio, e1, e2, tau, rb1, rb2, ca0 = _pair_constants(PL, l)
    side, f, df = S[S_SIDE * LANES + l], S[S_FLANK * LANES + l], S[S_DFLANK * LANES + l]
    c1, s1, c2, s2 = S[S_C1 * LANES + l], S[S_S1 * LANES + l], S[S_C2 * LANES + l], S[S_S2 * LANES + l]
    cg, sg, sin_a = S[S_CG * LANES + l], S[S_SG * LANES + l], S[S_SIN_A * LANES + l]
    spin1, spin2 = S[S_SPIN1 * LANES + l], S[S_SPIN2 * LANES + l]
    back = S[S_BACK * LANES + l] != 0.0

    kconst = PL[K_CONST * LANES + l] > 0.0
    drive = not back
    # _mesh_force, load sharing over the pairs in contact in the kernel's order (a pair not
    # in contact adds k 0 times its gap: the kernel's fused multiply-add, rounded alike)
    deflection = side * f
    shared, free, n_pairs = 0.0, 0.0, 0.0
    z1, z2 = False, False
    for p in range(first, last):
        a, k, r, zone1, zone2 = _pair_lane(p, first, drive, kconst, per_tooth, PL, l, TL, tn, S)
        gap = deflection - r
        shared += select(a & (gap > 0.0), k, 0.0) * gap
        free += select(a & (r <= 0.0), k, 0.0)
        n_pairs += select(a, 1.0, 0.0)
        z1 = z1 | (a & zone1)
        z2 = z2 | (a & zone2)
    elastic = select(side != 0.0, side * shared, 0.0)
    touching = elastic != 0.0
    study = PL[DAMPING_FORM * LANES + l] == DAMPING_STUDY
    loaded = elastic / f
    # |k~ m|: k~ m >= 0 wherever it is used, and the absolute value lets LLVM take the
    # square root as an instruction, not a libm call (which may set errno)
    damping = select(study, PL[MESH_XI * LANES + l] * math.sqrt(abs(loaded * PL[MESH_MASS * LANES + l])), constant_damping)
    pushed = elastic + damping * df
    pushes = pushed * side > 0.0
    contact = touching & pushes
    force = select(contact, pushed, 0.0)
    # contact_case
    number = select(n_pairs <= 1.0, 1.0, select(z1 & z2, 5.0, select(z1, 3.0, select(z2, 4.0, 2.0))))
    case = select(contact, side * number, 0.0)
    stiffness = select(touching, loaded, free)

    sx1, sy1, stx1, sty1, sx2, sy2, stx2, sty2 = _support_loads_lane(Y, PL, l)

    # the mesh outputs that only this loop knows (the others: _mesh_outputs_lane)
    M[OUT_FORCE * LANES + l] = force
    M[OUT_STIFFNESS * LANES + l] = stiffness
    M[OUT_CASE * LANES + l] = case

    # _gyroscopic_moments
    gyro = PL[GYRO * LANES + l]
    iz1, iz2 = PL[IZ1 * LANES + l], PL[IZ2 * LANES + l]
    standard = gyro == GYRO_STANDARD
    studied = gyro == GYRO_STUDY
    vtx1, vty1, vtx2, vty2 = Y[VTX1 * LANES + l], Y[VTY1 * LANES + l], Y[VTX2 * LANES + l], Y[VTY2 * LANES + l]
    gx1 = select(standard, iz1 * spin1 * vty1, select(studied, iz1 * abs(spin1) * vtx1, 0.0))
    gy1 = select(standard, -iz1 * spin1 * vtx1, select(studied, iz1 * abs(spin1) * vty1, 0.0))
    gx2 = select(standard, iz2 * spin2 * vty2, select(studied, iz2 * abs(spin2) * vtx2, 0.0))
    gy2 = select(standard, -iz2 * spin2 * vtx2, select(studied, iz2 * abs(spin2) * vty2, 0.0))

    # kernel._mesh_loads, then its input and load torques, supports and gyroscopic moments, in
    # the kernel's order of operations
    fs = force * side * sin_a
    qx1 = -fs * cg - sx1
    qx2 = fs * cg - sx2
    qy1 = -force * ca0 - fs * sg - sy1
    qy2 = force * ca0 + fs * sg - sy2
    qtx1 = force * tau * ca0 - stx1 - gx1
    qtx2 = -(force * tau * ca0) - stx2 - gx2
    qty1 = -fs * tau * cg - sty1 - gy1
    qty2 = -(-fs * tau * cg) - sty2 - gy2
    qtz1 = -force * (rb1 + e1 * c1 * ca0) + fs * S[S_DL_TZ1 * LANES + l] + torque1
    qtz2 = -force * (rb2 - e2 * c2 * ca0) + fs * S[S_DL_TZ2 * LANES + l] + load2

    ddphi1 = (qtz1 + e1 * (qx1 * s1 - qy1 * c1)) * PL[INV_IZ1 * LANES + l]
    ddphi2 = (qtz2 + e2 * (qx2 * s2 - qy2 * c2)) * PL[INV_IZ2 * LANES + l]
    for i in range(NQ):
        dY[i * LANES + l] = Y[(NQ + i) * LANES + l]
    im1, im2 = PL[INV_M1 * LANES + l], PL[INV_M2 * LANES + l]
    dY[VX1 * LANES + l] = qx1 * im1 + e1 * (spin1 * spin1 * c1 + ddphi1 * s1)
    dY[VY1 * LANES + l] = qy1 * im1 + e1 * (spin1 * spin1 * s1 - ddphi1 * c1)
    dY[VTX1 * LANES + l] = qtx1 * PL[INV_IR1 * LANES + l]
    dY[VTY1 * LANES + l] = qty1 * PL[INV_IR1 * LANES + l]
    dY[VTZ1 * LANES + l] = ddphi1 - accel1
    dY[VX2 * LANES + l] = qx2 * im2 + e2 * (spin2 * spin2 * c2 + ddphi2 * s2)
    dY[VY2 * LANES + l] = qy2 * im2 + e2 * (spin2 * spin2 * s2 - ddphi2 * c2)
    dY[VTX2 * LANES + l] = qtx2 * PL[INV_IR2 * LANES + l]
    dY[VTY2 * LANES + l] = qty2 * PL[INV_IR2 * LANES + l]
    dY[VTZ2 * LANES + l] = ddphi2 + accel1 * ratio


@compiled
def _rhs_exact(l, Y, inputs, rot, PL, teeth, TL, tn, dY, M, S):
    """One lane of :func:`rhs_lanes` with the exact (libm) branches: calls, rarely taken."""
    _geometry_lane(l, True, True, 0, N_PAIRS, Y, inputs, rot, PL, teeth, tn, S)
    _table_loads_lane(l, True, 0, N_PAIRS, PL, teeth, TL, S)
    _forces_lane(l, True, 0, N_PAIRS, Y, inputs, PL, TL, tn, S, dY, M)
    _mesh_outputs_lane(l, Y, PL, S, M)


@inlined
def _rhs_stages(per_tooth, record, Y, inputs, rot, PL, teeth, TL, tn, dY, M, flags, S):
    """The lane loops of :func:`rhs_lanes`: the series only, and the candidate pairs j = 0
    and 1 only, those in contact in a running pair of contact ratio below 2 (a lane where a
    series does not hold or j = -1 or 2 touches is flagged)."""
    for l in range(LANES):
        flags[l] = _geometry_lane(l, False, per_tooth, 1, 3, Y, inputs, rot, PL, teeth, tn, S)
    for l in range(LANES):
        _table_loads_lane(l, per_tooth, 1, 3, PL, teeth, TL, S)
    for l in range(LANES):
        _forces_lane(l, per_tooth, 1, 3, Y, inputs, PL, TL, tn, S, dY, M)
    if record:
        for l in range(LANES):
            _mesh_outputs_lane(l, Y, PL, S, M)


@vectorized
def rhs_lanes(Y, inputs, rot, PL, teeth, TL, tn, dY, M, flags, S, record):
    """dY = f(Y) of every lane, the mesh outputs into M (NMESH rows; with ``record`` False
    only force, stiffness and contact case, the inner RK4 stages'). Every array is flat,
    row r of lane l at r * LANES + l: Y, dY (NSTATE rows); ``inputs`` (N_INPUTS rows: each
    lane's IN_* values); ``rot`` (4 rows: cos/sin of the nominal angles at IN_ANGLE -
    IN_ADVANCE, kernel.nominal_rotation); PL (TOOTH_FACTORS + 2 z rows): the parameters by
    layout's names, then z tooth stiffness factors and z drive flank offsets (ones and zeros,
    z = 4, for a lane without per-tooth data); ``teeth`` (3 rows: z, 1 / z, 1 if the lane has
    per-tooth data, else 0); TL: stiffness tables (tn[l] entries, zero-padded), then a row of
    each table's last entry. ``flags`` (LANES,) int64 scratch: the lanes evaluated again with
    the exact branches; S: N_SCRATCH rows of scratch."""
    per_tooth = False
    for l in range(LANES):
        per_tooth = per_tooth or teeth[2 * LANES + l] > 0.0
    if per_tooth:
        _rhs_stages(True, record, Y, inputs, rot, PL, teeth, TL, tn, dY, M, flags, S)
    else:  # no lane has per-tooth data: factors 1 and offsets 0 would change no bit
        _rhs_stages(False, record, Y, inputs, rot, PL, teeth, TL, tn, dY, M, flags, S)
    for l in range(LANES):
        if flags[l]:
            _rhs_exact(l, Y, inputs, rot, PL, teeth, TL, tn, dY, M, S)


# -- per-lane scalars of a step ----------------------------------------------------------------------------------

@compiled
def _torque_terms_lane(torque1, accel1, PL, l):
    """kernel._torque_terms for lane l: (load torque T2 (N m), constant form's c_m (N s/m))."""
    load = (torque1 - PL[IZ1 * LANES + l] * accel1) * PL[RB2 * LANES + l] / PL[RB1 * LANES + l] - PL[IZ2 * LANES + l] * accel1 * PL[RATIO * LANES + l]
    u = abs(torque1) * PL[INV_DAMPING_TORQUE_STEP * LANES + l]
    if u >= N_DAMPING - 1:
        return load, PL[(DAMPING_TABLE + N_DAMPING - 1) * LANES + l]
    i = int(u)
    w = u - i
    return load, PL[(DAMPING_TABLE + i) * LANES + l] * (1.0 - w) + PL[(DAMPING_TABLE + i + 1) * LANES + l] * w


@inlined
def _next_event_lane(phase_a, phase_b, event, pitch, inv_pitch):
    """kernel._next_event as selects: the first phase in (phase_a, phase_b] congruent to
    ``event`` mod pitch, or NaN."""
    forward = phase_b >= phase_a
    lo = select(forward, phase_a, phase_b)
    hi = select(forward, phase_b, phase_a)
    first = event - pitch * floor((event - lo) * inv_pitch)  # event + pitch ceil((lo - event) / pitch)
    first = select(first == lo, first + pitch, first)
    return select((first <= hi) & (first > lo), first, math.nan)


@inlined
def _time_to_angle_lane(delta, speed_a, speed_b, h):
    """kernel._time_to_angle as selects (s)."""
    accel = (speed_b - speed_a) / h
    steady = abs(accel * h) <= 1e-9 * max(abs(speed_a), 1e-300)
    disc = speed_a * speed_a + 2.0 * accel * delta
    root = math.sqrt(abs(select(disc > 0.0, disc, 0.0)))  # abs: the instruction, not libm
    root = select(speed_a < 0.0, -root, root)
    return select(steady, delta / speed_a, 2.0 * delta / (speed_a + root))


@inlined
def _event_split_lane(M, l, speed_a, speed_b, dt, PL):
    """kernel.event_split for lane l (mesh values M[j * LANES + l] of its step start), as selects."""
    pitch = PL[PITCH1 * LANES + l]
    inv_pitch = PL[INV_PITCH1 * LANES + l]
    roll_ref = PL[ROLL_REF * LANES + l]
    phase = M[MESH_PHASE * LANES + l]
    phase_b = phase + M[MESH_DIRECTION * LANES + l] * (0.5 * dt * (speed_a + speed_b))
    entry = _next_event_lane(phase, phase_b, M[MESH_ROLL_START * LANES + l] - roll_ref, pitch, inv_pitch)
    leave = _next_event_lane(phase, phase_b, PL[ROLL_END * LANES + l] - roll_ref - pitch, pitch, inv_pitch)
    use_leave = math.isnan(entry) | ((not math.isnan(leave)) & (abs(leave - phase) < abs(entry - phase)))
    first = select(use_leave, leave, entry)
    split = _time_to_angle_lane(abs(first - phase), speed_a, speed_b, dt)
    inside = (not math.isnan(first)) & (split > 1e-3 * dt) & (split < (1.0 - 1e-3) * dt)
    return select(inside, split, math.nan)


@compiled
def _knot(values, nk, l, segment, position, inv_spacing):
    """kernel._knot for lane l's nk knots values[l, :nk]."""
    if nk == 1:
        return values[l, 0]
    if segment >= nk - 1:
        return values[l, nk - 1]
    return values[l, segment] + (values[l, segment + 1] - values[l, segment]) * (position * inv_spacing)


# -- RK4 over the lanes ------------------------------------------------------------------------------------------

# Scratch of run_lanes: rows of a flat (WORK_ROWS, LANES) float64 array.
W_STAGE1 = 0
W_STAGE2 = W_STAGE1 + NSTATE
W_STAGE3 = W_STAGE2 + NSTATE
W_STAGE4 = W_STAGE3 + NSTATE
W_TRIAL = W_STAGE4 + NSTATE
W_LAST = W_TRIAL + NSTATE
W_ROT = W_LAST + NSTATE          # cos/sin of the nominal angles (4 rows)
W_ROT_END = W_ROT + 4
W_INPUTS = W_ROT_END + 4         # N_INPUTS rows
W_STEP = W_INPUTS + N_INPUTS     # N_STEP rows
W_MESH = W_STEP + N_STEP         # NMESH rows: mesh values of the step start
W_SINK = W_MESH + NMESH          # NMESH rows for the inner stages' mesh values, never read
W_LOAD_B = W_SINK + NMESH        # stage 4's torque terms, kept while stages 2 and 3 run
W_DAMPING_B = W_LOAD_B + 1
W_TERMS_AT = W_DAMPING_B + 1     # (torque, acceleration) of the cached torque terms below
W_TERMS = W_TERMS_AT + 2         # (load torque, damping) at W_TERMS_AT: a steady lane's step reuses them
W_SCRATCH = W_TERMS + 2          # N_SCRATCH rows: rhs_lanes' S
W_BLOCK = W_SCRATCH + N_SCRATCH   # per block: 1 / knot spacing, 1 / dt (1/s), 1 / the angle's wrap (1/rad)
W_WRAPPED = W_BLOCK + 3          # the nominal angle after a step, wrapped (_settle_lanes)
W_KERNEL = W_WRAPPED + 1  # one lane's state, rotation and kernel work, contiguous (_rest_of_step_lane)
WORK_ROWS = W_KERNEL + (NSTATE + 4 + WORK_SIZE + LANES - 1) // LANES

@compiled
def _rotate_end(rot, rot_end, advance, ratio, l):
    """kernel._advance_rotation for lane l (exact branches: rarely, not in a lane loop)."""
    for a, d in ((0, advance), (2, -advance * ratio)):
        rot_end[a * LANES + l], rot_end[(a + 1) * LANES + l] = rotate(rot[a * LANES + l], rot[(a + 1) * LANES + l], d)


# The lane loop outside, the rows inside (unrolled): LLVM then vectorizes across the lanes, a
# row a register op. With the rows outside it unrolled the lanes instead and put four rows in a
# register, loading every element on its own; and a select on a lane's mask (the same for all
# its rows) it turned into a branch a lane, so the update writes every lane and the caller puts
# the parked lanes' state back (the RK4 update: 7.6 -> 3.4 % of a lockstep step, perf).
@vectorized_inline
def _trial_state(trial, Y, h, stage, scale):
    """trial = Y + scale h stage for every lane: the state at which an RK4 stage is evaluated."""
    for l in range(LANES):
        step = scale * h[l]
        for i in range(NSTATE):
            trial[i * LANES + l] = Y[i * LANES + l] + step * stage[i * LANES + l]


@vectorized_inline
def _rk4_update(Y, h, stage1, stage2, stage3, stage4):
    """Y += h/6 (k1 + 2 k2 + 2 k3 + k4) in every lane, in the kernel's order of operations
    (k1 + 2 k2 + 2 k3 first, into stage2); the caller restores the lanes without a step."""
    for l in range(LANES):
        for i in range(NSTATE):
            j = i * LANES + l
            stage2[j] = stage1[j] + 2.0 * stage2[j] + 2.0 * stage3[j]
    for l in range(LANES):
        sixth = h[l] / 6.0
        for i in range(NSTATE):
            j = i * LANES + l
            Y[j] = Y[j] + sixth * (stage2[j] + stage4[j])


@vectorized_inline
def _mid_inputs(step, rot, rot_end, inputs, PL, flags):
    """The inner stages' inputs of every lane (kernel._rk4_stages: the nominal angle, advance,
    speed and torque at mid-step) and the rotation at the step's end by its series; flags[l]
    = 1 where the series does not hold. The torque terms are the caller's."""
    for l in range(LANES):
        hl = step[ST_H * LANES + l]
        speed_a, speed_b = step[ST_SPEED_A * LANES + l], step[ST_SPEED_E * LANES + l]
        advance_mid = 0.5 * hl * speed_a + 0.125 * hl * (speed_b - speed_a)
        advance_end = 0.5 * hl * (speed_a + speed_b)
        c1, s1, far1 = _rotate_lane(rot[0 * LANES + l], rot[1 * LANES + l], advance_end, False)
        c2, s2, far2 = _rotate_lane(rot[2 * LANES + l], rot[3 * LANES + l], -advance_end * PL[RATIO * LANES + l], False)
        rot_end[0 * LANES + l], rot_end[1 * LANES + l] = c1, s1
        rot_end[2 * LANES + l], rot_end[3 * LANES + l] = c2, s2
        flags[l] = far1 | far2
        inputs[IN_ANGLE * LANES + l] = step[ST_ANGLE * LANES + l] + advance_mid
        inputs[IN_ADVANCE * LANES + l] = advance_mid
        inputs[IN_SPEED * LANES + l] = 0.5 * (speed_a + speed_b)
        inputs[IN_ACCEL * LANES + l] = step[ST_ACCEL * LANES + l]
        inputs[IN_TORQUE * LANES + l] = 0.5 * (step[ST_TORQUE_A * LANES + l] + step[ST_TORQUE_E * LANES + l])


@compiled
def _rk4_lanes(Y, step, rot, PL, teeth, TL, tn, work, flags, mask):
    """kernel._rk4_stages for every lane with mask[l]: a step of h_l = step[ST_H] from Y (in
    place), speed ST_SPEED_A -> ST_SPEED_E, torque ST_TORQUE_A -> ST_TORQUE_E, the first slope
    in W_STAGE1 and its torque terms in inputs' IN_LOAD, IN_DAMPING; the nominal angle
    ST_ANGLE and ``rot`` advance to the step's end. Lanes without mask keep their state."""
    stage1 = work[W_STAGE1 * LANES:W_STAGE2 * LANES]
    stage2 = work[W_STAGE2 * LANES:W_STAGE3 * LANES]
    stage3 = work[W_STAGE3 * LANES:W_STAGE4 * LANES]
    stage4 = work[W_STAGE4 * LANES:W_TRIAL * LANES]
    trial = work[W_TRIAL * LANES:W_LAST * LANES]
    last = work[W_LAST * LANES:W_ROT * LANES]
    rot_end = work[W_ROT_END * LANES:W_INPUTS * LANES]
    inputs = work[W_INPUTS * LANES:W_STEP * LANES]
    sink = work[W_SINK * LANES:W_LOAD_B * LANES]
    scratch = work[W_SCRATCH * LANES:W_BLOCK * LANES]
    load_b = work[W_LOAD_B * LANES:W_DAMPING_B * LANES]
    damping_b = work[W_DAMPING_B * LANES:W_TERMS_AT * LANES]
    h = step[ST_H * LANES:(ST_H + 1) * LANES]
    _mid_inputs(step, rot, rot_end, inputs, PL, flags)
    for l in range(LANES):
        if flags[l]:  # the rotation's series did not hold (a step over 0.05 rad): kernel.rotate's exact branch
            advance_end = 0.5 * h[l] * (step[ST_SPEED_A * LANES + l] + step[ST_SPEED_E * LANES + l])
            _rotate_end(rot, rot_end, advance_end, PL[RATIO * LANES + l], l)
        torque_a, torque_b = step[ST_TORQUE_A * LANES + l], step[ST_TORQUE_E * LANES + l]
        accel = step[ST_ACCEL * LANES + l]
        torque_mid = 0.5 * (torque_a + torque_b)
        if torque_mid != torque_a:
            inputs[IN_LOAD * LANES + l], inputs[IN_DAMPING * LANES + l] = _torque_terms_lane(torque_mid, accel, PL, l)
        if torque_b == torque_mid:
            load_b[l], damping_b[l] = inputs[IN_LOAD * LANES + l], inputs[IN_DAMPING * LANES + l]
        else:
            load_b[l], damping_b[l] = _torque_terms_lane(torque_b, accel, PL, l)
    _trial_state(trial, Y, h, stage1, 0.5)
    rhs_lanes(trial, inputs, rot, PL, teeth, TL, tn, stage2, sink, flags, scratch, False)
    _trial_state(trial, Y, h, stage2, 0.5)
    rhs_lanes(trial, inputs, rot, PL, teeth, TL, tn, stage3, sink, flags, scratch, False)
    for l in range(LANES):
        hl = h[l]
        speed_a, speed_b = step[ST_SPEED_A * LANES + l], step[ST_SPEED_E * LANES + l]
        advance_end = 0.5 * hl * (speed_a + speed_b)
        inputs[IN_ANGLE * LANES + l] = step[ST_ANGLE * LANES + l] + advance_end
        inputs[IN_ADVANCE * LANES + l] = advance_end
        inputs[IN_SPEED * LANES + l] = speed_b
        inputs[IN_TORQUE * LANES + l] = step[ST_TORQUE_E * LANES + l]
        inputs[IN_LOAD * LANES + l] = load_b[l]
        inputs[IN_DAMPING * LANES + l] = damping_b[l]
    _trial_state(trial, Y, h, stage3, 1.0)  # 1.0 h is h exactly: the kernel's y + h k3
    rhs_lanes(trial, inputs, rot, PL, teeth, TL, tn, stage4, sink, flags, scratch, False)
    _rk4_update(Y, h, stage1, stage2, stage3, stage4)
    for l in range(LANES):
        if not mask[l]:  # a parked lane keeps its state (see above _trial_state)
            for i in range(NSTATE):
                Y[i * LANES + l] = last[i * LANES + l]
    _advance_angles(step, rot, rot_end, mask)


@vectorized_inline
def _advance_angles(step, rot, rot_end, mask):
    """The nominal angle ST_ANGLE and its rotation ``rot`` at the step's end, in the lanes with mask."""
    for l in range(LANES):
        active = mask[l]
        angle = step[ST_ANGLE * LANES + l]
        end = angle + 0.5 * step[ST_H * LANES + l] * (step[ST_SPEED_A * LANES + l] + step[ST_SPEED_E * LANES + l])
        step[ST_ANGLE * LANES + l] = select(active, end, angle)
        for a in range(4):
            rot[a * LANES + l] = select(active, rot_end[a * LANES + l], rot[a * LANES + l])


@compiled
def _nominal_rotation_lane(angle1, PL, l, rot):
    """kernel.nominal_rotation for lane l into rot[a * LANES + l]."""
    a1 = angle1 + PL[PSI1 * LANES + l]
    a2 = -angle1 * PL[RATIO * LANES + l] + PL[PSI2 * LANES + l]
    rot[0 * LANES + l], rot[1 * LANES + l] = math.cos(a1), math.sin(a1)
    rot[2 * LANES + l], rot[3 * LANES + l] = math.cos(a2), math.sin(a2)


@compiled
def _sample_inputs(inputs, step, angle, PL):
    """kernel._write_sample's inputs in every lane: the new state at its step's end speed and
    torque, no acceleration."""
    for l in range(LANES):
        torque_b = step[ST_TORQUE_B * LANES + l]
        load, damping = _torque_terms_lane(torque_b, 0.0, PL, l)
        inputs[IN_ANGLE * LANES + l] = angle[l]
        inputs[IN_ADVANCE * LANES + l] = 0.0
        inputs[IN_SPEED * LANES + l] = step[ST_SPEED_B * LANES + l]
        inputs[IN_ACCEL * LANES + l] = 0.0
        inputs[IN_TORQUE * LANES + l] = torque_b
        inputs[IN_LOAD * LANES + l] = load
        inputs[IN_DAMPING * LANES + l] = damping


@compiled_inline
def _take_samples(mesh, counters, out):
    """The pending samples (C_PENDING: row + 1) from the mesh values ``mesh`` of their state."""
    for l in range(LANES):
        row = counters[C_PENDING, l] - 1
        if row >= 0:
            for c in range(NOUT):
                out[l, c, row] = mesh[c * LANES + l]
            counters[C_PENDING, l] = 0


@compiled
def _flush_samples(Y, angle, counters, PL, teeth, TL, tn, out, work, flags):
    """Write the pending samples from a right-hand side evaluation of their own."""
    pending = False
    for l in range(LANES):
        pending = pending or counters[C_PENDING, l] > 0
    if not pending:
        return
    inputs = work[W_INPUTS * LANES:W_STEP * LANES]
    mesh = work[W_MESH * LANES:W_SINK * LANES]
    _sample_inputs(inputs, work[W_STEP * LANES:W_MESH * LANES], angle, PL)
    rhs_lanes(Y, inputs, work[W_ROT * LANES:W_ROT_END * LANES], PL, teeth, TL, tn,
              work[W_TRIAL * LANES:W_LAST * LANES], mesh, flags, work[W_SCRATCH * LANES:W_BLOCK * LANES], True)
    _take_samples(mesh, counters, out)


@compiled_inline
def _step_inputs_lanes(angle, speed_knots, torque_knots, n_knots, dt, counters, PL, work, mask):
    """Each lane's speeds, torques and acceleration of the step ahead (kernel._step_inputs),
    the first slope's inputs, the torque terms (computed again only when the torque or the
    acceleration changed, as run_block does) and the last good state; mask = active lanes.
    Returns whether any lane is active."""
    step = work[W_STEP * LANES:W_MESH * LANES]
    inputs = work[W_INPUTS * LANES:W_STEP * LANES]
    terms_at = work[W_TERMS_AT * LANES:W_TERMS * LANES]
    terms = work[W_TERMS * LANES:W_SCRATCH * LANES]
    block = work[W_BLOCK * LANES:W_WRAPPED * LANES]
    any_active = False
    for l in range(LANES):
        active = counters[C_ACTIVE, l] != 0
        mask[l] = active
        any_active = any_active or active
        nk = n_knots[l]
        spacing, inv_spacing = counters[C_SPACING, l], block[l]
        segment, position = counters[C_SEGMENT, l], counters[C_POSITION, l]
        seg_b, pos_b = (segment, position + 1) if position + 1 < spacing else (segment + 1, 0)
        speed_a = _knot(speed_knots, nk, l, segment, position, inv_spacing)
        speed_b = _knot(speed_knots, nk, l, seg_b, pos_b, inv_spacing)
        torque_a = _knot(torque_knots, nk, l, segment, position, inv_spacing)
        torque_b = _knot(torque_knots, nk, l, seg_b, pos_b, inv_spacing)
        if active:
            counters[C_SEGMENT, l], counters[C_POSITION, l] = seg_b, pos_b
        accel = (speed_b - speed_a) * block[LANES + l]
        step[ST_SPEED_A * LANES + l], step[ST_SPEED_B * LANES + l] = speed_a, speed_b
        step[ST_TORQUE_A * LANES + l], step[ST_TORQUE_B * LANES + l] = torque_a, torque_b
        step[ST_ACCEL * LANES + l] = accel
        step[ST_ANGLE * LANES + l] = angle[l]
        if torque_a != terms_at[l] or accel != terms_at[LANES + l]:  # steady: as the step before
            terms_at[l], terms_at[LANES + l] = torque_a, accel
            terms[l], terms[LANES + l] = _torque_terms_lane(torque_a, accel, PL, l)
        inputs[IN_ANGLE * LANES + l] = angle[l]
        inputs[IN_ADVANCE * LANES + l] = 0.0
        inputs[IN_SPEED * LANES + l] = speed_a
        inputs[IN_ACCEL * LANES + l] = accel
        inputs[IN_TORQUE * LANES + l] = torque_a
        inputs[IN_LOAD * LANES + l] = terms[l]
        inputs[IN_DAMPING * LANES + l] = terms[LANES + l]
    return any_active


@vectorized_inline
def _split_at_events(dt, PL, step, mesh, mask, flags):
    """Each active lane's first part of the step: to its mesh event (kernel._mesh_event_split,
    from the mesh values ``mesh`` of the step start), or the whole step, into ``step``; flags[l]
    = 1 where lane l has an event. Returns whether any lane has one. (``step`` and ``mesh`` are
    arguments of their own: see :func:`_settle_lanes`.)"""
    for l in range(LANES):
        h = dt[l]
        speed_a, speed_b = step[ST_SPEED_A * LANES + l], step[ST_SPEED_B * LANES + l]
        torque_a, torque_b = step[ST_TORQUE_A * LANES + l], step[ST_TORQUE_B * LANES + l]
        split = _event_split_lane(mesh, l, speed_a, speed_b, h, PL)
        split = select(PL[K_CONST * LANES + l] <= 0.0, split, math.nan)
        event = mask[l] & (not math.isnan(split))
        step[ST_SPLIT * LANES + l] = select(event, split, math.nan)
        step[ST_H * LANES + l] = select(event, split, h)
        step[ST_SPEED_E * LANES + l] = select(event, speed_a + (speed_b - speed_a) * (split / h), speed_b)
        step[ST_TORQUE_E * LANES + l] = select(event, torque_a + (torque_b - torque_a) * (split / h), torque_b)
        flags[l] = event
    events = 0
    for l in range(LANES):
        events += flags[l]
    return events > 0


@compiled
def _rest_of_step_lane(l, Y, dt, pairs, sizes, work):
    """kernel.rest_of_step for lane l alone, whose step held a mesh event: from the event
    (state, angle and rotation after the first part, speed ST_SPEED_E, torque ST_TORQUE_E) to
    the step's end, by the single-pair kernel itself on the lane's own parameter vector and
    table (``pairs[l]``: P, then the table; ``sizes[l]``: their lengths). 2-3 % of a lane's
    steps hold an event, but with 8 lanes 14-22 % of the lockstep steps hold one: a vector
    pass would step all 8 lanes for it, and the lane loop's body run for one lane costs
    twice the kernel's right-hand side (it evaluates both arms of every select)."""
    step = work[W_STEP * LANES:W_MESH * LANES]
    rot = work[W_ROT * LANES:W_ROT_END * LANES]
    y = work[W_KERNEL * LANES:W_KERNEL * LANES + NSTATE]
    rot_l = work[W_KERNEL * LANES + NSTATE:W_KERNEL * LANES + NSTATE + 4]
    kernel_work = work[W_KERNEL * LANES + NSTATE + 4:W_KERNEL * LANES + NSTATE + 4 + WORK_SIZE]
    n_params, n_table = sizes[l, 0], sizes[l, 1]
    for i in range(NSTATE):
        y[i] = Y[i * LANES + l]
    for a in range(4):
        rot_l[a] = rot[a * LANES + l]
    angle = rest_of_step(y, step[ST_ANGLE * LANES + l], rot_l, step[ST_SPEED_E * LANES + l],
                         step[ST_SPEED_B * LANES + l], step[ST_TORQUE_E * LANES + l], step[ST_TORQUE_B * LANES + l],
                         step[ST_ACCEL * LANES + l], dt[l] - step[ST_SPLIT * LANES + l], pairs[l, :n_params],
                         pairs[l, n_params:n_params + n_table], kernel_work)
    for i in range(NSTATE):
        Y[i * LANES + l] = y[i]
    for a in range(4):
        rot[a * LANES + l] = rot_l[a]
    step[ST_ANGLE * LANES + l] = angle


@compiled
def _set_inputs(inputs, l, angle, advance, speed, accel, torque, load, damping):
    """Lane l's IN_* inputs of a right-hand side evaluation."""
    inputs[IN_ANGLE * LANES + l] = angle
    inputs[IN_ADVANCE * LANES + l] = advance
    inputs[IN_SPEED * LANES + l] = speed
    inputs[IN_ACCEL * LANES + l] = accel
    inputs[IN_TORQUE * LANES + l] = torque
    inputs[IN_LOAD * LANES + l] = load
    inputs[IN_DAMPING * LANES + l] = damping


@vectorized_inline
def _settle_lanes(Y, PL, step, inv_wrap, wrapped, mask, flags):
    """After a step, in each lane with mask: kernel._remove_rigid_rotation, the blow-up check
    (flags[l] = 1: kernel._blown_up) and the nominal angle ST_ANGLE of ``step`` wrapped (by
    ``inv_wrap`` = 1 / the wrap) into ``wrapped``; lanes without mask keep their state. One
    lane loop of selects. (Three arguments, not three slices of one work array: a store into
    a slice of an argument that the loop also reads kept LLVM from vectorizing it.)"""
    for l in range(LANES):
        active = mask[l]
        weight1, weight2, inv_mass = PL[RIGID_W1 * LANES + l], PL[RIGID_W2 * LANES + l], PL[RIGID_INV_MASS * LANES + l]
        inv_rb1, inv_rb2 = PL[INV_RB1 * LANES + l], PL[INV_RB2 * LANES + l]
        for j1, j2 in ((TZ1, TZ2), (VTZ1, VTZ2)):
            a, b = Y[j1 * LANES + l], Y[j2 * LANES + l]
            r = (weight1 * a - weight2 * b) * inv_mass
            Y[j1 * LANES + l] = select(active, a - r * inv_rb1, a)
            Y[j2 * LANES + l] = select(active, b + r * inv_rb2, b)
        bad = False
        for i in range(NSTATE):
            bad = bad | (not math.isfinite(Y[i * LANES + l]))
        limit = PL[BLOWUP * LANES + l]
        torsion = PL[RB1 * LANES + l] * Y[TZ1 * LANES + l] + PL[RB2 * LANES + l] * Y[TZ2 * LANES + l]
        bad = bad | (abs(torsion) > limit) | (abs(Y[X1 * LANES + l]) > limit) | (abs(Y[Y1 * LANES + l]) > limit)
        bad = bad | (abs(Y[X2 * LANES + l]) > limit) | (abs(Y[Y2 * LANES + l]) > limit)
        flags[l] = active & bad
        new_angle = step[ST_ANGLE * LANES + l]
        wrap = PL[WRAP1 * LANES + l]
        r = new_angle - wrap * floor(new_angle * inv_wrap[l])
        wrapped[l] = select(r >= wrap, r - wrap, r)


@compiled_inline
def _finish_steps(Y, angle, counters, PL, out, work, resync, mask, flags):
    """After a step, in each active lane: the rigid rotation removed and the blow-up check
    (:func:`_settle_lanes`; a blown-up lane gets its last good state back and is parked), the
    nominal angle wrapped and its rotation resynced, the sample counter (a sample pending
    for the next first slope), the block's end (parked). Returns whether a lane was parked."""
    rot = work[W_ROT * LANES:W_ROT_END * LANES]
    last = work[W_LAST * LANES:W_ROT * LANES]
    step = work[W_STEP * LANES:W_MESH * LANES]
    wrapped = work[W_WRAPPED * LANES:W_KERNEL * LANES]
    _settle_lanes(Y, PL, step, work[(W_BLOCK + 2) * LANES:W_WRAPPED * LANES], wrapped, mask, flags)
    finished = False
    for l in range(LANES):
        if counters[C_ACTIVE, l] == 0:
            continue
        if flags[l]:
            for i in range(NSTATE):
                Y[i * LANES + l] = last[i * LANES + l]
            counters[C_STATUS, l] = STATUS_BLOWUP
            counters[C_ACTIVE, l] = 0
            finished = True
            continue
        r = wrapped[l]
        angle[l] = r
        counters[C_RESYNC, l] -= 1
        if counters[C_RESYNC, l] == 0 or r != step[ST_ANGLE * LANES + l]:
            _nominal_rotation_lane(r, PL, l, rot)
        if counters[C_RESYNC, l] == 0:
            counters[C_RESYNC, l] = resync
        counters[C_DONE, l] += 1
        counters[C_SAMPLE, l] -= 1
        if counters[C_SAMPLE, l] == 0:
            counters[C_SAMPLE, l] = counters[C_STRIDE, l]
            row = counters[C_ROWS, l]
            if row < out.shape[2]:
                counters[C_PENDING, l] = row + 1
                counters[C_ROWS, l] = row + 1
        if counters[C_DONE, l] == counters[C_STEPS, l]:
            counters[C_ACTIVE, l] = 0
            finished = True
    return finished


@compiled
def _start_blocks(angle, n_knots, dt, counters, PL, work, resync):
    """Start the block of every active lane with C_FRESH: its counters, the nominal rotation
    at its angle, the cached torque terms forgotten, and the block's constants (1 / knot
    spacing, 1 / dt, 1 / the angle's wrap), computed once a block, not once a step."""
    rot = work[W_ROT * LANES:W_ROT_END * LANES]
    terms_at = work[W_TERMS_AT * LANES:W_TERMS * LANES]
    block = work[W_BLOCK * LANES:W_WRAPPED * LANES]
    for l in range(LANES):
        if not (counters[C_ACTIVE, l] and counters[C_FRESH, l]):
            continue
        for c in (C_FRESH, C_DONE, C_ROWS, C_SEGMENT, C_POSITION, C_PENDING):
            counters[c, l] = 0
        counters[C_RESYNC, l] = resync
        counters[C_SAMPLE, l] = counters[C_STRIDE, l]
        counters[C_STATUS, l] = STATUS_OK
        terms_at[l] = math.nan
        _nominal_rotation_lane(angle[l], PL, l, rot)
        nk, steps = n_knots[l], counters[C_STEPS, l]
        counters[C_SPACING, l] = max(steps // (nk - 1) if nk > 1 else steps, 1)
        block[l] = 1.0 / counters[C_SPACING, l]
        block[LANES + l] = 1.0 / dt[l]
        block[2 * LANES + l] = 1.0 / PL[WRAP1 * LANES + l]


@compiled
def run_lanes(Y, angle, speed_knots, torque_knots, n_knots, dt, counters, PL, teeth, TL, tn, pairs, sizes, out, work,
              flags, mask, resync, max_steps):
    """Advance every active lane in lockstep, each by the steps left in its block, at most
    ``max_steps`` steps; returns after the step in which a lane finished its block (or blew
    up), or after ``max_steps``. Returns the number of lockstep steps taken.

    Each lane's block is what one kernel.run_block call computes: C_STEPS steps of dt[l] (s)
    from state Y[i * LANES + l] (i < NSTATE) at nominal angle angle[l] (rad), with
    speed_knots[l, :n_knots[l]] (rad/s) and torque_knots[l, :n_knots[l]] (N m) as run_block's
    knots, a sample every C_STRIDE steps into out[l, :NOUT, row] (channel-major: a lane's
    channel is contiguous, what the summaries read); ``counters`` (N_COUNTERS,
    LANES) keeps where each lane is between calls (a lane with C_FRESH starts its block:
    rotation, knots, sample and resync counters). A lane that blows up gets C_STATUS =
    STATUS_BLOWUP, its last good state and angle, and is parked (C_ACTIVE 0), as is a lane
    whose block is done. PL, teeth, TL, tn: see :func:`rhs_lanes`; pairs, sizes: each lane's
    own P and table (:func:`_rest_of_step_lane`); work: WORK_ROWS * LANES
    float64; flags: (LANES,) int64; mask: (LANES,) bool.

    A sample is the mesh values of the state after its step at that step's end speed and
    torque, which are the next step's first slope's too (the mesh values do not depend on
    the acceleration): that evaluation writes it, where kernel._write_sample evaluates the
    right-hand side once more; before a return the pending samples get their own
    (:func:`_flush_samples`).
    """
    rot = work[W_ROT * LANES:W_ROT_END * LANES]
    last = work[W_LAST * LANES:W_ROT * LANES]
    inputs = work[W_INPUTS * LANES:W_STEP * LANES]
    mesh = work[W_MESH * LANES:W_SINK * LANES]
    stage1 = work[W_STAGE1 * LANES:W_STAGE2 * LANES]
    _start_blocks(angle, n_knots, dt, counters, PL, work, resync)
    taken = 0
    finished = False
    while taken < max_steps and not finished:
        if not _step_inputs_lanes(angle, speed_knots, torque_knots, n_knots, dt, counters, PL, work, mask):
            break
        for i in range(NSTATE * LANES):
            last[i] = Y[i]
        # the first slope, whose mesh values say where the flanks in contact are, and are the
        # samples of the step before
        rhs_lanes(Y, inputs, rot, PL, teeth, TL, tn, stage1, mesh, flags, work[W_SCRATCH * LANES:W_BLOCK * LANES], True)
        _take_samples(mesh, counters, out)
        any_split = _split_at_events(dt, PL, work[W_STEP * LANES:W_MESH * LANES], mesh, mask, flags)
        _rk4_lanes(Y, work[W_STEP * LANES:W_MESH * LANES], rot, PL, teeth, TL, tn, work, flags, mask)
        if any_split:  # the part after the event, in the lanes with one
            for l in range(LANES):
                if not math.isnan(work[(W_STEP + ST_SPLIT) * LANES + l]):
                    _rest_of_step_lane(l, Y, dt, pairs, sizes, work)
        finished = _finish_steps(Y, angle, counters, PL, out, work, resync, mask, flags)
        taken += 1
    _flush_samples(Y, angle, counters, PL, teeth, TL, tn, out, work, flags)
    return taken
