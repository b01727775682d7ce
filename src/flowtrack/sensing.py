"""The magnetic detection model: lane-line sensors watching vehicle trajectories.

Given trajectories (any source: :mod:`flowtrack.traffic`, :mod:`flowtrack.external`) and a
sensor layout, :func:`detect` produces what a deployment of lane-line magnetometers reports
(the contract's ``detections``) and which vehicle caused each report (``truth_detections``).

The model, per vehicle passing a sensor's cross-section (figures from sensing.md; GUESS marks
a figure without a source, kept as a named parameter of :class:`SensingConfig`):

- **Timing.** The event starts when the front bumper is ``on_lead_m`` (~0.5 m) before the
  sensor and ends when the rear bumper is ``off_lag_m`` (~1.5 m) past it, both with a small
  per-event jitter; times come from linear interpolation of the trajectory.
- **Who is seen.** A sensor on a line bounding the vehicle's lane (at the moment its centre
  passes) is *near* and detects it unless missed (``miss_rate``). A sensor one lane further is
  *far* and detects it with a per-class probability (heavy vehicles 5–50 %, cars ≈ 0; GUESS),
  modulated by the vehicle's magnetic signature; those reports are ``far_lane``.
- **Strength.** A vehicle is a few magnetic dipoles spread along its length (Wahlström &
  Gustafsson 2014); each falls off as 1/ρ near and 1/ρ³ beyond ``crossover_m`` (sensing.md:
  roughly 1/r below ~6 m). The peak field is scaled by a per-vehicle signature (log-normal
  around a per-class median; heavier is stronger), a per-sensor gain and per-event noise.
- **Side.** The sign of the vehicle's lateral offset from the sensor, wrong with probability
  ``side_error_rate`` (sensing.md: 96.4 % correct), undecidable (0) when the vehicle's centre
  is within ``side_unknown_m`` of the sensor, and close to a coin flip while it straddles it.
- **Faults.** False events (Poisson per sensor), long vehicles split into two events,
  overlapping events at one sensor merged into one, timing quantised by each sensor's
  sampling period, per-sensor NTP clock offsets constant between polls with rare outliers,
  and lost 30 s report batches.

Each component draws from its own named random stream (:mod:`flowtrack.rng`) with as many
values as there are vehicle–sensor passes, so switching one fault off leaves the others'
draws unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np
import pandas as pd

from flowtrack.layout import Layout
from flowtrack.rng import stream
from flowtrack.trajectories import SortedTrajectories, prepare

KIND_CODES = ("vehicle", "false", "split", "merged", "far_lane")
_VEHICLE, _FALSE, _SPLIT, _MERGED, _FAR = range(5)


# --------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class LayoutConfig:
    """Where the sensors are glued (metres)."""

    spacing_m: float = 15.0
    """Distance between successive sensors on one line, m (sensing.md: 8–15 m, 15 m tested)."""
    stagger_m: float = 0.0
    """Shift of every other line along the road, m (0 = sensors abreast)."""
    placement_sd_m: float = 0.2
    """Spread of each sensor's actual position around its nominal one, m (GUESS)."""
    survey_sd_m: float = 0.1
    """Error of the surveyed position written to ``sensors.csv`` against the actual one,
    along the road, m (GUESS; see :func:`surveyed`)."""


def build_layout(
    n_lanes: int,
    lane_width_m: float,
    x_from_m: float,
    x_to_m: float,
    config: LayoutConfig = LayoutConfig(),
    seed: int = 0,
) -> pd.DataFrame:
    """Sensors on every lane line (both edges and between lanes) from ``x_from_m`` to ``x_to_m``.

    Parameters
    ----------
    n_lanes : int
        Lanes; there are ``n_lanes + 1`` lines, line ``j`` at ``y = j · lane_width_m``.
    lane_width_m : float
        Lane width, m.
    x_from_m, x_to_m : float
        Stretch covered, m.
    config : LayoutConfig
        Spacing, stagger (odd lines shifted by ``stagger_m``) and placement spread.
    seed : int
        Seed of the placement stream.

    Returns
    -------
    DataFrame
        The contract's ``sensor_id, x_m, y_m, line``, ordered by line then position. Ids are
        ``L{line}-{k:04d}``.
    """
    if not 0 < config.spacing_m:
        raise ValueError("sensor spacing must be positive")
    if n_lanes < 1:
        raise ValueError("a layout needs at least one lane")
    rows = []
    for line in range(n_lanes + 1):
        shift = config.stagger_m % config.spacing_m if line % 2 else 0.0
        x = np.arange(x_from_m + shift, x_to_m + 1e-9, config.spacing_m)
        rows.append((np.full(x.size, line), x))
    line = np.concatenate([r[0] for r in rows])
    x = np.concatenate([r[1] for r in rows])
    jitter = stream(seed, "layout.placement").standard_normal(x.size) * config.placement_sd_m
    x = np.clip(x + jitter, x_from_m, x_to_m)
    k = np.concatenate([np.arange(r[1].size) for r in rows])
    width = max(4, len(str(int(k.max()))) if k.size else 4)
    return pd.DataFrame(
        {
            "sensor_id": [f"L{j}-{i:0{width}d}" for j, i in zip(line, k, strict=True)],
            "x_m": np.round(x, 3),
            "y_m": line * float(lane_width_m),
            "line": line.astype(np.int32),
        }
    )


def surveyed(sensors: pd.DataFrame, config: LayoutConfig = LayoutConfig(), seed: int = 0):
    """The layout as a user would know it: ``x_m`` off by the survey error (m).

    The detection model works on the actual positions (:func:`build_layout`); cases carry
    these surveyed ones, as a real deployment's sensor table does.
    """
    error = stream(seed, "layout.survey").standard_normal(len(sensors)) * config.survey_sd_m
    return sensors.assign(x_m=np.round(sensors["x_m"].to_numpy() + error, 3))


# --------------------------------------------------------------------------- configuration


def _per_class(**values):
    """A per-vehicle-class dict default for a dataclass field."""
    return field(default_factory=lambda: dict(values))


@dataclass(frozen=True)
class SensingConfig:
    """Parameters of the detection model and its faults (units in the names).

    :meth:`ideal` returns the same model with every fault and noise switched off.
    """

    # timing
    on_lead_m: float = 0.5
    """Event starts when the front bumper is this far before the sensor, m (sensing.md)."""
    off_lag_m: float = 1.5
    """Event ends when the rear bumper is this far past the sensor, m (sensing.md)."""
    on_lead_sd_m: float = 0.15
    """Per-event spread of ``on_lead_m``, m (GUESS)."""
    off_lag_sd_m: float = 0.3
    """Per-event spread of ``off_lag_m``, m (GUESS)."""
    sample_period_s: float = 0.066
    """Sampling period; times are quantised up to it, s (RM3100, 3 axes × 22 ms; 0 = off)."""
    # strength
    signature_nT: dict[str, float] = _per_class(car=3000.0, van=4000.0, bus=9000.0, truck=12000.0)  # noqa: RUF009
    """Median peak field at a lane-line sensor 1.75 m from the vehicle's centre, nT (GUESS)."""
    signature_sigma: float = 0.35
    """Log-normal spread of the per-vehicle signature (GUESS)."""
    n_dipoles: dict[str, int] = _per_class(car=2, van=2, bus=3, truck=4)  # noqa: RUF009
    """Dipoles spread along a vehicle of each class (GUESS)."""
    dipole_height_m: float = 0.5
    """Height of the dipoles above the sensor, m (GUESS)."""
    crossover_m: float = 6.0
    """Distance where a dipole's falloff turns from 1/ρ to 1/ρ³, m (sensing.md: ~6 m)."""
    strength_noise_sigma: float = 0.1
    """Log-normal per-event spread of strength (GUESS)."""
    sensor_gain_sigma: float = 0.1
    """Log-normal per-sensor calibration spread (GUESS)."""
    sensor_noise_nT: float = 15.0
    """Additive noise, nT RMS (RM3100 at cycle count 200, sensing.md)."""
    # who is seen
    miss_rate: float = 0.01
    """Probability that a near-side sensor misses a passing vehicle (Cheung 2005: > 99 %)."""
    far_detect_prob: dict[str, float] = _per_class(car=0.002, van=0.01, bus=0.2, truck=0.3)  # noqa: RUF009
    """Probability that the sensor one lane further sees a vehicle (GUESS: 5–50 %, cars ≈ 0)."""
    far_signature_exponent: float = 3.0
    """Log-odds of a far detection grow by this times the log signature ratio (GUESS)."""
    # side
    side_error_rate: float = 0.036
    """Probability of a wrong ``side`` (sensing.md: 96.4 % correct; 3–10 %)."""
    side_unknown_m: float = 0.25
    """``side = 0`` when the vehicle's centre is this close to the sensor, m (GUESS)."""
    straddle_side_error: float = 0.5
    """Wrong-side probability with the vehicle centred over the sensor, falling linearly to
    ``side_error_rate`` at half the vehicle's width (GUESS)."""
    # faults
    false_rate_per_h: float = 0.5
    """False events per sensor per hour (GUESS: 0.1–2)."""
    false_duration_s: float = 0.4
    """Median duration of a false event, s (GUESS)."""
    false_strength_nT: float = 400.0
    """Median strength of a false event, nT (GUESS)."""
    split_rate: float = 0.1
    """Probability that a long vehicle's near-side event is split in two (GUESS: 5–15 %)."""
    split_min_length_m: float = 10.0
    """Only vehicles at least this long split, m (GUESS)."""
    split_gap_m: float = 1.0
    """Length of the vehicle passing during the gap between the two parts, m (GUESS)."""
    merge_prob_same_side: float = 1.0
    """Probability that two overlapping events on one side of a sensor are one report (the
    field does not fall back between them; physical)."""
    merge_prob_opposite: float = 0.02
    """Same for vehicles on opposite sides (sensing.md: 98.0 % separated)."""
    clock_sd_s: float = 0.01
    """Spread of a sensor's NTP offset, s (sensing.md: 1–20 ms)."""
    clock_outlier_rate: float = 0.01
    """Share of NTP polls that leave an outlier offset (sensing.md: 1 %)."""
    clock_outlier_min_s: float = 0.05
    """Smallest outlier offset, s (sensing.md: 50–200 ms)."""
    clock_outlier_max_s: float = 0.2
    """Largest outlier offset, s."""
    ntp_poll_min_s: float = 64.0
    """Shortest NTP poll interval, s (sensing.md: 64–1024 s); each sensor keeps a power of two."""
    ntp_poll_max_s: float = 1024.0
    """Longest NTP poll interval, s."""
    batch_period_s: float = 30.0
    """Report interval, s (sensing.md: 30 s)."""
    batch_loss_rate: float = 0.01
    """Probability that a sensor's report batch is lost (GUESS: 0.5–2 %)."""

    def ideal(self) -> SensingConfig:
        """This model with every fault and noise off: exact times, no misses, no false,
        split, merged or far-lane events, correct sides, exact clocks, no lost batches."""
        off = {f.name: 0.0 for f in fields(self) if f.name in _FAULT_FIELDS}
        off["far_detect_prob"] = {k: 0.0 for k in self.far_detect_prob}
        return replace(self, **off)


_FAULT_FIELDS = {
    "on_lead_sd_m",
    "off_lag_sd_m",
    "sample_period_s",
    "strength_noise_sigma",
    "sensor_noise_nT",
    "miss_rate",
    "side_error_rate",
    "side_unknown_m",
    "straddle_side_error",
    "false_rate_per_h",
    "split_rate",
    "merge_prob_same_side",
    "merge_prob_opposite",
    "clock_sd_s",
    "clock_outlier_rate",
    "batch_loss_rate",
}


# --------------------------------------------------------------------------- strength model


def _dipole_kernel(rho, crossover_m):
    """Field of one dipole at distance ``rho`` (m): ~1/ρ near, ~1/ρ³ beyond the crossover."""
    return 1.0 / (rho * (1.0 + (rho / crossover_m) ** 2))


def peak_field(lateral_m, length_m, n_dipoles, height_m, crossover_m, weights=None):
    """Peak of the summed dipole field as the vehicle passes (relative units).

    ``n_dipoles[i]`` equal dipoles sit at ``(k + ½)/n · length`` along vehicle ``i``; the peak
    is taken with the sensor abreast of each dipole in turn. ``weights`` (n × K, 0/1) keeps a
    subset of the dipoles (a part of a split vehicle).
    """
    lateral = np.asarray(lateral_m, float)
    n = np.asarray(n_dipoles)
    k_max = int(n.max()) if n.size else 1
    k = np.arange(k_max)
    present = k[None, :] < n[:, None]
    if weights is not None:
        present = present & weights
    u = (k[None, :] + 0.5) / n[:, None] * np.asarray(length_m, float)[:, None]
    r2 = lateral[:, None] ** 2 + height_m**2
    peak = np.zeros(lateral.size)
    for j in range(k_max):
        rho = np.sqrt(r2 + (u - u[:, j : j + 1]) ** 2)
        total = np.where(present, _dipole_kernel(rho, crossover_m), 0.0).sum(axis=1) / n
        peak = np.maximum(peak, np.where(present[:, j], total, 0.0))
    return peak


# --------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class Detections:
    """What :func:`detect` returns.

    ``detections``: the contract's ``det_id, sensor_id, t_on, t_off, strength_nT, side``,
    in time order. ``truth``: ``det_id, vehicle_id, kind`` (``vehicle_id`` is ``None`` for
    false events; ids as in the trajectories). ``passes``: one row per vehicle–sensor pass
    the model considered, with the true times (for tests and calibration): ``vehicle_id,
    sensor_id, t_on, t_mid, t_off`` (s), ``dy_m`` (vehicle centre minus sensor, m), ``near``.
    """

    detections: pd.DataFrame
    truth: pd.DataFrame
    passes: pd.DataFrame


def _vehicle_table(vehicles: pd.DataFrame, tr: SortedTrajectories, cfg: SensingConfig):
    """Vehicle attributes aligned with the trajectory codes."""
    for column in ("vehicle_id", "vtype", "length_m"):
        if column not in vehicles.columns:
            raise ValueError(f"vehicles frame lacks column {column!r}")
    pos = pd.Index(vehicles["vehicle_id"]).get_indexer(tr.ids)
    if np.any(pos < 0):
        raise ValueError(f"vehicle {tr.ids[np.flatnonzero(pos < 0)[0]]!r} has no vehicles row")
    vt = vehicles["vtype"].to_numpy(dtype=object)[pos]
    unknown = sorted(set(vt) - set(cfg.signature_nT))
    if unknown:
        raise ValueError(
            f"vehicle type {unknown[0]!r} has no magnetic signature; known: "
            + ", ".join(cfg.signature_nT)
        )
    length = vehicles["length_m"].to_numpy(dtype=float)[pos]
    if "width_m" in vehicles.columns:
        width = vehicles["width_m"].to_numpy(dtype=float)[pos]
    else:
        width = np.where(np.isin(vt, ("bus", "truck")), 2.55, 1.8)
    return vt, length, width


def detect(
    trajectories: pd.DataFrame | SortedTrajectories,
    vehicles: pd.DataFrame,
    sensors: pd.DataFrame,
    config: SensingConfig = SensingConfig(),
    *,
    t_from: float = 0.0,
    t_to: float = np.inf,
    seed: int = 0,
) -> Detections:
    """Detections of ``vehicles`` driving ``trajectories`` past ``sensors``.

    Parameters
    ----------
    trajectories : DataFrame or SortedTrajectories
        ``vehicle_id, t, x_m, y_m, lane, speed_mps`` (s, m, m/s; ``x_m`` the front bumper).
        Sampling at 0.1 s is ideal; coarser sampling is interpolated linearly.
    vehicles : DataFrame
        ``vehicle_id, vtype, length_m`` and optionally ``width_m`` (m); ``vtype`` must have a
        signature in ``config.signature_nT``.
    sensors : DataFrame
        The contract's sensors frame (``sensor_id, x_m, y_m`` and optionally ``line``).
    config : SensingConfig
        Model and fault parameters.
    t_from, t_to : float
        Recording window, s: reports whose (sensor-clock) times fall outside are dropped.
        False events are drawn over this window (which must then be finite).
    seed : int
        Seed of the named random streams.

    Returns
    -------
    Detections

    Notes
    -----
    Merging compares each event with the latest end among the earlier events at the same
    sensor, so a chain of overlapping events becomes one report. A far-lane event is never
    split. When two overlapping events are merged, the report carries the dominant
    (strongest real) vehicle, and the other vehicle simply has no report at that sensor.
    """
    cfg = config
    tr = trajectories if isinstance(trajectories, SortedTrajectories) else prepare(trajectories)
    layout = Layout.from_frame(sensors)
    n_s = layout.n_sensors
    vtype, length, width = _vehicle_table(vehicles, tr, cfg)
    n_v = tr.n_vehicles

    # Per-vehicle magnetic signature and far-side visibility.
    z_sig = stream(seed, "sensing.signature").standard_normal(n_v)
    median = np.array([cfg.signature_nT[v] for v in vtype], dtype=float)
    signature = median * np.exp(cfg.signature_sigma * z_sig)
    p_far_class = np.array([cfg.far_detect_prob.get(v, 0.0) for v in vtype], dtype=float)
    with np.errstate(divide="ignore"):
        logit = np.log(p_far_class) - np.log1p(-np.minimum(p_far_class, 1 - 1e-12))
    logit = logit + cfg.far_signature_exponent * cfg.signature_sigma * z_sig
    p_far_vehicle = np.where(p_far_class > 0, 1.0 / (1.0 + np.exp(-logit)), 0.0)
    n_dip = np.array([cfg.n_dipoles.get(v, 2) for v in vtype], dtype=np.int64)
    # The signature is the vehicle's own peak at 1.75 m; the dipole array shapes the rest.
    reference = peak_field(np.full(n_v, 1.75), length, n_dip, cfg.dipole_height_m, cfg.crossover_m)

    # Passes: every vehicle × every sensor whose position lies within the vehicle's span.
    s_order = np.argsort(layout.x_m, kind="stable")
    xs_sorted = layout.x_m[s_order]
    x_first = tr.x[tr.start] if n_v else np.zeros(0)
    x_last = tr.x[tr.stop - 1] if n_v else np.zeros(0)
    lo = np.searchsorted(xs_sorted, x_first, side="left")
    hi = np.searchsorted(xs_sorted, x_last, side="right")
    count = np.maximum(hi - lo, 0)
    pv = np.repeat(np.arange(n_v), count)
    within = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    ps = s_order[np.repeat(lo, count) + within]
    # Canonical order (vehicle, sensor) for the per-pass random draws.
    order = np.lexsort((ps, pv))
    pv, ps = pv[order], ps[order]
    n_p = pv.size

    def draw(name, kind="uniform"):
        rng = stream(seed, f"sensing.{name}")
        return rng.random(n_p) if kind == "uniform" else rng.standard_normal(n_p)

    x_s = layout.x_m[ps]
    lead = cfg.on_lead_m + cfg.on_lead_sd_m * draw("on_jitter", "normal")
    lag = cfg.off_lag_m + cfg.off_lag_sd_m * draw("off_jitter", "normal")
    lead = np.maximum(lead, 0.0)
    lag = np.maximum(lag, 0.0)
    t_on, _, _, ok_on = tr.at_position(pv, x_s - lead)
    t_mid, i_mid, f_mid, ok_mid = tr.at_position(pv, x_s + 0.5 * length[pv])
    t_off, _, _, ok_off = tr.at_position(pv, x_s + lag + length[pv])
    valid = ok_on & ok_mid & ok_off
    y_mid = tr.interpolate("y", i_mid, f_mid)
    lane_mid = tr.interpolate("lane", i_mid, f_mid)
    dy = y_mid - layout.y_m[ps]
    rel = layout.line[ps] - lane_mid
    near = valid & ((rel == 0) | (rel == 1))
    far = valid & ((rel == -1) | (rel == 2))

    seen_near = near & (draw("miss") >= cfg.miss_rate)
    seen_far = far & (draw("far") < p_far_vehicle[pv])
    seen = seen_near | seen_far

    # Strength of each pass.
    gain = np.exp(cfg.sensor_gain_sigma * stream(seed, "sensing.gain").standard_normal(n_s))
    noise_mult = np.exp(cfg.strength_noise_sigma * draw("strength", "normal"))
    noise_add = cfg.sensor_noise_nT * draw("strength_add", "normal")

    def strength(idx, weights=None):
        v = pv[idx]
        field_ = peak_field(
            dy[idx], length[v], n_dip[v], cfg.dipole_height_m, cfg.crossover_m, weights
        )
        s = signature[v] * field_ / reference[v] * gain[ps[idx]] * noise_mult[idx]
        return np.maximum(s + noise_add[idx], 0.0)

    # Split: a long vehicle's near event becomes two parts around a cut along its length.
    u_split = draw("split")
    f_split = 0.35 + 0.3 * draw("split_where")
    split = seen_near & (length[pv] >= cfg.split_min_length_m) & (u_split < cfg.split_rate)
    whole = np.flatnonzero(seen & ~split)
    parts = np.flatnonzero(split)
    cut = f_split[parts] * length[pv[parts]]
    t_cut_a, _, _, ok_a = tr.at_position(pv[parts], x_s[parts] + cut)
    t_cut_b, _, _, ok_b = tr.at_position(pv[parts], x_s[parts] + cut + cfg.split_gap_m)
    ok = ok_a & ok_b
    parts, cut, t_cut_a, t_cut_b = parts[ok], cut[ok], t_cut_a[ok], t_cut_b[ok]
    k = np.arange(int(n_dip.max()) if n_v else 1)
    pos_k = (k[None, :] + 0.5) / n_dip[pv[parts]][:, None] * length[pv[parts]][:, None]
    front = pos_k < cut[:, None]
    kind_whole = np.where(seen_near[whole], _VEHICLE, _FAR)

    # Events from vehicles: whole, then the two parts of split ones.
    ev_pass = np.concatenate([whole, parts, parts])
    ev_on = np.concatenate([t_on[whole], t_on[parts], t_cut_b])
    ev_off = np.concatenate([t_off[whole], t_cut_a, t_off[parts]])
    ev_strength = np.concatenate([strength(whole), strength(parts, front), strength(parts, ~front)])
    ev_kind = np.concatenate([kind_whole, np.full(2 * parts.size, _SPLIT)])
    ev_merge_u = np.concatenate(
        [draw("merge")[whole], draw("merge")[parts], draw("merge_b")[parts]]
    )
    ev_side = _side(dy[ev_pass], width[pv[ev_pass]], draw("side")[ev_pass], cfg)
    ev_vehicle = pv[ev_pass]
    ev_sensor = ps[ev_pass]

    # False events.
    f_sensor, f_on, f_off, f_strength, f_side, f_merge_u = _false_events(
        n_s, t_from, t_to, cfg, seed
    )
    ev_sensor = np.concatenate([ev_sensor, f_sensor])
    ev_on = np.concatenate([ev_on, f_on])
    ev_off = np.concatenate([ev_off, f_off])
    ev_strength = np.concatenate([ev_strength, f_strength])
    ev_side = np.concatenate([ev_side, f_side])
    ev_kind = np.concatenate([ev_kind, np.full(f_on.size, _FALSE)])
    ev_vehicle = np.concatenate([ev_vehicle, np.full(f_on.size, -1)])
    ev_merge_u = np.concatenate([ev_merge_u, f_merge_u])
    ev_true_side = np.concatenate([np.sign(dy[ev_pass]), f_side])

    sensor, on, off, strength_, side, kind, vehicle = _merge(
        ev_sensor,
        ev_on,
        ev_off,
        ev_strength,
        ev_side,
        ev_true_side,
        ev_kind,
        ev_vehicle,
        ev_merge_u,
        cfg,
    )
    on, off = _sensor_clock(sensor, on, off, n_s, t_from, t_to, cfg, seed)
    keep = (on >= t_from) & (off <= t_to)
    keep &= ~_lost_batches(sensor, off, n_s, t_from, t_to, cfg, seed)
    sensor, on, off, strength_, side, kind, vehicle = (
        a[keep] for a in (sensor, on, off, strength_, side, kind, vehicle)
    )
    order = np.lexsort((off, sensor, on))
    sensor, on, off, strength_, side, kind, vehicle = (
        a[order] for a in (sensor, on, off, strength_, side, kind, vehicle)
    )
    width_id = max(6, len(str(on.size)))
    det_id = np.array([f"d{i:0{width_id}d}" for i in range(1, on.size + 1)], dtype=object)
    detections = pd.DataFrame(
        {
            "det_id": det_id,
            "sensor_id": layout.sensor_id[sensor],
            "t_on": on,
            "t_off": off,
            "strength_nT": strength_,
            "side": side.astype(np.int8),
        }
    )
    vehicle_ids = np.empty(vehicle.size, dtype=object)
    real = vehicle >= 0
    vehicle_ids[real] = tr.ids[vehicle[real]]
    vehicle_ids[~real] = None
    truth = pd.DataFrame(
        {
            "det_id": det_id,
            "vehicle_id": vehicle_ids,
            "kind": np.array(KIND_CODES, dtype=object)[kind],
        }
    )
    pass_rows = np.flatnonzero(valid)
    passes = pd.DataFrame(
        {
            "vehicle_id": tr.ids[pv[pass_rows]],
            "sensor_id": layout.sensor_id[ps[pass_rows]],
            "t_on": t_on[pass_rows],
            "t_mid": t_mid[pass_rows],
            "t_off": t_off[pass_rows],
            "dy_m": dy[pass_rows],
            "near": near[pass_rows],
        }
    )
    return Detections(detections, truth, passes)


def _side(dy, width, u, cfg: SensingConfig):
    """Reported side: sign of ``dy`` (vehicle left of the sensor → +1), with errors."""
    side = np.where(dy > 0, 1, -1)
    # Straddling the sensor, the field direction grows ambiguous towards the centre.
    straddle = cfg.straddle_side_error * np.clip(1.0 - np.abs(dy) / (0.5 * width), 0.0, 1.0)
    p_wrong = np.maximum(cfg.side_error_rate, straddle)
    side = np.where(u < p_wrong, -side, side)
    return np.where(np.abs(dy) < cfg.side_unknown_m, 0, side)


def _false_events(n_s, t_from, t_to, cfg: SensingConfig, seed):
    rng = stream(seed, "sensing.false")
    span = t_to - t_from
    if cfg.false_rate_per_h <= 0 or n_s == 0:
        empty = np.zeros(0)
        return empty.astype(np.int64), empty, empty, empty, empty.astype(np.int64), empty
    if not np.isfinite(span):
        raise ValueError("false events need a finite recording window (t_to)")
    counts = rng.poisson(cfg.false_rate_per_h * span / 3600.0, n_s)
    sensor = np.repeat(np.arange(n_s), counts)
    n = sensor.size
    u = rng.random((n, 5))
    on = t_from + u[:, 0] * span
    from scipy.special import ndtri

    dur = cfg.false_duration_s * np.exp(0.5 * ndtri(np.clip(u[:, 1], 1e-12, 1 - 1e-12)))
    strength = cfg.false_strength_nT * np.exp(0.5 * ndtri(np.clip(u[:, 2], 1e-12, 1 - 1e-12)))
    side = np.where(u[:, 3] < 0.5, -1, 1)
    return sensor, on, on + dur, strength, side, u[:, 4]


def _merge(sensor, on, off, strength, side, true_side, kind, vehicle, u, cfg: SensingConfig):
    """Merge overlapping events at one sensor into single reports (see :func:`detect`)."""
    order = np.lexsort((off, on, sensor))
    sensor, on, off, strength, side, true_side, kind, vehicle, u = (
        a[order] for a in (sensor, on, off, strength, side, true_side, kind, vehicle, u)
    )
    n = on.size
    if n == 0:
        return sensor, on, off, strength, side, kind, vehicle
    span = float(off.max() - on.min()) + 1.0
    base = sensor * span - on.min()
    latest_end = np.maximum.accumulate(base + off)
    overlap = np.zeros(n, dtype=bool)
    overlap[1:] = (sensor[1:] == sensor[:-1]) & (base[1:] + on[1:] <= latest_end[:-1])
    same = np.zeros(n, dtype=bool)
    same[1:] = true_side[1:] == true_side[:-1]
    p = np.where(same, cfg.merge_prob_same_side, cfg.merge_prob_opposite)
    joined = overlap & (u < p)
    group = np.cumsum(~joined) - 1
    starts = np.flatnonzero(~joined)
    size = np.diff(np.append(starts, n))
    # Dominant member: the strongest real (non-false) event of the group.
    rank = np.where(kind == _FALSE, -1.0, strength)
    best = np.lexsort((-rank, group))
    first_of_group = np.r_[True, group[best][1:] != group[best][:-1]]
    dom = best[first_of_group]
    g_on = on[starts]
    g_off = np.maximum.reduceat(off, starts)
    g_strength = np.maximum.reduceat(strength, starts)
    g_kind = np.where(size > 1, _MERGED, kind[dom])
    g_kind = np.where((size > 1) & (kind[dom] == _FALSE), _FALSE, g_kind)
    g_vehicle = np.where(g_kind == _FALSE, -1, vehicle[dom])
    return sensor[starts], g_on, g_off, g_strength, side[dom], g_kind, g_vehicle


def _sensor_clock(sensor, on, off, n_s, t_from, t_to, cfg: SensingConfig, seed):
    """Quantise to each sensor's sampling grid, then add its NTP offset (s)."""
    if cfg.sample_period_s > 0:
        phase = stream(seed, "sensing.sample_phase").random(n_s) * cfg.sample_period_s
        ph = phase[sensor]
        period = cfg.sample_period_s
        on = ph + np.ceil((on - ph) / period) * period
        off = ph + np.ceil((off - ph) / period) * period
    if cfg.clock_sd_s <= 0 and cfg.clock_outlier_rate <= 0:
        return on, off
    offset = clock_offsets(n_s, t_from, t_to, cfg, seed)
    return on + offset(sensor, on), off + offset(sensor, on)


def clock_offsets(n_s, t_from, t_to, cfg: SensingConfig, seed):
    """Per-sensor NTP offsets as a function ``offset(sensor, t) -> seconds``.

    Each sensor polls every ``2**m`` seconds within ``[ntp_poll_min_s, ntp_poll_max_s]``
    (drawn per sensor) from a random phase; after each poll its offset is redrawn:
    normal with ``clock_sd_s``, or with probability ``clock_outlier_rate`` an outlier of
    ``±U(clock_outlier_min_s, clock_outlier_max_s)``.
    """
    rng = stream(seed, "sensing.clock")
    lo = int(np.ceil(np.log2(max(cfg.ntp_poll_min_s, 1.0))))
    hi = int(np.floor(np.log2(max(cfg.ntp_poll_max_s, cfg.ntp_poll_min_s, 1.0))))
    poll = 2.0 ** rng.integers(lo, max(hi, lo) + 1, n_s)
    phase = rng.random(n_s) * poll
    span = (t_to - t_from) if np.isfinite(t_to) else 86400.0
    n_epochs = int(np.ceil(span / 2.0**lo)) + 2
    u = rng.random((n_s, n_epochs, 4))
    from scipy.special import ndtri

    normal = cfg.clock_sd_s * ndtri(np.clip(u[..., 0], 1e-12, 1 - 1e-12))
    mag = cfg.clock_outlier_min_s + (cfg.clock_outlier_max_s - cfg.clock_outlier_min_s) * u[..., 1]
    outlier = u[..., 2] < cfg.clock_outlier_rate
    sign = np.where(u[..., 3] < 0.5, -1.0, 1.0)
    table = np.where(outlier, sign * mag, normal)

    def offset(sensor, t):
        epoch = np.floor((t - t_from - phase[sensor]) / poll[sensor]).astype(np.int64) + 1
        return table[sensor, np.clip(epoch, 0, n_epochs - 1)]

    return offset


def _lost_batches(sensor, t_report, n_s, t_from, t_to, cfg: SensingConfig, seed):
    """True for events in a report batch that never arrived."""
    if cfg.batch_loss_rate <= 0 or sensor.size == 0:
        return np.zeros(sensor.size, dtype=bool)
    rng = stream(seed, "sensing.batches")
    phase = rng.random(n_s) * cfg.batch_period_s
    span = (t_to - t_from) if np.isfinite(t_to) else float(t_report.max() - t_from)
    n_batches = int(np.ceil(span / cfg.batch_period_s)) + 2
    lost = rng.random((n_s, n_batches)) < cfg.batch_loss_rate
    batch = np.floor((t_report - t_from - phase[sensor]) / cfg.batch_period_s).astype(np.int64) + 1
    return lost[sensor, np.clip(batch, 0, n_batches - 1)]
