"""The ensemble twin: members whose parameters are drawn from what is known of them, stepped
under the same inputs, and the band their predictions span.

What is known comes from the configuration's ``uncertainty:`` section: a calibration's
estimates and covariance (``gear-vibration calibrate`` writes it into the calibrated YAML), or
relative spreads given by hand (config.UncertaintyConfig). Member 0 is the nominal twin, the
configuration as written, and computes what a twin without an ensemble computes (to rounding
in the lockstep, below; bit for bit on its own kernel); members 1..N-1 are draws from a normal
distribution in the covariance's scaled coordinates (ln of the value for a positive quantity:
log-normal draws, which stay positive), clipped to the parameters' bounds.

Every member runs at the nominal pair's time step, so their samples fall at the same times
and a band is taken sample by sample: the 5th, 50th and 95th percentiles (:data:`PERCENTILES`)
of mesh force and DTE at each output sample of a block, and of the summary's statistics
(peak-to-peak force, DTE rms, mean force, each mesh-order amplitude) at each summary. A member
whose block blew up is left out of that block's band (``members`` says how many are in it).

Where the lane kernel models the pair (simulation.lanes.lanes_can_run), every member, the
nominal in lane 0, steps in one lockstep (simulation.lanes.LaneGroup, 8 members to a
lockstep), in a thread of the ensemble's own: each lane equals the single-pair kernel to
rounding, not bit for bit (its fused multiply-adds fall elsewhere; test_lanes.py). With the
nominal on its own kernel beside the lockstep, an ensemble of 8 cost the lockstep plus a fifth
(its eighth lane an idle copy): in lane 0 it runs 1.29 times as fast, alternating the two on one
core (docs/ensemble.md). Where it does not (a seeded fault, a parabolic relief) every member
steps on its own kernel, and with 9, 17, ... members the nominal does (it would take a lockstep
of 8 lanes alone): the drawn members in that thread while the caller's computes the nominal's.
The kernels release the GIL, so a node behind the clock records the block before while the
ensemble's thread computes the next (``run``'s ``meanwhile``: with 8 members the recording had
come after their 15-17 ms, now beside them; the demo's overruns 308-854 -> 0-22 in three
alternating runs). Each member's arithmetic is its own, so the results are the same bits in
either thread.
"""

from __future__ import annotations

import math
import re
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..config import ConfigError, StudyConfig, UncertainParameter, parse_config
from ..model.design import check_design
from ..model.gear_pair import GearPair

PERCENTILES = (5.0, 50.0, 95.0)  # %: the band's low edge, its median and its high edge
SUMMARY_BAND_KEYS = ("p2p_force", "dte_rms", "mean_force")


@dataclass
class BlockBand:
    """The members' spread over one block, sample by sample: rows are :data:`PERCENTILES`."""

    members: int        # members in the band (those whose block did not blow up), nominal included
    force: np.ndarray   # N, shape (3, samples)
    dte: np.ndarray     # m, shape (3, samples)


ESTIMATE_TOLERANCE = 0.01  # relative: an uncertain parameter's estimate against the configuration's value


# -- drawing the members ------------------------------------------------------------------
def _scaled(p: UncertainParameter, value):
    return np.log(value) if p.scaling == "log" else (np.asarray(value) - p.lower) / (p.upper - p.lower)


def _unscaled(p: UncertainParameter, u):
    return np.exp(u) if p.scaling == "log" else p.lower + np.asarray(u) * (p.upper - p.lower)


def draw_values(cfg: StudyConfig, count: int, seed: int = 0) -> np.ndarray:
    """``count`` draws (rows, SI) of the uncertain parameters of ``cfg.uncertainty``, normal in
    the scaled coordinates around the estimates, clipped to the bounds."""
    unc = cfg.uncertainty
    params = unc.parameters
    centre = np.array([_scaled(p, p.estimate) for p in params], dtype=float)
    cov = np.array(unc.scaled_covariance(), dtype=float)
    # eigh, not Cholesky: a calibration's covariance may be singular (a combination the data fix)
    u = np.random.default_rng(seed).multivariate_normal(centre, cov, size=count, method="eigh")
    values = np.empty_like(u)
    with np.errstate(over="ignore"):  # a draw far out in ln(value): clipped to the bound below
        for j, p in enumerate(params):
            values[:, j] = np.clip(_unscaled(p, u[:, j]), p.lower, p.upper)
    return values


def _locate(data: dict, name: str) -> tuple:
    """Where the config field ``name`` ("a.b", "a.b[0]"; SI) is in a model_dump: (the dict
    holding it, its key, the index [0]/[1] or None, its value, a number or a pair)."""
    m = re.fullmatch(r"([A-Za-z_][\w.]*?)(?:\[([01])\])?", name)
    if not m:
        raise ConfigError(f"uncertainty.parameters: {name!r} is not a configuration path (PATH, PATH[0], PATH[1])")
    *parents, leaf = m.group(1).split(".")
    node = data
    try:
        for key in parents:
            node = node[key]
        old = node[leaf]
    except (KeyError, TypeError):
        raise ConfigError(f"uncertainty.parameters: {name!r} is no configuration field; allowed a field path of "
                          "the gear pair configuration, as calibrate --fit takes it (e.g. mesh.zeta_m)") from None
    index = None if m.group(2) is None else int(m.group(2))
    if not isinstance(old, (list, tuple)) and (index is not None or isinstance(old, bool)
                                               or not isinstance(old, (int, float))):
        raise ConfigError(f"uncertainty.parameters: {name!r} is not a single number of the configuration; allowed "
                          "a number's path (e.g. mesh.zeta_m) or a pair's (supports.bearing_stiffness, [0], [1])")
    return node, leaf, index, old


def _field_value(data: dict, name: str) -> float:
    """The config field ``name``'s value in a model_dump (a pair named whole: its first; SI)."""
    _, _, index, old = _locate(data, name)
    return float(old[index or 0] if isinstance(old, (list, tuple)) else old)


def _set_field(data: dict, name: str, value: float) -> None:
    """Set the config field ``name`` in a model_dump (a pair named whole keeps its ratio)."""
    node, leaf, index, old = _locate(data, name)
    if isinstance(old, (list, tuple)):
        pair = list(old)
        if index is not None:
            pair[index] = value
        else:
            pair = [value, value * (old[1] / old[0] if old[0] else 1.0)]
        node[leaf] = tuple(pair)
    else:
        node[leaf] = value


def member_configs(cfg: StudyConfig, n: int, seed: int = 0) -> list[StudyConfig]:
    """``n`` configurations: ``cfg`` itself, then n - 1 drawn from ``cfg.uncertainty``."""
    if n > 1 and cfg.uncertainty is None:
        raise ConfigError(f"ensemble = {n}: the gear pair configuration has no uncertainty: section to draw members "
                          "from; allowed: ensemble 1, or a configuration with one (gear-vibration calibrate writes it "
                          "into the calibrated YAML; docs/ensemble.md gives spreads by hand)")
    if n > 1:
        _check_bounds(cfg)
    members = [cfg]
    for row in (draw_values(cfg, n - 1, seed) if n > 1 else []):
        members.append(_with_values(cfg, zip(cfg.uncertainty.parameters, row)))
    return members


def _with_values(cfg: StudyConfig, values) -> StudyConfig:
    """``cfg`` with each (UncertainParameter, value SI) of ``values`` set, checked."""
    data = cfg.model_dump()
    for p, v in values:
        _set_field(data, p.name, float(v))
    return check_design(parse_config(data))


def _check_bounds(cfg: StudyConfig) -> None:
    """Every parameter's bounds, each alone, make a valid configuration (as calibrate's --fit
    bounds must): a draw clipped to them is then one too, whatever the seed. A name that is no
    field is said as such first, not as bounds that make no valid configuration."""
    data = cfg.model_dump()
    for p in cfg.uncertainty.parameters:
        # the draws centre on the estimate, member 0 is the configuration as written: apart,
        # the band would lie beside the nominal twin. 1 %: a calibrated file's rounding passes
        value = _field_value(data, p.name)
        if not math.isclose(p.estimate, value, rel_tol=ESTIMATE_TOLERANCE):
            raise ConfigError(f"uncertainty.parameters: {p.name} estimate {p.estimate:.6g} is not the configuration's "
                              f"value {value:.6g} (SI); allowed an estimate within 1 % of it (the nominal member is "
                              "the configuration as written, the draws centre on the estimate)")
    for p in cfg.uncertainty.parameters:
        for end, value in (("lower", p.lower), ("upper", p.upper)):
            try:
                _with_values(cfg, [(p, value)])
            except ConfigError as exc:
                detail = str(exc).splitlines()[-1].strip()
                raise ConfigError(f"uncertainty.parameters: {p.name} {end} {value:.6g} is not a valid configuration "
                                  f"({detail}); allowed bounds within the field's range") from None


def member_pairs(pair: GearPair, n: int, seed: int = 0) -> list[GearPair]:
    """The nominal ``pair`` and n - 1 drawn members, all at the nominal pair's time step (so
    that their samples fall together)."""
    pairs = [pair]
    for cfg in member_configs(pair.config, n, seed)[1:]:
        timed = cfg.model_copy(update={"solver": cfg.solver.model_copy(update={"time_step": pair.dt})})
        pairs.append(GearPair.from_config(timed, pair.relief_name))
    return pairs


# -- the band ------------------------------------------------------------------------------
def block_band(blocks: list) -> BlockBand:
    """The band of one block over the members (``blocks[0]`` the nominal's); blown-up ones left out."""
    good = [b for b in blocks if not b.blown_up] or blocks[:1]
    force = np.percentile(np.stack([b.force for b in good]), PERCENTILES, axis=0)
    dte = np.percentile(np.stack([b.dte for b in good]), PERCENTILES, axis=0)
    return BlockBand(members=len(good), force=force, dte=dte)


def summary_band(summaries: list[dict]) -> dict:
    """The band of a summary over the members: for each of :data:`SUMMARY_BAND_KEYS` and for
    ``orders`` (mesh-order amplitudes, N) the :data:`PERCENTILES` (rows), and ``members``."""
    good = [s for s in summaries if s]
    band = {key: np.percentile([s[key] for s in good], PERCENTILES) for key in SUMMARY_BAND_KEYS}
    band["orders"] = np.percentile(np.stack([s["orders"] for s in good]), PERCENTILES, axis=0)
    band["members"] = len(good)
    return band


def _timed(compute, members: list) -> tuple[list, float]:
    """([compute(m) for m in members], its wall time (s))."""
    t0 = time.perf_counter()
    results = [compute(m) for m in members]
    return results, time.perf_counter() - t0


class EnsembleTwin:
    """N :class:`~.twin.OnlineTwin` members (``members[0]`` the nominal twin) under the same
    inputs (see the module docstring); :func:`~.twin.build_twin` makes them.

    It stands where a twin stands (the node, the replay): it reads as the nominal member
    (:data:`NOMINAL_READS`), and :meth:`run`, :meth:`advance_many` and :meth:`summary` return
    the nominal's blocks and summaries with the band attached (``block.band``, ``summary["band"]``).
    """

    # what the ensemble reads as its nominal member: its timing, its clock, its inputs
    NOMINAL_READS = frozenset({"pair", "dt", "stride", "steps", "block_duration", "sample_period", "time",
                               "simulated", "speed", "torque", "n_orders", "initial_torque", "stepper"})

    def __init__(self, members: list, threaded: bool = True, lockstep: bool = False):
        self.members = list(members)
        self.nominal = self.members[0]
        self.compute_time = 0.0  # s of wall time computing blocks, every member's (they overlap)
        # lockstep: the nominal steps in a lane of the drawn members' lockstep, so they all
        # compute together, in the ensemble's thread; else the nominal in the caller's beside them
        self.lockstep = lockstep
        # threaded=False: every member in the caller's thread (a Dask task, which has one core)
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gear_vibration_ensemble") \
            if threaded else None

    def _each(self, compute, meanwhile=None) -> list:
        """``compute(member)`` for every member, the nominal's first: in the ensemble's thread
        (the drawn members, and the nominal too when it is in their lockstep) and in this one
        (the nominal on its own kernel), both at once (see the module docstring).
        ``meanwhile()``, if given, runs in this thread first, while the ensemble's thread
        computes; its time is not the ensemble's (``compute_time``)."""
        if self._thread is None:
            if meanwhile is not None:
                meanwhile()
            results, elapsed = _timed(compute, self.members)
            self.compute_time += elapsed
            return results
        there = self._thread.submit(_timed, compute, self.members if self.lockstep else self.members[1:])
        try:
            if meanwhile is not None:
                meanwhile()
            here, here_time = _timed(compute, [] if self.lockstep else [self.nominal])
        finally:  # the ensemble's thread is done (or failed) before anything else touches the members
            rest, there_time = there.result()
        self.compute_time += max(here_time, there_time)
        return here + rest

    def __getattr__(self, name):
        if name in EnsembleTwin.NOMINAL_READS:
            return getattr(self.__dict__["nominal"], name)
        raise AttributeError(f"EnsembleTwin has no {name!r}")

    @property
    def size(self) -> int:
        return len(self.members)

    def describe(self) -> str:
        """One line for a user: the members and the kernels they step on (the lane kernel, or
        single-pair kernels where it does not model the pair: a seeded fault)."""
        from ..simulation.lanes import LaneMember

        head = f"ensemble: {self.size} members, the nominal and {self.size - 1} drawn"
        nominal, *drawn = (isinstance(m.stepper, LaneMember) for m in self.members)
        if not all(drawn):
            return f"{head}, on single-pair kernels (the lane kernel does not model this pair, e.g. a seeded fault)"
        return f"{head}, on the lane-batched kernel" if nominal else \
            f"{head}, the drawn on the lane-batched kernel, the nominal on its own"

    def run(self, plans, meanwhile=None):
        """:meth:`OnlineTwin.run` of every member; the nominal's results, with their bands.
        ``meanwhile()``, if given, runs in this thread while the ensemble's thread computes the
        first plans (the node records the block before while they compute this one).

        At a block that joins the machine every member starts before any computes: the
        members' lockstep then runs once for them all, where each member starting in its own
        turn made it run once a member (a join block cost seven blocks' time: a node's first
        block came 0.1 s late). A start is the same for a member started already."""
        out = []
        starts = [i for i, plan in enumerate(plans) if i == 0 or plan.join is not None] + [len(plans)]
        for a, b in zip(starts, starts[1:]):
            if plans[a].join is not None:
                for m in self.members:
                    m.start(*plans[a].join)
            out += self._run_part(plans[a:b], meanwhile)
            meanwhile = None
        return out

    def _run_part(self, plans, meanwhile):
        results = self._each(lambda m: m.run(plans), meanwhile)
        out = []
        for k, (block, summary) in enumerate(results[0]):
            block.members = [r[k][0] for r in results]
            block.band = block_band(block.members)
            if summary:
                summary = {**summary, "band": summary_band([r[k][1] for r in results])}
            out.append((block, summary))
        return out

    def advance_many(self, speeds, torques) -> list:
        per_member = self._each(lambda m: m.advance_many(speeds, torques))
        for k, block in enumerate(per_member[0]):
            block.members = [blocks[k] for blocks in per_member]
            block.band = block_band(block.members)
        return per_member[0]

    def advance(self, speed: float, torque: float):
        return self.advance_many([speed], [torque])[0]

    def summary(self) -> dict:
        summaries = [m.summary() for m in self.members]
        return {**summaries[0], "band": summary_band(summaries)} if summaries[0] else {}

    def summary_at(self, t: float) -> dict:
        summaries = [m.summary_at(t) for m in self.members]
        return {**summaries[0], "band": summary_band(summaries)} if summaries[0] else {}

    def start(self, speed: float, torque: float) -> None:
        for m in self.members:
            m.start(speed, torque)

    def resume(self, coast) -> None:
        for m in self.members:
            m.resume(coast)

    def inject_blowup(self) -> None:
        self.nominal.inject_blowup()

    def hand_over(self) -> list:
        """Every member's :meth:`OnlineTwin.hand_over` (a segment of a long replay)."""
        return [m.hand_over() for m in self.members]

    def take_over(self, handover) -> None:
        for m, h in zip(self.members, handover):
            m.take_over(h)

    @property
    def compute_cpu(self) -> float:
        """s of CPU time in the members' kernels, summed over the members (and so over both threads)."""
        return sum(m.compute_cpu for m in self.members)

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per second of wall time computing the blocks, all members together."""
        total = self.compute_time
        return self.nominal.simulated / total if total > 0 else math.inf

    @property
    def blowups(self) -> int:
        return self.nominal.blowups
