"""Microscopic traffic on a straight multi-lane road: IDM car-following, MOBIL lane changes.

The road runs along ``x`` (metres, direction of travel) with lanes counted from the right
(lane 0 = rightmost, ``y`` positive to the left, lane ``k`` centred at ``(k + ½)·lane_width``).
Vehicles enter upstream of ``x = 0`` with shifted log-normal headways per lane, follow the
Intelligent Driver Model (Treiber, Hennecke, Helbing 2000) and change lanes by MOBIL (Kesting,
Treiber, Helbing 2007) with a keep-right bias. A lane change is a lateral motion over 4–6 s
(minimum-jerk profile), during which the vehicle occupies both lanes, so followers in both
respect it and sensors on the crossed line see it straddle the line.

A bottleneck is a lane :class:`Closure`: a standing obstacle in one lane for a time window,
which vehicles must merge around. Upstream of it a forced-merge queue forms whose IDM dynamics
(string-unstable at the parameters below) give stop-and-go waves; when it lifts, the queue
discharges.

Everything is vectorised over vehicles; the only Python loop is over time steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from flowtrack.rng import stream

VTYPES = ("car", "van", "bus", "truck")


@dataclass(frozen=True)
class VehicleClass:
    """Physical and driving parameters of one vehicle class.

    Lengths and widths in metres, speeds in m/s, accelerations in m/s², times in seconds.
    Per-vehicle values are drawn from normal distributions (truncated to ``[min, max]`` for
    lengths, to ≥ 60 % of the mean for desired speeds, ≥ 0.8 s for time gaps).
    """

    share: float
    """Share of arrivals (shares are normalised over the classes)."""
    length_m: float
    """Mean length, m."""
    length_sd_m: float
    """Spread of length, m."""
    length_min_m: float
    """Shortest, m."""
    length_max_m: float
    """Longest, m."""
    width_m: float
    """Width, m."""
    desired_speed_mps: float
    """Mean IDM desired speed v0, m/s."""
    desired_speed_sd_mps: float
    """Spread of v0 between drivers, m/s."""
    accel_mps2: float
    """IDM maximum acceleration a, m/s²."""
    decel_mps2: float
    """IDM comfortable deceleration b, m/s²."""
    time_gap_s: float
    """Mean IDM time gap T, s."""
    time_gap_sd_s: float
    """Spread of T between drivers, s."""
    min_gap_m: float
    """IDM jam gap s0, m."""


def default_classes() -> dict[str, VehicleClass]:
    """The default vehicle mix (12 % heavy: GUESS within sensing.md's 8–15 %).

    Car lengths ~4.5 m, trucks 12–18 m (issue 3); IDM a = 1 m/s², b = 1.5 m/s², s0 = 2 m
    (Treiber, as in sensing.md). The car time gap is 1.2 s rather than the table's 1.5 s: with
    1.5 s the simulated capacity stays near 1,550 veh/h/lane, below the 1,800–2,200 veh/h/lane
    the same table gives; 1.2 s brings it to about 1,850. Free-flow speeds 85–105 km/h
    (sensing.md: 80–100 km/h on two-lane highways); heavy-vehicle a and T are GUESSES.
    Columns: share, length mean/sd/min/max (m), width (m), desired speed mean/sd (m/s),
    a (m/s²), b (m/s²), T mean/sd (s), s0 (m).
    """
    return {
        "car": VehicleClass(0.80, 4.5, 0.35, 3.6, 5.3, 1.8, 29.0, 3.0, 1.0, 1.5, 1.2, 0.2, 2.0),
        "van": VehicleClass(0.08, 5.6, 0.4, 4.8, 6.8, 2.0, 27.0, 2.5, 0.9, 1.5, 1.3, 0.2, 2.0),
        "bus": VehicleClass(0.04, 12.0, 0.6, 10.0, 13.7, 2.55, 25.0, 2.0, 0.7, 1.5, 1.5, 0.2, 2.0),
        "truck": VehicleClass(
            0.08, 15.0, 2.0, 12.0, 18.0, 2.55, 24.0, 2.0, 0.6, 1.5, 1.5, 0.2, 2.0
        ),
    }


@dataclass(frozen=True)
class Road:
    """A straight road: ``n_lanes`` lanes of ``lane_width_m`` over ``length_m`` metres."""

    n_lanes: int = 2
    """Lanes (issue 3: 2)."""
    lane_width_m: float = 3.5
    """Lane width, m (the paper's road: 3.5 m)."""
    length_m: float = 1600.0
    """Length covered by sensors, m (issue 3: 1.6 km; the paper's road test: 1.64 km)."""

    def lane_centre_m(self, lane):
        """Lateral position (m) of the centre of ``lane``."""
        return (np.asarray(lane) + 0.5) * self.lane_width_m


@dataclass(frozen=True)
class Closure:
    """A lane blocked over ``[x_start_m, x_end_m]`` (m) from ``t_start_s`` to ``t_end_s`` (s).

    With ``repeat_s > 0`` the blockage recurs every ``repeat_s`` seconds (an incident, a
    slow works convoy stopping, a lane-control signal), each time for ``t_end_s − t_start_s``.
    """

    lane: int = 0
    """Blocked lane (0 = rightmost)."""
    x_start_m: float = 1200.0
    """Start of the blocked stretch (where vehicles stop), m."""
    x_end_m: float = 1300.0
    """End of the blocked stretch, m."""
    t_start_s: float = 60.0
    """Blocked from this time, s."""
    t_end_s: float = 1800.0
    """Until this time, s."""
    repeat_s: float = 0.0
    """Period of a recurring blockage, s (0 = once)."""

    def active(self, t: float) -> bool:
        """Whether the lane is blocked at time ``t`` (s)."""
        if t < self.t_start_s:
            return False
        if self.repeat_s > 0:
            t = self.t_start_s + (t - self.t_start_s) % self.repeat_s
        return t < self.t_end_s


@dataclass(frozen=True)
class TrafficConfig:
    """Demand, time step and driver-model parameters (units in the names).

    Sources: IDM/MOBIL values from Treiber & Kesting as listed in sensing.md; headway shift
    0.2–0.3 s (sensing.md); lane changes of 4–6 s (issue 3); the rest are GUESSES, named here.
    """

    demand_veh_h_lane: float = 1500.0
    """Arrival rate at the upstream end, vehicles per hour per lane."""
    dt_s: float = 0.1
    """Integration step (ballistic update), seconds."""
    warmup_s: float = 120.0
    """Time simulated before the clock's zero so the road is filled, seconds."""
    upstream_m: float = 60.0
    """Vehicles enter with their front bumper this far before x = 0, metres."""
    downstream_m: float = 200.0
    """Vehicles leave when their rear bumper is this far past the road's end, metres."""
    headway_shift_s: float = 0.25
    """Shift of the log-normal headway distribution, seconds (sensing.md: 0.2–0.3 s)."""
    headway_sigma: float = 0.5
    """Log-normal shape of (headway − shift) (GUESS)."""
    insert_gap_factor: float = 0.8
    """An arrival enters when its gap exceeds s0 + factor·v·T (GUESS); else it waits."""
    accel_exponent: float = 4.0
    """IDM δ (sensing.md)."""
    politeness: float = 0.1
    """MOBIL p (sensing.md: 0–0.5; the low end gives ~0.27 lane changes per vehicle·km at
    1,500 veh/h/lane, near the 0.3–0.5 observed)."""
    lc_threshold_mps2: float = 0.1
    """MOBIL Δa_th (sensing.md: 0.1–0.2 m/s²)."""
    keep_right_bias_mps2: float = 0.2
    """MOBIL keep-right bias (sensing.md: 0.2 m/s²)."""
    safe_decel_mps2: float = 4.0
    """MOBIL b_safe: most braking a lane change may impose (sensing.md: 4 m/s²)."""
    lc_duration_min_s: float = 4.0
    """Shortest lateral motion of a lane change, seconds (issue 3: 4–6 s)."""
    lc_duration_max_s: float = 6.0
    """Longest lateral motion of a lane change, seconds."""
    lc_check_interval_s: float = 0.5
    """How often each driver considers a lane change, seconds (GUESS)."""
    lc_cooldown_s: float = 3.0
    """No new lane change this soon after finishing one, seconds (GUESS)."""
    lateral_sd_m: float = 0.2
    """Spread of a driver's lateral offset from the lane centre, metres (GUESS)."""
    closure: Closure | None = None
    """The bottleneck, or ``None``."""
    closure_warning_m: float = 400.0
    """Distance before a closure from which drivers try to leave the lane, metres (GUESS)."""
    closure_bias_mps2: float = 1.0
    """MOBIL bias pushing drivers out of a closing lane, m/s² (GUESS)."""
    closure_zipper_m: float = 60.0
    """Drivers waiting this close to a closure are let in by the next lane, metres (GUESS)."""
    classes: dict[str, VehicleClass] = field(default_factory=default_classes)
    """Vehicle classes by name."""


@dataclass(frozen=True)
class Traffic:
    """Simulated traffic.

    ``trajectories``: one row per vehicle and time step, sorted by ``vehicle_id`` then ``t``:
    ``vehicle_id`` (int64), ``t`` (s), ``x_m`` (front bumper, m), ``y_m`` (lateral centre, m),
    ``lane`` (int, the lane holding the centre), ``speed_mps`` (m/s). It starts one step before
    ``t = 0`` so events just after the clock's zero can be interpolated.

    ``vehicles``: ``vehicle_id``, ``vtype``, ``length_m``, ``width_m``, ``t_enter_s`` (s).

    ``lane_changes``: ``vehicle_id``, ``t_start_s``, ``duration_s``, ``lane_from``, ``lane_to``,
    ``x_m`` (front bumper when the change began).
    """

    trajectories: pd.DataFrame
    vehicles: pd.DataFrame
    lane_changes: pd.DataFrame
    road: Road


# --------------------------------------------------------------------------- driver model


def idm_acceleration(v, gap_m, v_lead, v0, time_gap, a, b, s0, delta=4.0):
    """IDM acceleration (m/s²) of followers at speed ``v`` (m/s) with a bumper gap ``gap_m``.

    ``v_lead`` is the leader's speed; ``gap_m = inf`` means a free road.

    Notes
    -----
    The gap is floored at 1 mm: a vanishing gap gives a very large deceleration, which the
    ballistic update turns into an immediate stop rather than a collision.
    """
    dv = v - v_lead
    s_star = s0 + np.maximum(0.0, v * time_gap + v * dv / (2.0 * np.sqrt(a * b)))
    with np.errstate(invalid="ignore", divide="ignore"):
        interaction = np.where(np.isfinite(gap_m), (s_star / np.maximum(gap_m, 1e-3)) ** 2, 0.0)
    return a * (1.0 - (v / v0) ** delta - interaction)


def min_jerk(tau):
    """Minimum-jerk lateral profile: 0 → 1 over ``tau`` ∈ [0, 1] with zero end rates."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def headways(rng: np.random.Generator, n: int, rate_per_s: float, shift_s: float, sigma: float):
    """``n`` shifted log-normal headways (s) with mean ``1 / rate_per_s``.

    ``h = shift + LogNormal(μ, σ)`` with μ chosen so that the mean equals the demand's.
    """
    mean_excess = max(1.0 / rate_per_s - shift_s, 1e-3)
    mu = np.log(mean_excess) - 0.5 * sigma**2
    return shift_s + rng.lognormal(mu, sigma, n)


def draw_vehicles(rng: np.random.Generator, n: int, classes: dict[str, VehicleClass]):
    """Per-vehicle classes and parameters for ``n`` arrivals, as a dict of arrays.

    Vehicle ``i`` takes row ``i`` of one ``(n, 5)`` uniform draw, so the first vehicles are
    the same whatever ``n`` (a longer run starts like a shorter one).
    """
    from scipy.special import ndtri

    names = list(classes)
    share = np.array([classes[c].share for c in names], dtype=float)
    if np.any(share < 0) or share.sum() <= 0:
        raise ValueError("vehicle class shares must be non-negative and not all zero")
    u = rng.random((n, 5))
    kind = np.searchsorted(np.cumsum(share) / share.sum(), u[:, 0], side="right")
    kind = np.minimum(kind, len(names) - 1)
    z = ndtri(np.clip(u[:, 1:], 1e-12, 1 - 1e-12)).T

    def per_class(attr):
        return np.array([getattr(classes[c], attr) for c in names], dtype=float)[kind]

    length = np.clip(
        per_class("length_m") + per_class("length_sd_m") * z[0],
        per_class("length_min_m"),
        per_class("length_max_m"),
    )
    v0_mean = per_class("desired_speed_mps")
    v0 = np.maximum(v0_mean + per_class("desired_speed_sd_mps") * z[1], 0.6 * v0_mean)
    gap_t = np.maximum(per_class("time_gap_s") + per_class("time_gap_sd_s") * z[2], 0.8)
    return {
        "vtype": np.array(names, dtype=object)[kind],
        "length": length,
        "width": per_class("width_m"),
        "v0": v0,
        "T": gap_t,
        "a": per_class("accel_mps2"),
        "b": per_class("decel_mps2"),
        "s0": per_class("min_gap_m"),
        "offset": z[3],
    }


def arrival_times(rng: np.random.Generator, t0: float, t1: float, rate_per_s, shift_s, sigma):
    """Arrival times (s) in ``[t0, t1]`` with shifted log-normal headways, drawn in fixed
    chunks so that a longer horizon extends, and never changes, a shorter one."""
    if rate_per_s <= 0:
        return np.zeros(0)
    chunks, last = [], t0
    while last <= t1:
        times = last + np.cumsum(headways(rng, 256, rate_per_s, shift_s, sigma))
        chunks.append(times)
        last = times[-1]
    times = np.concatenate(chunks)
    return times[times <= t1]


# --------------------------------------------------------------------------- simulation


def simulate_traffic(
    road: Road, config: TrafficConfig, duration_s: float, seed: int = 0
) -> Traffic:
    """Simulate ``duration_s`` seconds of traffic on ``road`` (plus ``config.warmup_s`` before).

    Parameters
    ----------
    road : Road
        Lanes, lane width (m) and length (m).
    config : TrafficConfig
        Demand, step and driver parameters.
    duration_s : float
        Recorded time, seconds; the clock runs from 0 to ``duration_s``.
    seed : int
        Seed of the named random streams (arrivals per lane, drivers, lane-change durations).

    Returns
    -------
    Traffic
    """
    if road.n_lanes < 1:
        raise ValueError("a road needs at least one lane")
    if config.dt_s <= 0 or duration_s <= 0:
        raise ValueError("dt_s and duration_s must be positive")
    sim = _Simulator(road, config, duration_s, seed)
    return sim.run()


class _Simulator:
    """State of one run: active vehicles as parallel arrays, advanced step by step."""

    def __init__(self, road, config, duration_s, seed):
        self.road, self.cfg = road, config
        dt = config.dt_s
        self.dt = dt
        self.k_start = -round(config.warmup_s / dt)
        self.k_end = round(duration_s / dt)
        rate = config.demand_veh_h_lane / 3600.0
        # Arrivals per lane, drawn up front from their own streams: the demand does not
        # depend on what happens on the road.
        self.arrivals = [
            arrival_times(
                stream(seed, f"traffic.arrivals.{lane}"),
                self.k_start * dt,
                self.k_end * dt,
                rate,
                config.headway_shift_s,
                config.headway_sigma,
            )
            for lane in range(road.n_lanes)
        ]
        total = sum(a.size for a in self.arrivals)
        drawn = draw_vehicles(stream(seed, "traffic.drivers"), total, config.classes)
        # Vehicle ids in order of arrival time (ties: lane), independent of the dynamics.
        lanes = np.concatenate([np.full(a.size, i) for i, a in enumerate(self.arrivals)])
        times = np.concatenate(self.arrivals) if total else np.zeros(0)
        order = np.lexsort((lanes, times))
        self.arr_time, self.arr_lane = times[order], lanes[order]
        self.params = {k: v for k, v in drawn.items()}  # indexed by vehicle id
        self.per_lane = [np.flatnonzero(self.arr_lane == i) for i in range(road.n_lanes)]
        self.next_in_lane = [0] * road.n_lanes
        self.t_enter = np.full(total, np.nan)
        # Active state.
        self.id = np.zeros(0, dtype=np.int64)
        self.x = np.zeros(0)
        self.v = np.zeros(0)
        self.lane_from = np.zeros(0, dtype=np.int64)
        self.lane_to = np.zeros(0, dtype=np.int64)
        self.lc_t0 = np.zeros(0)
        self.lc_dur = np.ones(0)
        self.lc_end = np.full(0, -np.inf)
        self.exempt = np.zeros(0, dtype=bool)
        self.lc_rng = stream(seed, "traffic.lane_changes")
        self.lc_rows: list[tuple] = []
        self.record: list[tuple] = []
        self.closure_on = False
        self.n_check = max(1, round(config.lc_check_interval_s / dt))
        self.x_exit = road.length_m + config.downstream_m
        self.x_in = -config.upstream_m

    # -- vehicle parameters of the active set
    def p(self, name):
        return self.params[name][self.id]

    def run(self) -> Traffic:
        for k in range(self.k_start, self.k_end):
            self._step(k)
        return self._result()

    # ----------------------------------------------------------------- one step
    def _step(self, k):
        t = k * self.dt
        self._update_closure(t)
        self._insert(t)
        n = self.id.size
        if n:
            ent_v, ent_lane, lead, foll, ghost, ghost_lead = self._entries()
            acc = self._accelerations(ent_v, lead, ghost, ghost_lead)
            self._lane_changes(k, t, ent_v, ent_lane, lead, foll, acc)
            self._advance(acc, t)
        # Recording starts one step before the clock's zero (see Traffic).
        if k + 1 >= -1 and self.id.size:
            self.record.append(
                (
                    self.id.copy(),
                    np.full(self.id.size, k + 1, dtype=np.int64),
                    self.x.copy(),
                    self._y(t + self.dt),
                    self.v.copy(),
                )
            )

    def _update_closure(self, t):
        c = self.cfg.closure
        on = c is not None and c.active(t)
        if on and not self.closure_on:
            # Vehicles that would need to brake harder than b_safe when the obstacle
            # appears are taken to be already past it.
            dist = c.x_start_m - self.x
            i = np.arange(self.id.size)
            brake = self._idm(i, dist, np.zeros(self.id.size))
            self.exempt = (self.lane_from == c.lane) | (self.lane_to == c.lane)
            self.exempt &= (dist > 0) & (brake < -self.cfg.safe_decel_mps2)
        self.closure_on = on

    def _insert(self, t):
        cfg = self.cfg
        for lane, ids in enumerate(self.per_lane):
            j = self.next_in_lane[lane]
            if j >= ids.size or self.arr_time[ids[j]] > t:
                continue
            vid = ids[j]
            in_lane = (self.lane_from == lane) | (self.lane_to == lane)
            v0 = self.params["v0"][vid]
            if in_lane.any():
                last = np.flatnonzero(in_lane)[np.argmin(self.x[in_lane])]
                gap = self.x[last] - self.params["length"][self.id[last]] - self.x_in
                t_gap = self.params["T"][vid]
                v_ins = v0 if gap > 4.0 * v0 * t_gap else min(v0, self.v[last])
                if gap < self.params["s0"][vid] + cfg.insert_gap_factor * v_ins * t_gap:
                    continue
            else:
                v_ins = v0
            self.next_in_lane[lane] = j + 1
            self.t_enter[vid] = t
            self.id = np.append(self.id, vid)
            self.x = np.append(self.x, self.x_in)
            self.v = np.append(self.v, v_ins)
            self.lane_from = np.append(self.lane_from, lane)
            self.lane_to = np.append(self.lane_to, lane)
            self.lc_t0 = np.append(self.lc_t0, -np.inf)
            self.lc_dur = np.append(self.lc_dur, 1.0)
            self.lc_end = np.append(self.lc_end, -np.inf)
            self.exempt = np.append(self.exempt, False)

    def _entries(self):
        """Lane occupancy entries sorted by (lane, x), with leader/follower entry indices.

        A vehicle changing lanes has an entry in both lanes. An active closure adds one
        standing obstacle entry (vehicle index ``n``) and a courtesy "ghost" entry, in the
        lane next to it, for each driver waiting in the last ``closure_zipper_m`` before the
        obstacle: followers there make room for it (zipper merging). A ghost constrains the
        followers only, never its own vehicle, and only where yielding is comfortable.
        """
        n = self.id.size
        changing = self.lane_to != self.lane_from
        parts_v = [np.arange(n), np.flatnonzero(changing)]
        parts_lane = [self.lane_from, self.lane_to[changing]]
        n_real = n + int(changing.sum())
        if self.closure_on:
            c = self.cfg.closure
            dist = c.x_start_m - self.x
            waiting = (self.lane_from == c.lane) & ~changing & ~self.exempt
            waiting &= (dist > 0) & (dist < self.cfg.closure_zipper_m)
            side = c.lane + 1 if c.lane + 1 < self.road.n_lanes else c.lane - 1
            ghosts = np.flatnonzero(waiting) if side >= 0 else np.zeros(0, dtype=np.int64)
            parts_v += [ghosts, [n]]
            parts_lane += [np.full(ghosts.size, side), [c.lane]]
        ent_v = np.concatenate(parts_v).astype(np.int64)
        ent_lane = np.concatenate(parts_lane).astype(np.int64)
        ghost = np.zeros(ent_v.size, dtype=bool)
        ghost[n_real : ent_v.size - 1 if self.closure_on else ent_v.size] = True
        x_all = self._x_all()
        order = np.lexsort((x_all[ent_v], ent_lane))
        ent_v, ent_lane, ghost = ent_v[order], ent_lane[order], ghost[order]
        m = ent_v.size
        # Leaders and followers among real entries: a ghost sits in the lane beside its
        # vehicle and may overlap a real vehicle's body, so it never hides one.
        real = np.flatnonzero(~ghost)
        nxt = np.searchsorted(real, np.arange(m), side="right")
        lead = np.where(nxt < real.size, real[np.minimum(nxt, real.size - 1)], -1)
        lead = np.where((lead >= 0) & (ent_lane[np.maximum(lead, 0)] == ent_lane), lead, -1)
        prv = np.searchsorted(real, np.arange(m), side="left") - 1
        foll = np.where(prv >= 0, real[np.maximum(prv, 0)], -1)
        foll = np.where((foll >= 0) & (ent_lane[np.maximum(foll, 0)] == ent_lane), foll, -1)
        # The nearest ghost ahead, if it comes before the real leader.
        ghost_lead = np.full(m, -1)
        ghost_lead[:-1] = np.where(ghost[1:] & (ent_lane[1:] == ent_lane[:-1]), np.arange(1, m), -1)
        if self.closure_on and self.exempt.any():
            # Exempt vehicles look through the obstacle to the vehicle beyond it.
            obstacle = np.flatnonzero(ent_v == n)[0]
            skip = (lead == obstacle) & (ent_v < n)
            skip &= self.exempt[np.minimum(ent_v, n - 1)]
            lead[skip] = lead[obstacle]
        return ent_v, ent_lane, lead, foll, ghost, ghost_lead

    def _x_all(self):
        """Front positions with one more slot: the obstacle (index ``n``), inf when none."""
        obstacle = self.cfg.closure.x_start_m if self.closure_on else np.inf
        return np.append(self.x, obstacle)

    def _leader_state(self, ent_v, lead_entry):
        """Bumper gap (m) and speed of the leader entry for each follower entry (inf if none)."""
        n = self.id.size
        x_all = self._x_all()
        has = lead_entry >= 0
        lv = np.where(has, ent_v[np.maximum(lead_entry, 0)], n)
        length_all = np.append(self.p("length"), 0.0)
        v_all = np.append(self.v, 0.0)
        return has, lv, x_all[lv] - length_all[lv], v_all[lv]

    def _accelerations(self, ent_v, lead, ghost, ghost_lead):
        n = self.id.size
        is_vehicle = (ent_v < n) & ~ghost
        ev = np.where(is_vehicle, ent_v, 0)
        acc_e = self._follow(ev, ent_v, lead)
        # A driver yields to a merging ghost only where that needs no more than its
        # comfortable braking.
        acc_g = self._follow(ev, ent_v, ghost_lead)
        yields = (ghost_lead >= 0) & (acc_g >= -self.p("b")[ev])
        acc_e = np.where(yields, np.minimum(acc_e, acc_g), acc_e)
        acc_e = np.where(is_vehicle, acc_e, np.inf)
        acc = np.full(n, np.inf)
        np.minimum.at(acc, ev[is_vehicle], acc_e[is_vehicle])
        return acc

    def _follow(self, ev, ent_v, lead):
        """IDM acceleration of vehicles ``ev`` behind the entries ``lead`` (free road if −1)."""
        has, _, rear, v_lead = self._leader_state(ent_v, lead)
        gap = np.where(has, rear - self.x[ev], np.inf)
        return self._idm(ev, gap, np.where(has, v_lead, self.v[ev]))

    def _idm(self, i, gap, v_lead, v=None):
        P = self.params
        vid = self.id[i]
        return idm_acceleration(
            self.v[i] if v is None else v,
            gap,
            v_lead,
            P["v0"][vid],
            P["T"][vid],
            P["a"][vid],
            P["b"][vid],
            P["s0"][vid],
            self.cfg.accel_exponent,
        )

    # ----------------------------------------------------------------- MOBIL
    def _lane_changes(self, k, t, ent_v, ent_lane, lead, foll, acc):
        cfg, road = self.cfg, self.road
        n = self.id.size
        if road.n_lanes < 2:
            return
        idle = (self.lane_to == self.lane_from) & (t - self.lc_end >= cfg.lc_cooldown_s)
        idle &= (self.id + k) % self.n_check == 0
        idle &= self.x >= 0.0  # no lane changes in the entry zone
        cand = np.flatnonzero(idle)
        if cand.size == 0:
            return
        # Each vehicle's own entry (the one in lane_from).
        own = np.full(n, -1)
        own_mask = (ent_v < n) & (ent_lane == self.lane_from[np.minimum(ent_v, n - 1)])
        own[ent_v[own_mask]] = np.flatnonzero(own_mask)
        x_all = self._x_all()
        length_all = np.append(self.p("length"), 0.0)
        v_all = np.append(self.v, 0.0)
        acc_all = np.append(acc, 0.0)
        width = road.lane_width_m * 10.0 + self.x_exit - self.x_in
        keys = ent_lane * width + (x_all[ent_v] - self.x_in)

        best_gain = np.full(cand.size, -np.inf)
        best_dir = np.zeros(cand.size, dtype=np.int64)
        c = cand
        e_own = own[c]
        # Old follower's gain when c leaves: it then follows c's leader.
        o = foll[e_own]
        has_o = (o >= 0) & (ent_v[np.maximum(o, 0)] < n)
        ov = np.where(has_o, ent_v[np.maximum(o, 0)], 0)
        l_own = lead[e_own]
        has_l = l_own >= 0
        lv = np.where(has_l, ent_v[np.maximum(l_own, 0)], n)
        gap_o = np.where(has_l, x_all[lv] - length_all[lv] - self.x[ov], np.inf)
        a_o_new = self._idm(ov, gap_o, np.where(has_l, v_all[lv], self.v[ov]))
        d_old = np.where(has_o, a_o_new - acc[ov], 0.0)

        closure = cfg.closure if self.closure_on else None
        for d in (+1, -1):
            target = self.lane_from[c] + d
            ok = (target >= 0) & (target < road.n_lanes)
            q = np.clip(target, 0, road.n_lanes - 1) * width + (self.x[c] - self.x_in)
            pos = np.searchsorted(keys, q, side="right")
            nl = np.where(pos < keys.size, pos, -1)
            nl = np.where((nl >= 0) & (ent_lane[np.maximum(nl, 0)] == target), nl, -1)
            nf = pos - 1
            # Skip the candidate's own courtesy ghost.
            nf = np.where((nf >= 0) & (ent_v[np.maximum(nf, 0)] == c), nf - 1, nf)
            nf = np.where((nf >= 0) & (ent_lane[np.maximum(nf, 0)] == target), nf, -1)
            # New leader.
            has_nl = nl >= 0
            nlv = np.where(has_nl, ent_v[np.maximum(nl, 0)], n)
            gap_c = np.where(has_nl, x_all[nlv] - length_all[nlv] - self.x[c], np.inf)
            a_c_new = self._idm(c, gap_c, np.where(has_nl, v_all[nlv], self.v[c]))
            # New follower (an obstacle never follows).
            has_nf = (nf >= 0) & (ent_v[np.maximum(nf, 0)] < n)
            nfv = np.where(has_nf, ent_v[np.maximum(nf, 0)], 0)
            gap_f = np.where(has_nf, self.x[c] - length_all[c] - self.x[nfv], np.inf)
            a_f_new = self._idm(nfv, gap_f, self.v[c])
            a_f_old = acc_all[nfv]
            safe = (gap_c > 0.5) & (gap_f > 0.5)
            safe &= np.where(has_nf, a_f_new >= -cfg.safe_decel_mps2, True)
            safe &= a_c_new >= -cfg.safe_decel_mps2
            p_ = cfg.politeness
            gain = a_c_new - acc[c] + p_ * (np.where(has_nf, a_f_new - a_f_old, 0.0) + d_old)
            gain -= cfg.keep_right_bias_mps2 * d  # keep right: left costs, right pays
            if closure is not None:
                dist_c = closure.x_start_m - self.x[c]
                warned = (dist_c > 0) & (dist_c < cfg.closure_warning_m)
                leaving = warned & (self.lane_from[c] == closure.lane)
                gain += np.where(leaving, cfg.closure_bias_mps2, 0.0)
                blocked = (target == closure.lane) & (self.x[c] < closure.x_end_m)
                blocked &= dist_c < cfg.closure_warning_m
                ok &= ~blocked
            gain = np.where(ok & safe, gain, -np.inf)
            better = gain > np.maximum(best_gain, cfg.lc_threshold_mps2)
            best_gain = np.where(better, gain, best_gain)
            best_dir = np.where(better, d, best_dir)
        go = best_dir != 0
        if not go.any():
            return
        c, dirs = c[go], best_dir[go]
        target = self.lane_from[c] + dirs
        if road.n_lanes > 2:
            # Two drivers entering one lane from opposite sides at once could meet: keep
            # only the first of any such pair that comes closer than a safe distance.
            order = np.lexsort((self.x[c], target))
            c, dirs, target = c[order], dirs[order], target[order]
            close = (target[1:] == target[:-1]) & (dirs[1:] != dirs[:-1])
            close &= self.x[c[1:]] - self.x[c[:-1]] < 50.0
            keep = np.ones(c.size, dtype=bool)
            keep[1:] &= ~close
            c, dirs, target = c[keep], dirs[keep], target[keep]
        dur = self.lc_rng.uniform(cfg.lc_duration_min_s, cfg.lc_duration_max_s, c.size)
        self.lane_to[c] = target
        self.lc_t0[c] = t
        self.lc_dur[c] = dur
        self.lc_rows.append(
            (
                self.id[c].copy(),
                np.full(c.size, t),
                dur,
                self.lane_from[c].copy(),
                target,
                self.x[c].copy(),
            )
        )

    # ----------------------------------------------------------------- kinematics
    def _advance(self, acc, t):
        dt = self.dt
        v_new = self.v + acc * dt
        stops = v_new < 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = np.where(
                stops,
                -(self.v**2) / (2.0 * np.where(stops, acc, -1.0)),
                0.5 * (self.v + v_new) * dt,
            )
        self.x = self.x + np.maximum(dx, 0.0)
        self.v = np.maximum(v_new, 0.0)
        t_next = t + dt
        done = (self.lane_to != self.lane_from) & (t_next - self.lc_t0 >= self.lc_dur)
        self.lane_from[done] = self.lane_to[done]
        self.lc_end[done] = t_next
        gone = self.x - self.p("length") > self.x_exit
        if gone.any():
            keep = ~gone
            for name in (
                "id",
                "x",
                "v",
                "lane_from",
                "lane_to",
                "lc_t0",
                "lc_dur",
                "lc_end",
                "exempt",
            ):
                setattr(self, name, getattr(self, name)[keep])

    def _y(self, t):
        road = self.road
        y0 = road.lane_centre_m(self.lane_from)
        y1 = road.lane_centre_m(self.lane_to)
        frac = min_jerk((t - self.lc_t0) / self.lc_dur)
        frac = np.where(self.lane_to != self.lane_from, frac, 0.0)
        offset = self.cfg.lateral_sd_m * self.p("offset")
        return y0 + (y1 - y0) * frac + offset

    # ----------------------------------------------------------------- output
    def _result(self) -> Traffic:
        road, dt = self.road, self.dt
        if self.record:
            cols = [np.concatenate(c) for c in zip(*self.record, strict=True)]
        else:
            cols = [np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)] + [np.zeros(0)] * 3
        vid, step, x, y, v = cols
        order = np.argsort(vid, kind="stable")
        vid, step, x, y, v = vid[order], step[order], x[order], y[order], v[order]
        lane = np.clip(np.floor(y / road.lane_width_m), 0, road.n_lanes - 1).astype(np.int32)
        trajectories = pd.DataFrame(
            {
                "vehicle_id": vid,
                "t": step * dt,
                "x_m": x,
                "y_m": y,
                "lane": lane,
                "speed_mps": v,
            }
        )
        seen = np.unique(vid)
        P = self.params
        vehicles = pd.DataFrame(
            {
                "vehicle_id": seen,
                "vtype": P["vtype"][seen] if seen.size else np.zeros(0, dtype=object),
                "length_m": P["length"][seen],
                "width_m": P["width"][seen],
                "t_enter_s": self.t_enter[seen],
            }
        )
        if self.lc_rows:
            lc = [np.concatenate(c) for c in zip(*self.lc_rows, strict=True)]
        else:
            lc = (
                [np.zeros(0, dtype=np.int64)]
                + [np.zeros(0)] * 2
                + [np.zeros(0, dtype=np.int64)] * 2
                + [np.zeros(0)]
            )
        lane_changes = pd.DataFrame(
            dict(
                zip(
                    ("vehicle_id", "t_start_s", "duration_s", "lane_from", "lane_to", "x_m"),
                    lc,
                    strict=True,
                )
            )
        )
        return Traffic(trajectories, vehicles, lane_changes, road)
