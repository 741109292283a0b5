"""Steady state at an operating point: the block stepper run until the response has settled.

:func:`simulate` runs one operating point (constant speed and torque) from the static
equilibrium until the response has settled, then records a whole number of mesh periods.
"""

from __future__ import annotations

import inspect
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..analysis.measures import RIG_CHANNELS, ate_angle, rig_statistics
from ..core import layout as lay
from ..errors import UserError
from ..model.gear_pair import GearPair
from ..model.modal import SteadyStateDistance, decay_time
from ..units import RPM
from .stepper import Stepper



@dataclass
class SimulationResult:
    """Time histories and summary of one operating point (SI units).

    ``time`` (s) from the start of the record; ``force`` mesh force (N); ``dte`` (m);
    ``stiffness`` effective mesh stiffness (N/m); ``backlash`` dynamic backlash (m);
    ``pressure_angle`` (rad); ``center_distance`` (m); ``case`` contact case (docs/model.md §4,
    sign = side, 0 = no contact or flanks parting); ``deflection`` elastic mesh deflection (m).
    What a rig measures: ``ate`` the angular transmission error rb1 thz1 + rb2 thz2 as shaft
    encoders report it (m along the line of action; ``ate_angle2`` the same as gear 2's angle,
    rad); ``bearing_x1`` ... ``bearing_y2`` the force on each gear's bearing (N).
    ``speed`` is gear 1 speed (rad/s), ``torque`` the input torque (N m).
    ``status`` is "ok" or "blowup"; ``steady`` says whether the settling criterion was met.
    """

    speed: float
    torque: float
    relief: str
    dt: float
    time: np.ndarray
    force: np.ndarray
    dte: np.ndarray
    stiffness: np.ndarray
    backlash: np.ndarray
    pressure_angle: np.ndarray
    center_distance: np.ndarray
    case: np.ndarray
    deflection: np.ndarray
    ate: np.ndarray
    bearing_x1: np.ndarray
    bearing_y1: np.ndarray
    bearing_x2: np.ndarray
    bearing_y2: np.ndarray
    base_radius2: float
    mesh_frequency: float
    status: str = "ok"
    message: str = ""
    steady: bool = True
    settle_time: float = 0.0
    summary: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.status == "ok"

    @property
    def ate_angle2(self) -> np.ndarray:
        """Angular transmission error as gear 2's angle (rad)."""
        return ate_angle(self.ate, self.base_radius2)

    def channels(self) -> dict:
        """The rig channels (analysis.measures.RIG_CHANNELS) by name, SI."""
        return {name: getattr(self, name) for name in RIG_CHANNELS}

    CSV_HEADER = ("time_s,mesh_force_N,dte_m,mesh_stiffness_N_per_m,backlash_m,pressure_angle_rad,center_distance_m,"
                  "contact_case,mesh_deflection_m,ate_m,ate_gear2_urad,bearing_x1_N,bearing_y1_N,bearing_x2_N,"
                  "bearing_y2_N")

    def table(self) -> np.ndarray:
        """Columns of :attr:`CSV_HEADER`: time, force, dte, stiffness, backlash, pressure angle,
        centre distance, case, then what a rig measures (deflection, ATE in m and in urad of
        gear 2, bearing forces)."""
        return np.column_stack([self.time, self.force, self.dte, self.stiffness, self.backlash,
                                self.pressure_angle, self.center_distance, self.case, self.deflection,
                                self.ate, self.ate_angle2 * 1e6, self.bearing_x1, self.bearing_y1,
                                self.bearing_x2, self.bearing_y2])

    def save_csv(self, path) -> None:
        np.savetxt(path, self.table(), delimiter=",", header=self.CSV_HEADER, comments="")

    def format_summary(self) -> str:
        s = self.summary
        lines = [
            f"operating point: {self.speed / RPM:.0f} r/min, {self.torque:.0f} N m, relief {self.relief!r}",
            f"status: {self.status}{' (' + self.message + ')' if self.message else ''}; "
            f"steady: {'yes' if self.steady else 'NO'} after {self.settle_time * 1e3:.1f} ms",
            f"time step: {self.dt * 1e6:.3f} us; mesh frequency: {self.mesh_frequency:.1f} Hz",
        ]
        if s:
            lines += [
                f"mean mesh force: {s['mean_force']:.1f} N (T1/rb1 = {s['nominal_force']:.1f} N)",
                f"peak-to-peak mesh force: {s['p2p_force']:.1f} N",
                f"DTE rms: {s['dte_rms'] * 1e6:.3f} um (about its mean {s['dte_mean'] * 1e6:.3f} um)",
                f"mean mesh stiffness: {s['mean_stiffness']:.4g} N/m",
                f"separation: {s['separation_fraction'] * 100:.2f} % of the time; "
                f"back-side contact: {s['back_contact_fraction'] * 100:.2f} %",
                f"angular transmission error: {s['ate_p2p'] * 1e6:.3f} um peak-to-peak "
                f"({s['ate_p2p'] / self.base_radius2 * 1e6:.2f} urad of gear 2), rms {s['ate_rms'] * 1e6:.3f} um",
                f"bearing force, peak-to-peak: gear 1 x {s['bearing_x1_p2p']:.1f} N, y {s['bearing_y1_p2p']:.1f} N; "
                f"gear 2 x {s['bearing_x2_p2p']:.1f} N, y {s['bearing_y2_p2p']:.1f} N",
            ]
        return "\n".join(lines)


def summarize(force, dte, stiffness, case, nominal_force: float, channels: dict | None = None) -> dict:
    """Mean and peak-to-peak mesh force (N), DTE rms about its mean (m), contact fractions;
    with ``channels`` (rig channels by name) their mean, peak-to-peak and rms too."""
    return {
        "mean_force": float(np.mean(force)),
        "nominal_force": float(nominal_force),
        "p2p_force": float(np.ptp(force)),
        "dte_mean": float(np.mean(dte)),
        "dte_rms": float(np.std(dte)),
        "mean_stiffness": float(np.mean(stiffness)),
        "separation_fraction": float(np.mean(case == 0)),
        "back_contact_fraction": float(np.mean(case < 0)),
    } | (rig_statistics(channels) if channels else {})


# Bytes of sampled output one operating point may hold (the windows kept for an unsettled
# response, plus the one being computed and the concatenated record): a quarter of a 16 GiB
# machine, and far above any point of the study (about 0.3 GiB at 2500 r/min).
MAX_RECORD_BYTES = 4 * 2**30


def _check_memory(pair: GearPair, speed: float, window_steps: int, stride: int, dt: float, windows: int) -> None:
    """Refuse, before allocating, a point whose record would exceed MAX_RECORD_BYTES."""
    need = (windows + 2) * (window_steps // max(stride, 1)) * lay.NOUT * 8
    if need > MAX_RECORD_BYTES:
        window = window_steps * dt
        cause = (f"a window is the hunting period, {pair.hunting_mesh_periods} mesh periods = {window:.3g} s "
                 f"of {dt * 1e6:.3g} us steps" if pair.is_eccentric else f"a window is {window:.3g} s of {dt * 1e6:.3g} us steps")
        raise UserError(f"speed {speed / RPM:g} r/min needs {need / 2**30:.6g} GiB of samples ({cause}); allowed at "
                        f"most {MAX_RECORD_BYTES / 2**30:.0f} GiB: raise the speed (or remove the eccentricity)")


@dataclass
class _Plan:
    """How one operating point is run: RK4 step dt (s), steps of the warm-up and of a settling
    window, mesh frequency (Hz)."""

    dt: float
    warmup_steps: int
    window_steps: int
    mesh_frequency: float


def _plan(pair: GearPair, speed: float, dt: float | None, record_periods: int, stride: int,
          unsettled_windows: int, warmup: float | None) -> _Plan:
    """Whole mesh periods per window, and a whole number of steps per mesh period; with
    eccentricity the response repeats only after the hunting period (lcm(z1, z2) mesh
    periods), so a window spans that. The warm-up (``warmup`` s, None for the pair's
    slowest linearized mode's decay to 1e-3, :func:`..model.modal.decay_time`) is whole mesh
    periods too. Refuses a point whose record would not fit in memory.

    Why a warm-up: a point starts from the static equilibrium, and its first window would hold
    that start's free vibration; two windows then differ by more than the settling tolerance
    and a third is needed, or, in a short window, a decaying response passes the test. After
    the warm-up (39-46 ms for the study pair) the free vibration is under 1e-3 of the start: of
    the README sweep's points, those at 600, 1000, 2000 and 3000 r/min (three reliefs) took
    three windows without it, two with it, and the same peak-to-peak force to 0.1 N."""
    step = float(dt or pair.dt)
    warmup = decay_time(pair) if warmup is None else warmup
    if not warmup >= 0.0:
        raise ValueError(f"warmup {warmup} s: allowed 0 s or more (None: the pair's own decay time)")
    f_mesh = pair.mesh_frequency(speed)
    if f_mesh > 0:
        periods = pair.hunting_mesh_periods if pair.is_eccentric or pair.has_tooth_data else record_periods
        periods = max(periods, math.ceil(0.002 * f_mesh))
        steps_per_period = max(int(math.ceil(1.0 / (f_mesh * step))), 4)
        step = 1.0 / (f_mesh * steps_per_period)
        window_steps = periods * steps_per_period
        warmup_steps = math.ceil(warmup * f_mesh - 1e-9) * steps_per_period
    else:
        window_steps = max(int(0.002 / step), 16)
        warmup_steps = math.ceil(warmup / step - 1e-9)
    _check_memory(pair, speed, window_steps, stride, step, unsettled_windows)
    return _Plan(step, warmup_steps, window_steps, f_mesh)


class _Settling:
    """simulate's settling criterion over the windows of one point (see :func:`simulate`):
    ``options`` holds simulate's settle_tolerance, min_settle, max_settle and unsettled_windows;
    ``distance``: the point's :class:`..model.modal.SteadyStateDistance` over a window."""

    def __init__(self, pair: GearPair, torque: float, options: dict, distance: SteadyStateDistance):
        self.scale = max(abs(torque / pair.geometry.rb1), 1.0)
        self.tolerance, self.min_settle = options["settle_tolerance"], options["min_settle"]
        self.max_settle, self.unsettled_windows = options["max_settle"], options["unsettled_windows"]
        self.distance = distance
        self.previous = None
        self.windows = 0
        self.steady = False
        self.recent = []  # the last windows: an aperiodic response is summarised over all of them

    def add(self, rows: np.ndarray, time: float, start: np.ndarray, end: np.ndarray) -> bool:
        """A window's rows, ``time`` (s) at its end, the state at its ``start`` and ``end``
        (layout.NSTATE); True when the point is done."""
        self.recent = (self.recent + [rows])[-self.unsettled_windows:]
        force = rows[:, lay.OUT_FORCE]
        now = (float(np.ptp(force)), float(np.mean(force)))
        if time >= self.min_settle:
            # the window's start on the periodic response to within half the tolerance: its
            # samples are those of the steady response to within it, and the next window
            # would repeat them (the same test as two windows agreeing, one window sooner)
            returned = self.distance(start, end) < 0.5 * self.tolerance
            agreed = self.previous is not None and abs(now[0] - self.previous[0]) < self.tolerance * self.scale \
                and abs(now[1] - self.previous[1]) < self.tolerance * self.scale
            if returned or agreed:
                self.steady = True
                return True
        self.windows += 1
        if time >= self.max_settle and self.windows >= self.unsettled_windows:
            return True
        self.previous = now
        return False


def _result(pair: GearPair, speed: float, torque: float, plan: _Plan, settling: _Settling, rows: np.ndarray,
            blown_up: bool, sample_period: float, time: float) -> SimulationResult:
    """The SimulationResult of a point from its last window ``rows`` (or, unsettled, its recent ones)."""
    steady = settling.steady
    rows = rows if (steady or blown_up) else np.concatenate(settling.recent)
    n = rows.shape[0]
    result = SimulationResult(
        speed=speed, torque=torque, relief=pair.relief_name, dt=plan.dt, time=np.arange(n) * sample_period,
        force=rows[:, lay.OUT_FORCE], dte=rows[:, lay.OUT_DTE], stiffness=rows[:, lay.OUT_STIFFNESS],
        backlash=rows[:, lay.OUT_BACKLASH], pressure_angle=rows[:, lay.OUT_PRESSURE],
        center_distance=rows[:, lay.OUT_CENTER], case=rows[:, lay.OUT_CASE],
        deflection=rows[:, lay.OUT_DEFLECTION], ate=rows[:, lay.OUT_ATE],
        bearing_x1=rows[:, lay.OUT_BEARING_X1], bearing_y1=rows[:, lay.OUT_BEARING_Y1],
        bearing_x2=rows[:, lay.OUT_BEARING_X2], bearing_y2=rows[:, lay.OUT_BEARING_Y2],
        base_radius2=pair.geometry.rb2, mesh_frequency=plan.mesh_frequency, steady=steady,
        settle_time=time - n * sample_period,
    )
    if blown_up:
        result.status = "blowup"
        result.message = "the state diverged (non-finite or beyond the blow-up limit)"
        result.steady = False
    else:
        result.summary = summarize(result.force, result.dte, result.stiffness, result.case,
                                   torque / pair.geometry.rb1, result.channels())
    return result


def simulate(
    pair: GearPair,
    speed: float,
    torque: float,
    *,
    record_periods: int = 8,
    settle_tolerance: float = 0.005,
    min_settle: float = 0.02,
    max_settle: float = 1.0,
    unsettled_windows: int = 4,
    dt: float | None = None,
    stride: int = 1,
    warmup: float | None = None,
) -> SimulationResult:
    """Run one operating point, gear 1 speed ``speed`` (rad/s) and input torque ``torque``
    (N m), to steady state and record ``record_periods`` mesh periods.

    Settling: from the static equilibrium and a warm-up of ``warmup`` seconds (None: the
    slowest linearized mode's decay to 1e-3, :func:`..model.modal.decay_time`; whole mesh
    periods; not recorded), the response is advanced in windows of
    ``record_periods`` mesh periods (the hunting period, lcm(z1, z2) mesh periods, for an
    eccentric pair; at least 2 ms); it has settled when, after ``min_settle`` seconds, a
    window's end state says its start was on the periodic steady response to within half of
    ``settle_tolerance`` of the static mesh deflection (:class:`..model.modal.SteadyStateDistance`:
    the state returns to itself after a period of the forcing), or when the peak-to-peak and
    the mean mesh force of two consecutive windows differ by less than ``settle_tolerance`` of
    the mean force (a response that does not return, such as one with tooth separation,
    can still settle in those figures). A point that has not
    settled after ``max_settle`` seconds (and ``unsettled_windows`` windows) is reported
    with ``steady=False``, and summarised over its last ``unsettled_windows`` windows: for
    an aperiodic response (tooth separation, impacts) the peak-to-peak force is the
    envelope of a long record, which converges, not that of one window, which does not.
    """
    stepper = Stepper(pair, torque, dt)
    plan = _plan(pair, speed, stepper.dt, record_periods, stride, unsettled_windows, warmup)
    stepper.dt = plan.dt
    options = dict(settle_tolerance=settle_tolerance, min_settle=min_settle, max_settle=max_settle,
                   unsettled_windows=unsettled_windows)
    settling = _Settling(pair, torque, options, SteadyStateDistance.of(pair, torque, plan.window_steps * plan.dt))
    block = stepper.step(plan.warmup_steps, speed, torque, plan.warmup_steps) if plan.warmup_steps else None
    while block is None or not block.blown_up:
        start = stepper.state.copy()
        block = stepper.step(plan.window_steps, speed, torque, stride)
        if block.blown_up or settling.add(block.rows, stepper.time, start, stepper.state):
            break
    return _result(pair, speed, torque, plan, settling, block.rows, block.blown_up, plan.dt * stride, stepper.time)


# simulate's keywords and their defaults, which simulate_many takes for all its points
SIMULATE_OPTIONS = {name: p.default for name, p in inspect.signature(simulate).parameters.items()
                    if p.kind is inspect.Parameter.KEYWORD_ONLY}


class Stopped(RuntimeError):
    """simulate_many's ``stop`` said so: the batch was abandoned between two runs of its lanes."""


# lockstep steps between two looks at simulate_many's ``stop``: a few tenths of a second
STOP_CHECK_STEPS = 1 << 16


def simulate_many(points: list[tuple[GearPair, float, float]], finish=None, stop=None, **options) -> list:
    """:func:`simulate` of every (pair, speed (rad/s), torque (N m)) in ``points``, in their
    order, with :func:`simulate`'s keyword ``options`` for all, by the lane-batched kernel:
    core.lanes.LANES points at a time in lockstep, a lane whose point is done taking the next
    one. Each result is the one :func:`simulate` gives (to rounding: the lane kernel's fused
    multiply-adds fall where LLVM puts them) and does not depend on the points beside it (a
    resumed sweep or calibration computes the same bits). A pair the lane kernel does not
    model (simulation.lanes.lanes_can_run) runs through :func:`simulate`.

    ``finish(index, result)``, if given, is called as each point is done, and the list holds
    what it returns instead of the SimulationResult: a caller that keeps a summary holds the
    samples of the points running, not those of the whole batch (at 50 r/min a window of the
    eccentric pair is 1.2 M samples of 13 channels, 130 MB a point). ``stop()``, if given, is
    asked every STOP_CHECK_STEPS lockstep steps; when it returns True, :class:`Stopped` is
    raised (a threaded worker cannot be killed: this is how it hears of a Ctrl-C)."""
    from .lanes import LaneStepper, lanes_can_run

    finish = finish or (lambda index, result: result)

    unknown = sorted(set(options) - set(SIMULATE_OPTIONS))
    if unknown:
        raise TypeError(f"simulate_many: unknown options {unknown}; allowed {sorted(SIMULATE_OPTIONS)}")
    options = {**SIMULATE_OPTIONS, **options}
    stride = options["stride"]
    results: list = [None] * len(points)
    todo = []
    for i, (pair, speed, torque) in enumerate(points):
        if lanes_can_run(pair):
            todo.append(i)
        else:
            results[i] = finish(i, simulate(pair, speed, torque, **options))
    if not todo:
        return results
    plans = {i: _plan(points[i][0], points[i][1], options["dt"], options["record_periods"], stride,
                      options["unsettled_windows"], options["warmup"]) for i in todo}
    lanes = LaneStepper([points[i][0] for i in todo], rows=max(plans[i].window_steps // stride for i in todo))
    running: dict[int, dict] = {}  # lane -> the point it holds and where it is
    # longest windows first: the lanes that run out of points at the end (and idle, the
    # vector loop evaluates all LANES) then wait for short points, not long ones
    queue = deque(sorted(todo, key=lambda i: -plans[i].window_steps))

    def window(lane: int) -> None:
        """The next window of the point in ``lane``, from the state it is in now."""
        i = running[lane]["index"]
        _, speed, torque = points[i]
        running[lane]["start"] = lanes.Y[:, lane].copy()
        lanes.start_block(lane, plans[i].window_steps, speed, torque, stride, plans[i].window_steps // stride)

    def start(lane: int) -> None:
        if not queue:
            return
        i = queue.popleft()
        pair, speed, torque = points[i]
        plan = plans[i]
        lanes.load(lane, pair, pair.static_state(torque, 0.0), 0.0, plan.dt)
        distance = SteadyStateDistance.of(pair, torque, plan.window_steps * plan.dt)
        running[lane] = dict(index=i, time=0.0, settling=_Settling(pair, torque, options, distance))
        if plan.warmup_steps:  # its one row is not read: the next block writes over it
            running[lane]["warming"] = True
            lanes.start_block(lane, plan.warmup_steps, speed, torque, plan.warmup_steps, 1)
        else:
            window(lane)

    for lane in range(lanes.lanes):
        start(lane)
    while running:
        if stop is not None and stop():
            raise Stopped("stopped by its caller")
        lanes.run(STOP_CHECK_STEPS)
        for lane in list(running):
            if lanes.active(lane):
                continue
            point = running[lane]
            i = point["index"]
            pair, speed, torque = points[i]
            plan = plans[i]
            blown_up = lanes.status(lane) == lay.STATUS_BLOWUP
            if point.pop("warming", False):
                point["time"] += plan.warmup_steps * plan.dt
                if not blown_up:
                    window(lane)
                    continue
                rows = lanes.rows(lane, 1)
            else:
                point["time"] += plan.window_steps * plan.dt
                rows = lanes.rows(lane, plan.window_steps // stride)
            if blown_up or point["settling"].add(rows, point["time"], point["start"], lanes.Y[:, lane]):
                results[i] = finish(i, _result(pair, speed, torque, plan, point["settling"], rows, blown_up,
                                               plan.dt * stride, point["time"]))
                del running[lane]
                start(lane)
            else:
                window(lane)
    return results
