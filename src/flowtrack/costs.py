r"""The link likelihood shared by every tracker: how probable it is that one vehicle produced
a detection, given what is predicted about that vehicle.

Every tracker — the one-hop KM baseline and the global min-cost flow — scores a candidate
link from a *source* (a detection, or a track's Kalman state) to a *target* detection with the
same function, so that the methods differ only in how they optimise and in the price of a
track's mid-road start or end, which each takes at its own best (``LinkModel.p_break``,
:data:`flowtrack.km.KM_P_BREAK`).

Each score is a log-likelihood ratio against the alternative that the target is a false
detection, in natural-log units:

.. math::

    \ell(i \to j) = \ell_\text{time} + \ell_\text{lane} + \ell_\text{occupancy}
                    + \ell_\text{strength} + \ell_\text{detect} - \log \lambda_f

- :math:`\ell_\text{time}`: the target's entry time against the predicted arrival,
  :math:`\log \mathcal N(\Delta t;\ \mu,\ \sigma^2_\text{motion} + 2\sigma_t^2)`, the
  :math:`2\sigma_t^2` being the clock offset and sampling quantisation of both detections,
  mixed with a broad component of weight ``p_time_outlier`` (NTP outliers) and, on hops
  slow enough for a stop, a log-normal travel time of weight ``p_travel_broad`` (queues).
- :math:`\ell_\text{lane}`: the source's lane distribution moved over the hop by the
  lane-change rate, times the probability of the target's ``side`` reading given the lane
  it puts the vehicle in, over the chance of that reading from a false event. The best lane
  is returned with the score, so a tracker knows the lane at the target. A line one lane
  further sees a vehicle with a probability logistic in its strength (heavy vehicles).
- :math:`\ell_\text{occupancy}`, :math:`\ell_\text{strength}`: log occupancy duration and
  log field strength against their predictions, as a ratio of a narrow Gaussian (the same
  vehicle) to a broad one of the same centre (any vehicle); positive when the signature
  matches, negative when it clashes, but never below ``log p_signature_outlier``: the same
  vehicle's signature is an outlier that often (a lane change moving it over a sensor, a
  merged event).
- A merged target: with probability ``p_merged`` the target's event began with an earlier
  vehicle's overlapping field, so this vehicle arrived when the event's own occupancy
  predicted for it ends before the report's exit, ``t_off − exp(predicted log occupancy)``;
  the time term is then taken at that arrival and the occupancy carries no evidence
  (:func:`merged_shift`). The two readings are mixed, ``ℓ_time + ℓ_occupancy`` being the
  first (what the mixture adds to it is :func:`link_loglik`'s ``merged`` term). Only
  vehicles at ``merged_min_speed_mps`` or faster are read so: in a queue a vehicle's
  occupancy changes too much between sensors to tell its own event from a merged one.
  Where the event's start is explained by a satellite reading of another vehicle (a heavy
  vehicle of the next lane on the same side of the line, whose field a sensor cannot
  separate from this one's), the event is both: the link's ``fused`` reading takes the
  satellite's density instead of ``p_merged`` (:func:`satellite_log_density`), and the
  graph mixes it in once the null densities are known (:func:`with_fused`).
- A split target: where the target may be the first part of a split event
  (:func:`flowtrack.satellites.split_occupancy`), the occupancy term mixes in the whole
  event's occupancy, up to the second part's exit.
- :math:`\ell_\text{detect} = \log(1 - p_l) + k \log p_l` for a target reached after
  missing :math:`k` sensors, :math:`p_l` the paper's miss probability.
- :math:`\lambda_f`: false events per sensor per second, the time density of the alternative.

A track's score is its entry score, the sum of its links, and its exit score; a set of tracks
scores the sum over tracks, every detection left out being false at no cost. The trackers
minimise the negated sum (costs are ``-loglik``).

:func:`fit_link_model` estimates every parameter from a result or from ground truth.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields, replace

import numpy as np
import pandas as pd
from scipy.special import log_ndtr

from flowtrack.features import EFFECTIVE_LENGTH_M
from flowtrack.layout import Layout, line_bounds_lane

_LOG_2PI = float(np.log(2.0 * np.pi))

FOLLOW_SPEED_MPS = 15.0
"""The default ``LinkModel.follow_speed_mps``, m/s: chosen ad hoc on ``bench_accuracy``'s
``stopgo`` cases, seeds 1–3, among 10, 15, 20 and 45 m/s, with an earlier spread of
:data:`flowtrack.predictors.FOLLOW_SD_S` and the leader's prediction alone (those runs are not
kept)."""

_LOG_TIME_PARTS = float(np.log(3.0))
"""log of the number of parts of :func:`time_loglik` (Gaussian, clock outlier, stop/restart):
their sum reaches a level only if one part reaches a third of it."""


@dataclass(frozen=True)
class LinkModel:
    """Parameters of the link likelihood. All have defaults from ../shared/docs/sensing.md;
    :func:`fit_link_model` estimates them from data.

    Attributes
    ----------
    p_miss : float
        Probability that a vehicle passes a sensor of its lane undetected (the paper's
        :math:`p_l`). Default 0.05 (per-event detection ~90–99 %).
    false_per_sensor_h : float
        False events per sensor per hour. Default 1 (0.1–2, a GUESS).
    p_side_error : float
        Probability that ``side`` reads the wrong side. Default 0.05 (3–10 %).
    p_side_unknown : float
        Probability that ``side`` is 0 (unknown). Default 0.01.
    p_far_line : float
        Probability that a vehicle of the reference strength passing a sensor one lane
        further than the lines bounding its lane is detected by it (a heavy vehicle seen
        from the next lane). Default 0.005 (sensing.md: cars ≈ 0, heavy vehicles 5–50 %).
    far_line_strength_slope : float
        Growth of the log-odds of such a far detection per unit of the vehicle's log
        strength on its own lines above ``reference_log_strength``. Default 3 (a GUESS: heavy
        vehicles' fields are 3–4× a car's and they are seen from afar 10–100× as often).
    reference_log_strength : float
        The typical vehicle's log strength (log nT) on its own lines. Default log 3000 nT.
    lane_changes_per_km : float
        Lane changes per vehicle-kilometre. Default 0.4 (0.3–0.5).
    sigma_time_s : float
        Timing noise of one detection, seconds: its sensor's clock offset and the sampling
        quantisation together. Default 0.025 (offsets 1–20 ms ⊕ a 66 ms period / √12).
    speed_cv : float
        Relative spread of a vehicle's speed around the prior it is predicted from when no
        track state is known (a local traffic speed). Default 0.08.
    speed_noise_mps : float
        Absolute part of that spread, m/s: the speed varies around the prior by
        ``√(speed_cv² v² + speed_noise²)``, so relatively much more in slow traffic (a queue
        creeps, stops and starts). Default 1.5.
    speed_change_mps : float
        Typical change of a vehicle's speed between two consecutive detections, m/s; it
        moves the occupancy (``∝ 1 / speed``) from one detection to the next. Default 1.5.
    sigma_log_occupancy : float
        Spread of log occupancy between two detections of one vehicle, beyond timing
        quantisation. Default 0.08.
    sigma_log_occupancy_any : float
        Spread of log occupancy among vehicles at one place and time (lengths, speeds).
        Default 0.45.
    sigma_log_strength_same : float
        Spread of log strength between two detections of one vehicle on the same line.
        Default 0.15.
    sigma_log_strength_other : float
        The same between the two lines of a lane (the vehicle's lateral offset moves
        strength from one line to the other). Default 0.35.
    sigma_log_strength_any : float
        Spread of log strength among vehicles. Default 0.7.
    effective_length_m : float
        Typical magnetic length (m) = occupancy × speed. Default 6.5.
    flow_veh_per_h_lane : float
        Vehicles per hour per lane, the density of track entries at the road's start.
        Default 1500.
    p_break : float
        Probability that a track starts or ends away from the road's ends and the window's
        edges (a vehicle lost for longer than the skip limit). Default 1e-3 for the flow
        trackers. Dearer breaks score higher on ``stopgo`` (the keep release's runs: IDF1
        0.869 at 1e-4, 0.860 at 1e-3, 0.821 at 1e-2 on ``bench_accuracy``'s cases, variants
        ``flow-break-1e-4`` and ``flow-break-1e-2``; 0.911 against 0.906 on seeds 4–7, 0.909
        against 0.905 with the sensors measured again; ``free`` and ``dense``
        alike at 1e-4, 0.995 and 0.991 at 1e-2) but tie the windows' decisions together: at
        1e-4 moving the grid by half a window changed 0.58 % of the assignments on
        ``bench_windows``' 10-min ``stopgo`` case against 0.45 %, 0.44 % against 0.16 % with
        one sweep, before windows behind a queue looked a whole window ahead
        (:func:`flowtrack.windows._window_end`); with it and the sweeps keeping their links
        (``keep_nats``), 0.37 % against 0.31 % and 0.18 % against 0.08 %
        (``bench_windows_shift_break.json`` against ``bench_windows_shift.json``), but
        ``tests/test_windows.py``'s case then moved 0.65 % against 0.26 %, past the 0.5 %
        it holds (``bench_windows_shift_small_break.json``; with one sweep 0.54 % at commit
        0dc874e). The KM baseline prices breaks at its own best,
        :data:`flowtrack.km.KM_P_BREAK`.
    p_split : float
        Probability that a detection is followed at the same sensor by a second event of the
        same vehicle (a long vehicle whose field dips between axles). Default 0.03 (5–15 %
        of trucks, a GUESS).
    split_gap_s : float
        Mean gap between the parts of a split event, s. Default 0.1 (a GUESS).
    far_strength_log_ratio : float
        Mean log ratio of the strength a line not bounding the vehicle's lane reads to the
        strength of the vehicle's own line at that cross-section. Default −1.1 (a field
        falling off about as 1/r from 1.75 m to 5.25 m).
    sigma_far_strength : float
        Its spread. Default 0.5.
    p_time_outlier : float
        Share of detections whose time is off by far more than ``sigma_time_s`` (a sensor's
        clock after an outlying NTP poll). Default 0.01 (sensing.md: 1 % of polls).
    sigma_time_outlier_s : float
        Spread of those timing errors, seconds. Default 0.12 (outliers of 50–200 ms).
    p_travel_broad : float
        Probability that a hop's travel time departs from the motion prediction by a
        factor (the vehicle stops in a queue, or starts again) on a hop slow enough for a
        stop (see ``brake_mps2``). Default 0.05 (a GUESS; :func:`fit_link_model` estimates
        it).
    sigma_log_travel_broad : float
        Spread of the log travel time in that case. Default 1.0 (a factor e).
    brake_mps2 : float
        Deceleration, m/s², that decides which hops may hold a stop: a vehicle predicted at
        ``v = dx / τ`` can stop within ``dx`` only if ``v² ≤ 2 · brake · dx`` (at the default
        3 m/s², below 9.5 m/s on a 15 m hop).
    p_signature_outlier : float
        Share of detections whose occupancy or strength departs from the vehicle's usual
        one far more than the spreads above say. Default 0.03 (a GUESS: lane changes,
        merged and split events).
    p_merged : float
        Probability that a vehicle's detection is fused with an earlier vehicle's event at
        the same sensor (two fields overlapping in time: a heavy vehicle of the next lane,
        a close follower), so that the report starts at the other vehicle's entry and ends
        at this one's exit. Default 0.01 (sensing.md: 98 % of vehicles passing a line
        sensor at once are separated; about 1 % of the simulator's detections are merged).
    merged_min_speed_mps : float
        Slowest vehicle, m/s, whose links are read as merged events: below it a vehicle's
        occupancy (length over speed) changes too much from one sensor to the next to tell
        its own from a merged one. Default 15 (a GUESS; the clock estimate's steady speed).
    follow_speed_mps : float
        Below this speed a tracked vehicle with a leader is predicted to follow it, m/s:
        when the re-weighting costs links from tracks
        (:class:`flowtrack.predictors.TrackPredictor`), its travel times are mostly its
        leader's one jam spacing further on (Newell's car-following model). Default
        :data:`FOLLOW_SPEED_MPS`; 0 turns following off (``flowtrack solve --no-follow``).
        Following gains on the simulator's stop-and-go and on real NGSIM traffic and leaves
        free and dense flow as they were, but the result moves more with the window grid
        (``benchmarks/README.md``, "Following the vehicle ahead").
    keep_nats : float
        Score, nats, added to a link that the solution a re-weighting sweep is costed from
        holds (two consecutive detections of one of its tracks;
        :meth:`flowtrack.predictors.TrackPredictor.successor`): a sweep then leaves the
        previous sweep's chains only where its costs prefer another link by more than this.
        The sweeps do not converge, and each moves near-ties with the window grid; held
        near the previous solution they move less. Default 0.5 (a factor of 1.65); 0 turns
        it off. Chosen ad hoc among 0.5, 1 and 2 on ``bench_accuracy``'s ``stopgo`` seeds
        1–7 and the grid shift of ``tests/test_windows.py``'s small case on seeds 1–10
        (``benchmarks/README.md``, "Keeping the previous sweep's links").
    v_min_mps, v_max_mps : float
        Feasible speeds, m/s (0.3–45): links implying other speeds are not considered.
    """

    p_miss: float = 0.05
    false_per_sensor_h: float = 1.0
    p_side_error: float = 0.05
    p_side_unknown: float = 0.01
    p_far_line: float = 0.005
    far_line_strength_slope: float = 3.0
    reference_log_strength: float = float(np.log(3000.0))
    lane_changes_per_km: float = 0.4
    sigma_time_s: float = 0.025
    speed_cv: float = 0.08
    speed_noise_mps: float = 1.5
    speed_change_mps: float = 1.5
    sigma_log_occupancy: float = 0.08
    sigma_log_occupancy_any: float = 0.45
    sigma_log_strength_same: float = 0.15
    sigma_log_strength_other: float = 0.35
    sigma_log_strength_any: float = 0.7
    effective_length_m: float = EFFECTIVE_LENGTH_M
    flow_veh_per_h_lane: float = 1500.0
    p_break: float = 1e-3
    p_split: float = 0.03
    split_gap_s: float = 0.1
    far_strength_log_ratio: float = -1.1
    sigma_far_strength: float = 0.5
    p_time_outlier: float = 0.01
    sigma_time_outlier_s: float = 0.12
    p_travel_broad: float = 0.05
    sigma_log_travel_broad: float = 1.0
    brake_mps2: float = 3.0
    p_signature_outlier: float = 0.03
    p_merged: float = 0.01
    merged_min_speed_mps: float = 15.0
    follow_speed_mps: float = FOLLOW_SPEED_MPS
    keep_nats: float = 0.5
    v_min_mps: float = 0.3
    v_max_mps: float = 45.0

    def __post_init__(self):
        if 0 < self.merged_min_speed_mps < self.follow_speed_mps:
            raise ValueError(
                f"follow_speed_mps ({self.follow_speed_mps}) above merged_min_speed_mps "
                f"({self.merged_min_speed_mps}): a follower's merged reading would be scored "
                "from its leader's prediction alone; lower follow_speed_mps too (0 turns "
                "following off)"
            )

    def to_dict(self) -> dict[str, float]:
        """Parameters as a plain dict (JSON-safe)."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @property
    def log_false_density(self) -> float:
        """log of the false-event rate per sensor per second (the alternative's density)."""
        return float(np.log(self.false_per_sensor_h / 3600.0))


# --------------------------------------------------------------------------- predictions


def travel_prediction(
    model: LinkModel, dx_m: np.ndarray, speed_mps: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted travel time over ``dx_m`` at ``speed_mps`` and its variance (s, s²).

    The speed's spread around the prior, relative ``speed_cv`` and absolute
    ``speed_noise_mps``, becomes a travel-time spread by the delta method,
    ``σ_t = (dx / v) · √(cv² + (noise / v)²)``. Speeds are floored at ``model.v_min_mps``.
    """
    v = np.maximum(np.asarray(speed_mps, dtype=float), model.v_min_mps)
    mean = np.asarray(dx_m, dtype=float) / v
    rel_var = model.speed_cv**2 + (model.speed_noise_mps / v) ** 2
    return mean, mean**2 * rel_var


def travel_time_bounds(model: LinkModel, dx_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest feasible travel time (s) over ``dx_m`` metres, with timing slack.

    A hop of zero length (the other line of the same cross-section) may take up to
    ±4 timing sigmas either way.
    """
    dx = np.asarray(dx_m, dtype=float)
    slack = 4.0 * np.sqrt(2.0) * model.sigma_time_s
    return dx / model.v_max_mps - slack, dx / model.v_min_mps + slack


# --------------------------------------------------------------------------- score terms


def _log_normal_pdf(z2, var):
    return -0.5 * (z2 + np.log(var) + _LOG_2PI)


def time_loglik(
    model: LinkModel,
    dt_s: np.ndarray,
    mean_s: np.ndarray,
    var_s2: np.ndarray,
    n_timing: int = 2,
    dx_m: np.ndarray | None = None,
) -> np.ndarray:
    """log density (1/s) of an observed time difference given a predicted mean and variance.

    ``var_s2`` is the motion part (s²); the timing noise ``σ_t²`` of ``n_timing`` detections
    is added here: 2 when the source is a detection (both ends' clocks), 1 when the source is
    a Kalman state, whose covariance already holds its own detections' timing noise.

    The density is a mixture: the Gaussian; with probability ``p_time_outlier`` the same with
    ``sigma_time_outlier_s²`` more variance (a clock outlier); and, when the hop length
    ``dx_m`` (m) is given and the predicted speed ``dx / mean`` would let the vehicle stop
    within it (``v² ≤ 2 · brake_mps2 · dx``), with probability ``p_travel_broad`` a log-normal
    travel time around the prediction of log spread ``sigma_log_travel_broad`` (a stop or a
    restart; only for positive ``dt_s``). The last two bound the penalty of an early or late
    detection.
    """
    dt = np.asarray(dt_s, dtype=float)
    mean = np.asarray(mean_s, dtype=float)
    var = np.asarray(var_s2, dtype=float) + n_timing * model.sigma_time_s**2
    d2 = (dt - mean) ** 2
    broad = model.p_travel_broad > 0 and dx_m is not None
    hop = (dt > 0) & stop_possible(model, dx_m, mean) if broad else np.zeros(np.shape(d2), bool)
    # The Gaussian keeps the weight the stop/restart part does not take where it applies.
    main = np.log1p(-model.p_time_outlier - np.where(hop, model.p_travel_broad, 0.0))
    terms = [main + _log_normal_pdf(d2 / var, var)]
    if model.p_time_outlier > 0:
        wide = var + model.sigma_time_outlier_s**2
        terms.append(np.log(model.p_time_outlier) + _log_normal_pdf(d2 / wide, wide))
    if broad:
        with np.errstate(divide="ignore", invalid="ignore"):
            log_dt = np.log(np.where(hop, dt, 1.0))
            ratio2 = (log_dt - np.log(np.where(hop, mean, 1.0))) ** 2
        sb2 = model.sigma_log_travel_broad**2
        part = np.log(model.p_travel_broad) + _log_normal_pdf(ratio2 / sb2, sb2) - log_dt
        terms.append(np.where(hop, part, -np.inf))
    # Pairwise in order: what ``logaddexp.reduce`` over the stacked terms computes, without
    # stacking them.
    return functools.reduce(np.logaddexp, terms)


def _mixed_time(model, time, dt_s, alternative, n_timing, dx_m):
    """``time`` (nats) mixed with the time term of the ``alternative`` prediction where it
    has a finite log weight (see :func:`link_loglik`)."""
    alt_mean, alt_var, log_weight = alternative
    at = np.flatnonzero(np.isfinite(log_weight))
    if at.size == 0:
        return time
    dx = None if dx_m is None else np.broadcast_to(dx_m, np.shape(time))[at]
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), np.shape(time))[at]
    other = time_loglik(model, dt, alt_mean[at], alt_var[at], n_timing, dx)
    w = log_weight[at]
    time = np.array(time, dtype=float)
    time[at] = np.logaddexp(np.log1p(-np.exp(w)) + time[at], w + other)
    return time


def stop_possible(model: LinkModel, dx_m, mean_s) -> np.ndarray:
    """Whether a vehicle predicted to cover ``dx_m`` metres in ``mean_s`` seconds could stop
    on the way: ``(dx / mean)² ≤ 2 · brake_mps2 · dx``, i.e. ``mean² ≥ dx / (2 brake)``."""
    dx = np.asarray(dx_m, dtype=float)
    mean = np.asarray(mean_s, dtype=float)
    return (dx > 1.0) & (mean > 0) & (mean * mean * 2.0 * model.brake_mps2 >= dx)


def broad_travel_window(model: LinkModel, mean_s: np.ndarray, n_sigmas: float):
    """Travel times (s) within ``n_sigmas`` of the broad log-normal component of
    :func:`time_loglik` around predictions ``mean_s``: ``mean · exp(± n σ)``."""
    factor = np.exp(n_sigmas * model.sigma_log_travel_broad)
    mean = np.asarray(mean_s, dtype=float)
    return mean / factor, mean * factor


def time_window(model: LinkModel, var_s2: np.ndarray, min_loglik: np.ndarray) -> np.ndarray:
    """Half-width (s) around the predicted time outside which the Gaussian parts of
    :func:`time_loglik` are below ``min_loglik``; NaN where they are below it everywhere.

    Each of the time term's three parts is bounded by itself at ``min_loglik − log 3``, so
    the window may be a little wider than needed but never narrower. The log-normal
    stop/restart part is bounded separately by :func:`broad_travel_window_above`.
    """
    floor = np.asarray(min_loglik, dtype=float) - _LOG_TIME_PARTS
    var = np.asarray(var_s2, dtype=float) + 2.0 * model.sigma_time_s**2
    parts = [(np.log1p(-model.p_time_outlier), var)]
    if model.p_time_outlier > 0:
        parts.append((np.log(model.p_time_outlier), var + model.sigma_time_outlier_s**2))
    half = np.full(np.broadcast(floor, var).shape, np.nan)
    for w, v in parts:
        room = 2.0 * (w - 0.5 * (np.log(v) + _LOG_2PI) - floor)
        with np.errstate(invalid="ignore"):
            half = np.fmax(half, np.where(room >= 0, np.sqrt(v * np.maximum(room, 0.0)), np.nan))
    return half


def broad_travel_window_above(model: LinkModel, dx_m, mean_s, min_loglik):
    """Travel times (s) outside which the stop/restart part of :func:`time_loglik` is below
    ``min_loglik`` on hops where it applies; NaN elsewhere (see :func:`time_window`).

    The part is ``log p − log(σ √2π) − log dt − z² / 2`` with ``z = log(dt / mean) / σ``;
    bounding ``−log dt`` by ``−log mean + z σ`` gives ``|z| ≤ σ + √(σ² + 2 R)``.
    """
    mean = np.asarray(mean_s, dtype=float)
    floor = np.asarray(min_loglik, dtype=float) - _LOG_TIME_PARTS
    sigma = model.sigma_log_travel_broad
    if model.p_travel_broad <= 0:
        nan = np.full(np.broadcast(mean, floor).shape, np.nan)
        return nan, nan
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.log(model.p_travel_broad) - np.log(sigma) - 0.5 * _LOG_2PI - np.log(mean) - floor
        z = sigma + np.sqrt(sigma**2 + 2.0 * room)
        ok = stop_possible(model, dx_m, mean) & (sigma**2 + 2.0 * room >= 0)
        lo = np.where(ok, mean * np.exp(-z * sigma), np.nan)
        hi = np.where(ok, mean * np.exp(z * sigma), np.nan)
    return lo, hi


def _gaussian_ratio(x, mean, var_near, var_any, p_outlier: float = 0.0) -> np.ndarray:
    """log of ``(1 − p) N(x; mean, var_near) + p N(x; mean, var_any)`` over
    ``N(x; mean, var_any)``; 0 where ``var_near`` is infinite (no prediction: the term carries
    no evidence either way). The ``p_outlier`` share floors it at ``log p_outlier``."""
    d2 = (x - mean) ** 2
    known = np.isfinite(var_near)
    var_near = np.where(known, var_near, 1.0)
    var_any = np.where(known, var_any, 1.0)
    ratio = 0.5 * (np.log(var_any / var_near) - d2 / var_near + d2 / var_any)
    if p_outlier > 0:
        ratio = np.logaddexp(np.log1p(-p_outlier) + ratio, np.log(p_outlier))
    return np.where(known, ratio, 0.0)


def occupancy_loglik(
    model: LinkModel,
    occupancy_s: np.ndarray,
    predicted_log_occupancy: np.ndarray,
    predicted_var: np.ndarray | float = 0.0,
    speed_mps: np.ndarray | float | None = None,
) -> np.ndarray:
    """Signature term of the occupancy duration (log ratio, same vehicle vs any vehicle).

    The variance adds the model's intrinsic spread, the prediction's own variance, the
    quantisation of the target's two time stamps, ``2 σ_t² / occupancy²`` in log units, and,
    when the vehicle's ``speed_mps`` is given, the change of speed since the prediction's
    reading, ``(speed_change_mps / v)²`` (occupancy is length over speed). An infinite
    ``predicted_var`` (nothing known about the source's occupancy) scores 0.
    """
    occ = np.asarray(occupancy_s, dtype=float)
    quant = 2.0 * model.sigma_time_s**2 / occ**2
    var = model.sigma_log_occupancy**2 + predicted_var + quant
    if speed_mps is not None:
        v = np.maximum(np.asarray(speed_mps, dtype=float), model.v_min_mps)
        var = var + (model.speed_change_mps / v) ** 2
    var_any = model.sigma_log_occupancy_any**2 + quant
    return _gaussian_ratio(
        np.log(occ),
        predicted_log_occupancy,
        var,
        np.maximum(var_any, var),
        model.p_signature_outlier,
    )


def strength_loglik(
    model: LinkModel,
    log_strength: np.ndarray,
    predicted_log_strength: np.ndarray,
    same_line: np.ndarray,
    predicted_var: np.ndarray | float = 0.0,
) -> np.ndarray:
    """Signature term of the field strength (log ratio, same vehicle vs any vehicle).

    ``same_line`` says whether the prediction comes from the same lane line as the target
    (tighter) or from the other line of the lane. An infinite ``predicted_var`` (no strength
    known for the source) scores 0.
    """
    spread = np.where(same_line, model.sigma_log_strength_same, model.sigma_log_strength_other)
    var = spread**2 + predicted_var
    var_any = np.maximum(model.sigma_log_strength_any**2, var)
    return _gaussian_ratio(
        np.asarray(log_strength, float),
        predicted_log_strength,
        var,
        var_any,
        model.p_signature_outlier,
    )


def lane_change_probability(model: LinkModel, dx_m: np.ndarray) -> np.ndarray:
    """Probability of changing lane over a hop of ``dx_m`` metres (either direction)."""
    rate = model.lane_changes_per_km / 1000.0
    return -np.expm1(-rate * np.maximum(np.asarray(dx_m, dtype=float), 0.0))


def far_line_probability(model: LinkModel, source_log_strength=None) -> np.ndarray:
    """Probability that a vehicle is detected by a line one lane further than its own.

    Logistic in the vehicle's log strength on its own lines (``source_log_strength``, log nT;
    ``None`` gives the reference vehicle's ``p_far_line``): strong (heavy) vehicles are seen
    from the next lane, cars hardly ever.
    """
    if source_log_strength is None:
        return np.asarray(model.p_far_line)
    logit = np.log(model.p_far_line / (1.0 - model.p_far_line))
    excess = np.asarray(source_log_strength, dtype=float) - model.reference_log_strength
    return 1.0 / (1.0 + np.exp(-(logit + model.far_line_strength_slope * excess)))


def side_probability(
    model: LinkModel, lane: np.ndarray, line: np.ndarray, side: np.ndarray, p_far=None
) -> np.ndarray:
    """P(observed ``side``, detected | vehicle in ``lane``, passing a sensor on ``line``).

    A vehicle in lane k is expected at side +1 from line k and −1 from line k + 1; from any
    other line it is seen only with probability ``p_far`` (default ``p_far_line``, see
    :func:`far_line_probability`), on the side facing it.
    """
    lane, line, side = np.asarray(lane), np.asarray(line), np.asarray(side)
    expected = np.where(line <= lane, 1, -1)
    p_read = np.where(
        side == 0,
        model.p_side_unknown,
        np.where(
            side == expected, 1.0 - model.p_side_error - model.p_side_unknown, model.p_side_error
        ),
    )
    bounding = line_bounds_lane(line, lane)
    far = model.p_far_line if p_far is None else p_far
    return p_read * np.where(bounding, 1.0, far)


def false_side_probability(model: LinkModel, side: np.ndarray) -> np.ndarray:
    """P(observed ``side``) for a false event: either side alike, 0 as often as for vehicles."""
    return np.where(np.asarray(side) == 0, model.p_side_unknown, 0.5 * (1 - model.p_side_unknown))


def lane_transition(model: LinkModel, source_lane_prob: np.ndarray, dx_m: np.ndarray):
    """Lane distribution (n, n_lanes) after a hop of ``dx_m`` metres from ``source_lane_prob``.

    A vehicle changes lane with :func:`lane_change_probability`: from an inner lane to either
    neighbour alike, from an edge lane to its only neighbour; on a one-lane road never. The
    total probability is kept.
    """
    prob = np.asarray(source_lane_prob, dtype=float)
    n_lanes = prob.shape[1]
    if n_lanes < 2:
        return prob.copy()
    q = lane_change_probability(model, dx_m)[:, None]
    to_left = np.full(n_lanes, 0.5)
    to_left[0], to_left[-1] = 1.0, 0.0
    to_right = 1.0 - to_left
    moved = prob * (1.0 - q)
    moved[:, 1:] += q * to_left[:-1] * prob[:, :-1]
    moved[:, :-1] += q * to_right[1:] * prob[:, 1:]
    return moved


def _lane_joint(model: LinkModel, source_lane_prob, line, side, dx_m, source_log_strength):
    """The lane distribution moved over the hop and its product with the side reading's
    likelihood, P(lane at the target, reading | source); both (n, n_lanes)."""
    moved = lane_transition(model, source_lane_prob, dx_m)
    lanes = np.arange(moved.shape[1])[None, :]
    p_far = far_line_probability(model, source_log_strength)
    p_far = p_far[:, None] if p_far.ndim else p_far
    reading = side_probability(
        model, lanes, np.asarray(line)[:, None], np.asarray(side)[:, None], p_far
    )
    return moved, moved * reading


def lane_loglik(
    model: LinkModel,
    source_lane_prob: np.ndarray,
    line: np.ndarray,
    side: np.ndarray,
    dx_m: np.ndarray,
    source_log_strength: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Lane term of a link and the lane it puts the vehicle in at the target.

    Parameters
    ----------
    source_lane_prob : array (n, n_lanes)
        Probability of each lane at the source (one-hot for a known track lane; from the
        side reading for a bare detection, see :func:`detection_lane_prob`).
    line, side : arrays (n,)
        The target detection's lane line and side reading.
    dx_m : array (n,)
        Hop length, metres (drives the lane-change probability).
    source_log_strength : array (n,), optional
        The source vehicle's log strength on its own lines (log nT), for
        :func:`far_line_probability`; the reference vehicle's when omitted.

    Returns
    -------
    loglik : array (n,)
        ``max_lane log[P(lane | source) · P(side | lane, line) / P_false(side)]``.
    lane : array (n,) of int32
        The maximising lane at the target.
    """
    _, joint = _lane_joint(model, source_lane_prob, line, side, dx_m, source_log_strength)
    best = np.argmax(joint, axis=1)
    value = joint[np.arange(joint.shape[0]), best]
    with np.errstate(divide="ignore"):
        loglik = np.log(value) - np.log(false_side_probability(model, side))
    return loglik, best.astype(np.int32)


def lane_posterior(
    model: LinkModel,
    source_lane_prob: np.ndarray,
    line: np.ndarray,
    side: np.ndarray,
    dx_m: np.ndarray,
    source_log_strength: np.ndarray | None = None,
) -> np.ndarray:
    """Lane distribution (n, n_lanes) at the target once its detection is linked: the
    source's distribution moved over the hop (:func:`lane_transition`) times the side
    reading's likelihood, normalised (``source_log_strength`` as in :func:`lane_loglik`). A
    tracker that follows a vehicle keeps this."""
    moved, joint = _lane_joint(model, source_lane_prob, line, side, dx_m, source_log_strength)
    total = joint.sum(axis=1, keepdims=True)
    # A reading impossible in every lane (p_far_line = 0 and a far line) says nothing.
    return np.where(total > 0, joint / np.where(total > 0, total, 1.0), moved)


def detection_lane_prob(model: LinkModel, layout: Layout, line: np.ndarray, side: np.ndarray):
    """Lane distribution (n, n_lanes) implied by one detection's line and side reading.

    Proportional to ``P(side | lane, line)`` over the lanes, so an edge line's detection is
    sure of its lane and an inner line's is as sure as its side reading.
    """
    lanes = np.arange(layout.n_lanes)[None, :]
    p = side_probability(model, lanes, np.asarray(line)[:, None], np.asarray(side)[:, None])
    return p / p.sum(axis=1, keepdims=True)


def merged_shift(
    occupancy_s: np.ndarray, predicted_log_occupancy: np.ndarray, predicted_var=0.0
) -> np.ndarray:
    """How much later than a target's ``t_on`` (s) the vehicle arrived if the report is a
    merged event that it ended: the target's occupancy minus the vehicle's predicted one;
    NaN where that is not positive or nothing is predicted (infinite ``predicted_var``)."""
    occ = np.asarray(occupancy_s, dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):
        shift = occ - np.exp(np.asarray(predicted_log_occupancy, dtype=float))
    known = np.isfinite(predicted_var) & (shift > 0)
    return np.where(known, shift, np.nan)


def merged_occupancy_log_density(model: LinkModel, predicted_log_occupancy) -> np.ndarray:
    """log density (1/s) of a merged event's occupancy, taken at its most likely value: the
    peak of the any-vehicle log-normal around the vehicle's predicted occupancy. The fused
    reading of :func:`link_loglik` divides by it, so its weight is never overstated."""
    log_occ = np.asarray(predicted_log_occupancy, dtype=float)
    return -log_occ - 0.5 * (np.log(model.sigma_log_occupancy_any**2) + _LOG_2PI)


def satellite_log_density(model: LinkModel, log_null_density: np.ndarray) -> np.ndarray:
    """The part of :func:`null_log_density` (1/s, log) that satellite readings of other
    vehicles' detections make up, −inf where there are none."""
    excess = np.asarray(log_null_density, dtype=float) - model.log_false_density
    with np.errstate(divide="ignore"):
        return model.log_false_density + np.log(np.expm1(np.maximum(excess, 0.0)))


def with_fused(
    model: LinkModel, score: np.ndarray, fused: np.ndarray, log_null_density: np.ndarray
) -> np.ndarray:
    """Links' log-likelihood ratios against their targets' null densities (nats), their
    fused readings mixed in: ``score`` and ``fused`` are :func:`link_loglik`'s ``total``
    (with a null density of 0) and ``fused`` columns, ``log_null_density`` each link's
    target's :func:`null_log_density` (1/s, log)."""
    null = np.asarray(log_null_density, dtype=float)
    mixed = np.logaddexp(score, np.asarray(fused) + satellite_log_density(model, null))
    return mixed - null


def detect_loglik(model: LinkModel, n_missed: np.ndarray) -> np.ndarray:
    """log[(1 − p_l) · p_l^k]: the target detected after ``k`` missed sensors."""
    return np.log1p(-model.p_miss) + np.asarray(n_missed, dtype=float) * np.log(model.p_miss)


def link_loglik(
    model: LinkModel,
    *,
    dt_s,
    mean_s,
    var_s2,
    source_lane_prob,
    line,
    side,
    dx_m,
    n_missed,
    occupancy_s,
    predicted_log_occupancy,
    log_strength,
    predicted_log_strength,
    same_line,
    occupancy_var=0.0,
    strength_var=0.0,
    speed_mps=None,
    log_null_density=None,
    n_timing=2,
    source_log_strength=None,
    split_occupancy_s=None,
    split_log_weight=None,
    alternative=None,
) -> pd.DataFrame:
    """Full link score, term by term, for ``n`` candidate links (all arguments length ``n``).

    Returns a frame with columns ``time``, ``lane``, ``occupancy``, ``strength``, ``detect``,
    ``merged``, ``fused``, ``total`` (log-likelihood ratios, nats) and ``target_lane`` (int).
    ``merged`` is what reading the target as a merged event adds to ``time + occupancy``
    (see the module docstring; ``log(1 − p_merged)`` where it cannot be one). ``fused`` is
    the log density of the link read as this vehicle's end of an event that a satellite
    reading of another vehicle began, per unit density of that reading (the null density's
    satellite part, :func:`satellite_log_density`, completes it; −inf where the target
    cannot be a merged event). ``total`` includes
    ``−log`` of the target's density under the alternative: ``log_null_density`` where
    given (see :func:`null_log_density`), else ``log λ_f``; the trackers use
    ``cost = −total``. ``n_timing`` is passed to :func:`time_loglik` (2 for a detection
    source, 1 for a Kalman-state source); ``source_log_strength`` (the source vehicle's log
    strength on its own lines, log nT) to :func:`lane_loglik`; ``speed_mps`` (the vehicle's
    speed) to :func:`occupancy_loglik`; without it, or below ``merged_min_speed_mps``, the
    target is not read as a merged event. ``split_occupancy_s`` and ``split_log_weight``
    (the target's occupancy as a split event's first part and the log probability of that
    reading, :func:`flowtrack.satellites.split_occupancy`) mix that reading into the
    occupancy term where finite. ``alternative`` (mean s, variance s², log weight ``log w``;
    −inf where none) is a second travel prediction: there the time term is the mixture
    ``(1 − w) · time(mean_s, var_s2) + w · time(alternative)``; the merged reading keeps the
    first prediction (the trackers' alternatives are for followers, slower than
    ``follow_speed_mps``, which ``LinkModel`` keeps no higher than ``merged_min_speed_mps``).
    """
    time = time_loglik(model, dt_s, mean_s, var_s2, n_timing, dx_m)
    if alternative is not None:
        time = _mixed_time(model, time, dt_s, alternative, n_timing, dx_m)
    lane, target_lane = lane_loglik(model, source_lane_prob, line, side, dx_m, source_log_strength)
    occ = occupancy_loglik(model, occupancy_s, predicted_log_occupancy, occupancy_var, speed_mps)
    if split_occupancy_s is not None:
        split = np.isfinite(split_occupancy_s) & np.isfinite(split_log_weight)
        if split.any():
            args = list(np.broadcast_arrays(predicted_log_occupancy, occupancy_var))
            if speed_mps is not None:
                args.append(np.broadcast_to(speed_mps, np.shape(split)))
            joined = occupancy_loglik(
                model, np.asarray(split_occupancy_s)[split], *(a[split] for a in args)
            )
            weight = np.asarray(split_log_weight)[split]
            occ = occ.copy()
            occ[split] = np.logaddexp(np.log(-np.expm1(weight)) + occ[split], weight + joined)
    strength = strength_loglik(model, log_strength, predicted_log_strength, same_line, strength_var)
    detect = detect_loglik(model, n_missed)
    merged = np.full(np.shape(time), np.log1p(-model.p_merged))
    fused = np.full(np.shape(time), -np.inf)
    shift = merged_shift(occupancy_s, predicted_log_occupancy, occupancy_var)
    steady = (
        np.zeros(np.shape(time), dtype=bool)
        if speed_mps is None
        else np.asarray(speed_mps, dtype=float) >= model.merged_min_speed_mps
    )
    at = np.isfinite(shift) & steady & (model.p_merged > 0)
    if at.any():
        dt, mean, var, dx, log_occ = np.broadcast_arrays(
            dt_s, mean_s, var_s2, dx_m, predicted_log_occupancy
        )
        late = time_loglik(model, dt[at] + shift[at], mean[at], var[at], n_timing, dx[at])
        first = time[at] + occ[at]
        merged[at] = np.logaddexp(merged[at] + first, np.log(model.p_merged) + late) - first
        fused[at] = late - merged_occupancy_log_density(model, log_occ[at])
    null = model.log_false_density if log_null_density is None else log_null_density
    common = lane + strength + detect
    total = time + occ + merged + common - null
    fused = fused + common
    return pd.DataFrame(
        {
            "time": time,
            "lane": lane,
            "occupancy": occ,
            "strength": strength,
            "detect": detect,
            "merged": merged,
            "fused": fused,
            "total": total,
            "target_lane": target_lane,
        }
    )


def split_loglik(
    model: LinkModel, gap_s: np.ndarray, d_log_strength: np.ndarray, same_side: np.ndarray
) -> np.ndarray:
    """Score (nats) of a detection as the second part of a split event of the vehicle that
    made the previous detection at the same sensor, against it being false.

    ``gap_s`` is its ``t_on`` minus the first part's ``t_off`` (exponential with mean
    ``split_gap_s``, negative values taken as 0 within timing noise); the strength is the
    same vehicle's on the same line; the side reading should agree.
    """
    gap = np.maximum(np.asarray(gap_s, dtype=float), 0.0)
    rate = 1.0 / model.split_gap_s
    timing = np.log(model.p_split) + np.log(rate) - rate * gap
    strength = strength_loglik(model, d_log_strength, 0.0, True)
    side = np.where(same_side, np.log1p(-model.p_side_error), np.log(model.p_side_error))
    return timing + strength + side - np.log(0.5) - model.log_false_density


def far_loglik(
    model: LinkModel,
    time: np.ndarray,
    lane: np.ndarray,
    line: np.ndarray,
    side: np.ndarray,
    d_log_strength: np.ndarray,
    host_log_strength: np.ndarray | None = None,
) -> np.ndarray:
    """Score (nats) of a detection on a line not bounding the vehicle's lane (a heavy
    vehicle seen from the next lane), against it being false.

    ``time`` is :func:`time_loglik` of its entry time against the vehicle's predicted
    passage; the side reading must face the vehicle's ``lane`` (:func:`side_probability`
    with :func:`far_line_probability` of the vehicle's own-line ``host_log_strength``);
    ``d_log_strength`` is its log strength minus that, around ``far_strength_log_ratio``.
    """
    p_far = far_line_probability(model, host_log_strength)
    reading = side_probability(model, lane, line, side, p_far) / false_side_probability(model, side)
    strength = _gaussian_ratio(
        np.asarray(d_log_strength, dtype=float),
        model.far_strength_log_ratio,
        model.sigma_far_strength**2,
        max(model.sigma_log_strength_any**2, model.sigma_far_strength**2),
    )
    return time + np.log(reading) + strength - model.log_false_density


def stronger_member_log_odds(
    model: LinkModel,
    log_strength: np.ndarray,
    own_mean: np.ndarray,
    own_sd: np.ndarray,
    far_mean: np.ndarray,
    own_side: np.ndarray,
    far_side: np.ndarray,
) -> np.ndarray:
    """Log odds (nats) that a far-line reading of a heavy vehicle B holds, as its stronger
    member, the own reading of a vehicle A of a lane that the line bounds.

    Overlapping events at one sensor are reported as one, with the stronger member's
    strength and side. With A's reading merged into the report (``1 − p_miss``) its
    ``log_strength`` (log nT) is the larger of A's, predicted at ``own_mean`` ± ``own_sd``,
    and B's far one, ``far_mean`` ± ``sigma_far_strength``; with A missed (``p_miss``) it is
    B's alone. ``own_side`` and ``far_side`` are the log probabilities of the report's side
    reading with A or B dominant (:func:`side_probability`). Positive: the report is A's.
    """
    s = np.asarray(log_strength, dtype=float)
    own_sd = np.asarray(own_sd, dtype=float)
    far_sd = model.sigma_far_strength
    z_own = (s - np.asarray(own_mean, dtype=float)) / own_sd
    z_far = (s - np.asarray(far_mean, dtype=float)) / far_sd
    own_pdf = _log_normal_pdf(z_own**2, own_sd**2)
    far_pdf = _log_normal_pdf(z_far**2, far_sd**2)
    merged = np.log1p(-model.p_miss)
    own_wins = merged + own_side + own_pdf + log_ndtr(z_far)
    far_wins = merged + far_side + far_pdf + log_ndtr(z_own)
    own_missed = np.log(model.p_miss) + far_side + far_pdf
    return own_wins - np.logaddexp(far_wins, own_missed)


def null_log_density(
    model: LinkModel, n_detections: int, satellite: np.ndarray, satellite_score: np.ndarray
) -> np.ndarray:
    """log density of each detection (1/s) when it starts no link of its own: false, or a
    satellite of another vehicle's detection (a split part, a far-line reading).

    ``satellite`` / ``satellite_score`` are candidate pairs' satellites and their scores
    against false (:func:`split_loglik`, :func:`far_loglik`):
    ``log λ_f + log(1 + Σ exp(score))``. A far-line reading beside a truck is then no cheap
    start for a "ghost" track in the next lane, nor a split part for a second one.
    """
    extra = np.zeros(n_detections)
    np.add.at(
        extra, np.asarray(satellite, dtype=np.int64), np.exp(np.minimum(satellite_score, 50.0))
    )
    return model.log_false_density + np.log1p(extra)


def entry_loglik(
    model: LinkModel, n_missed_before: np.ndarray, at_edge: np.ndarray, log_null_density=None
) -> np.ndarray:
    """Score of a detection that starts a track (nats).

    A vehicle appears at the lane's flow rate; where the track starts at the road's start or
    the window's start (``at_edge``) after ``n_missed_before`` undetected sensors, that costs
    the misses; anywhere else the track is a break, at probability ``p_break``. Against the
    detection's density as false (``log λ_f``) or ``log_null_density`` where given.
    """
    null = model.log_false_density if log_null_density is None else log_null_density
    rate = np.log(model.flow_veh_per_h_lane / 3600.0) - null
    edge = np.where(np.asarray(at_edge), 0.0, np.log(model.p_break))
    return rate + detect_loglik(model, n_missed_before) + edge


def exit_loglik(model: LinkModel, n_missed_after: np.ndarray, at_edge: np.ndarray) -> np.ndarray:
    """Score of a track's last detection leading out of the road (nats): the sensors still
    ahead of it went undetected, and a track that ends away from the road's end and the
    window's end is a break."""
    edge = np.where(np.asarray(at_edge), 0.0, np.log(model.p_break))
    return np.asarray(n_missed_after, dtype=float) * np.log(model.p_miss) + edge


# --------------------------------------------------------------------------- fitting


def _robust_std(values: np.ndarray, min_count: int = 10) -> float:
    """Interquartile range / 1.349: a standard deviation that a few outliers do not move."""
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if values.size < min_count:
        return float("nan")
    q25, q75 = np.percentile(values, [25, 75])
    return float((q75 - q25) / 1.349)


def _track_codes(track) -> np.ndarray:
    """Integer code per detection, −1 for a detection in no track."""
    labels = pd.Series(np.asarray(track, dtype=object)).astype("string")
    labels = labels.mask(labels.isin(["", "-1", "nan", "<NA>"]))
    return pd.factorize(labels, use_na_sentinel=True)[0]


def _track_lane(t: pd.DataFrame, n_lines: int) -> np.ndarray:
    """Each row's track lane: the mode of its edge-line detections' lanes, else of all."""
    line = t["line"].to_numpy()
    edge = (line == 0) | (line == n_lines - 1)
    pick = pd.DataFrame(
        {"track": t["track"].to_numpy(), "lane": t["lane"].to_numpy(), "edge": edge}
    )
    pick = pick.sort_values(["track", "edge"], ascending=[True, False], kind="stable")
    # Mode over the edge-line detections where a track has any, else over all of them.
    best_edge = pick.groupby("track")["edge"].transform("max")
    pick = pick[pick["edge"] == best_edge]
    mode = pick.groupby(["track", "lane"]).size().reset_index(name="n")
    mode = mode.sort_values(["track", "n", "lane"], ascending=[True, False, True])
    mode = mode.drop_duplicates("track").set_index("track")["lane"]
    return mode.reindex(t["track"].to_numpy()).to_numpy()


def _lane_changes(track: np.ndarray, lane: np.ndarray, n_lanes: int, window: int = 9):
    """Lane changes of each track (a Series by track) along its ordered lane readings.

    The readings are smoothed by a centred majority over ``window`` of them, and a lane held
    for fewer than ``window // 2`` smoothed readings is taken as noise, so that a heavy
    vehicle's frequent far-lane sightings do not count as changes.
    """
    if track.size == 0 or n_lanes < 2:
        return pd.Series(0, index=pd.unique(track))
    votes = np.stack(
        [
            pd.Series((lane == k).astype(float))
            .groupby(track)
            .rolling(window, center=True, min_periods=1)
            .sum()
            .to_numpy()
            for k in range(n_lanes)
        ],
        axis=1,
    )
    smooth = pd.Series(votes.argmax(axis=1).astype(float))
    new_run = np.r_[
        True, (track[1:] != track[:-1]) | (smooth.to_numpy()[1:] != smooth.to_numpy()[:-1])
    ]
    run = np.cumsum(new_run)
    length = pd.Series(run).map(pd.Series(run).value_counts())
    held = smooth.where(length.to_numpy() >= window // 2)
    held = held.groupby(track).ffill().groupby(track).bfill().to_numpy()
    change = np.r_[False, (track[1:] == track[:-1]) & (held[1:] != held[:-1])]
    return pd.Series(change.astype(int)).groupby(track).sum()


def _fit_far_line(t: pd.DataFrame, lane, near_strength: pd.Series, layout: Layout, base):
    """``p_far_line``, ``far_line_strength_slope`` and ``reference_log_strength`` by maximum
    likelihood: each track passes the sensors of the lines one lane beyond its own between
    its first and last detection and is seen by some; the chance is logistic in its median
    log strength on its own lines."""
    from scipy.optimize import minimize

    tracks_ = t.assign(track_lane=lane).groupby("track")
    span = tracks_.agg(x0=("x_m", "min"), x1=("x_m", "max"), lane=("track_lane", "first"))
    span["strength"] = near_strength.reindex(span.index)
    line = t["line"].to_numpy()
    far = (line == lane - 1) | (line == lane + 2)
    span["seen"] = t[far].groupby("track")["sensor"].nunique().reindex(span.index).fillna(0)
    passed = np.zeros(len(span))
    for k in range(layout.n_lanes):
        rows = span["lane"].to_numpy() == k
        for j in (k - 1, k + 2):
            if 0 <= j < layout.n_lines:
                xs = np.sort(layout.x_m[layout.line == j])
                lo = np.searchsorted(xs, span["x0"].to_numpy()[rows] - 0.25, side="left")
                hi = np.searchsorted(xs, span["x1"].to_numpy()[rows] + 0.25, side="right")
                passed[rows] += hi - lo
    ok = (passed > 0) & span["strength"].notna().to_numpy()
    if ok.sum() < 20:
        return {}
    seen = np.minimum(span["seen"].to_numpy()[ok], passed[ok])
    n, x = passed[ok], span["strength"].to_numpy()[ok]
    reference = float(np.median(x))
    if seen.sum() < 5:
        return {"reference_log_strength": reference, "p_far_line": max(seen.sum() / n.sum(), 1e-4)}

    def nll(theta):
        z = theta[0] + theta[1] * (x - reference)
        return float(np.sum(n * np.logaddexp(0.0, z) - seen * z))

    start = np.log(seen.sum() / (n.sum() - seen.sum()))
    fit = minimize(nll, [start, base.far_line_strength_slope], bounds=[(-12, 5), (0, 15)])
    return {
        "reference_log_strength": reference,
        "p_far_line": float(1.0 / (1.0 + np.exp(-fit.x[0]))),
        "far_line_strength_slope": float(fit.x[1]),
    }


def fit_link_model(
    features: pd.DataFrame,
    layout: Layout,
    track,
    base: LinkModel | None = None,
) -> LinkModel:
    """Estimate the link model's parameters from detections grouped into tracks.

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections.
    layout : Layout
        The sensor geometry.
    track : array, same length as ``features``
        Track (or truth vehicle) of each detection; empty, −1 or NaN for a detection judged
        false. Fitting on truth gives the generating process's parameters; fitting on a
        tracker's result gives a self-consistent model for a second pass.
    base : LinkModel, optional
        Values kept where the data cannot tell (too few samples); ``LinkModel()`` if omitted.

    Returns
    -------
    LinkModel

    Notes
    -----
    Spreads are robust (interquartile range / 1.349) so that a few wrong links in a
    tracker's result do not inflate them. A track's lane is the mode of its edge-line
    detections' lanes, so the side-error rate (inner-line detections disagreeing with it)
    also absorbs the readings taken during lane changes. ``p_miss`` compares each track's
    sensors with those bounding its lane between its first and last detection, and the
    far-line sightings (:func:`far_line_probability`, a logistic fit) compare its detections
    on the lines one lane further with the sensors of those lines it passed; both use only
    the tracks that keep one lane (no change after a centred majority over five edge-line
    readings), so that lane changes count as neither.
    """
    base = base or LinkModel()
    codes = _track_codes(track)
    f = features.assign(track=codes)
    params: dict[str, float] = {}
    duration_h = (f["t_on"].max() - f["t_on"].min()) / 3600.0 if len(f) > 1 else 0.0
    t = f[codes >= 0].sort_values(["track", "x_m", "line", "t_on"], kind="stable")
    if t.empty or duration_h <= 0:
        return base
    params["false_per_sensor_h"] = max((codes < 0).sum() / (layout.n_sensors * duration_h), 0.01)
    params["flow_veh_per_h_lane"] = max(t["track"].nunique() / duration_h / layout.n_lanes, 1.0)

    track_ids = t["track"].to_numpy()
    same = track_ids[1:] == track_ids[:-1]
    a, b = t.iloc[:-1][same], t.iloc[1:][same]
    dx = b["x_m"].to_numpy() - a["x_m"].to_numpy()
    dt = b["t_on"].to_numpy() - a["t_on"].to_numpy()
    same_line = a["line"].to_numpy() == b["line"].to_numpy()
    colocated = (np.abs(dx) < 0.5) & ~same_line
    params["sigma_time_s"] = max(_robust_std(dt[colocated]) / np.sqrt(2.0), 1e-3)

    hop = (dx > 1.0) & (dt > 0)
    speed = np.divide(dx, dt, out=np.full(dx.shape, np.nan), where=hop)
    occ_a, occ_b = a["occupancy_s"].to_numpy(), b["occupancy_s"].to_numpy()
    length = speed * 0.5 * (occ_a + occ_b)
    if np.isfinite(length).sum() >= 10:
        params["effective_length_m"] = float(np.nanmedian(length))
    steady = hop & (np.minimum(occ_a, occ_b) > 10 * base.sigma_time_s)
    params["sigma_log_occupancy"] = max(
        _robust_std(np.log(occ_b / occ_a)[steady]) / np.sqrt(2), 0.01
    )
    params["sigma_log_occupancy_any"] = max(_robust_std(np.log(length)), 0.05)
    d_str = b["log_strength"].to_numpy() - a["log_strength"].to_numpy()
    params["sigma_log_strength_same"] = max(_robust_std(d_str[same_line]) / np.sqrt(2), 0.01)
    params["sigma_log_strength_other"] = max(_robust_std(d_str[~same_line]) / np.sqrt(2), 0.01)
    params["sigma_log_strength_any"] = _robust_std(f["log_strength"].to_numpy())

    length_m = params.get("effective_length_m", base.effective_length_m)
    from flowtrack.features import local_speed

    prior = local_speed(f, v_min_mps=base.v_min_mps, v_max_mps=base.v_max_mps)
    prior = prior[f.index.get_indexer(a.index)] * length_m / base.effective_length_m
    params["speed_cv"] = max(_robust_std(np.log(speed / prior)[hop & same_line]), 0.02)

    lane = _track_lane(t, layout.n_lines)
    line, side = t["line"].to_numpy(), t["side"].to_numpy()
    inner = (line > 0) & (line < layout.n_lines - 1)
    bounding = line_bounds_lane(line, lane)
    if inner.sum() >= 20:
        expected = np.where(line <= lane, 1, -1)
        params["p_side_unknown"] = max(float(np.mean(side[inner] == 0)), 1e-3)
        params["p_side_error"] = max(
            float(np.mean(side[inner & bounding] == -expected[inner & bounding])), 1e-3
        )
    edge = ~inner
    changes = _lane_changes(track_ids[edge], t["lane"].to_numpy()[edge], layout.n_lanes)
    extent_km = t.groupby("track")["x_m"].agg(lambda s: s.max() - s.min()).sum() / 1000.0
    if extent_km > 1.0:
        params["lane_changes_per_km"] = max(float(changes.sum()) / extent_km, 0.01)
    # Misses and far-lane sightings are counted on the tracks that keep one lane.
    keeps_lane = ~pd.Series(track_ids).map(changes).fillna(0).gt(0).to_numpy()
    near = bounding & keeps_lane
    near_strength = pd.Series(t["log_strength"].to_numpy()[near]).groupby(track_ids[near]).median()
    params.update(_fit_far_line(t[keeps_lane], lane[keeps_lane], near_strength, layout, base))

    span = (
        t[keeps_lane]
        .assign(track_lane=lane[keeps_lane])
        .groupby("track")
        .agg(
            x0=("x_m", "min"),
            x1=("x_m", "max"),
            lane=("track_lane", "first"),
        )
    )
    span["seen"] = t[near].groupby("track")["sensor"].nunique().reindex(span.index).fillna(0)
    expected_n = np.zeros(len(span))
    for k in range(layout.n_lanes):
        xs = np.sort(layout.x_m[layout.lane_sensors(k)])
        rows = span["lane"].to_numpy() == k
        lo = np.searchsorted(xs, span["x0"].to_numpy()[rows] - 0.25, side="left")
        hi = np.searchsorted(xs, span["x1"].to_numpy()[rows] + 0.25, side="right")
        expected_n[rows] = hi - lo
    ok = expected_n >= 4
    if ok.sum() >= 5:
        seen = np.minimum(span["seen"].to_numpy()[ok], expected_n[ok])
        params["p_miss"] = float(np.clip(1.0 - seen.sum() / expected_n[ok].sum(), 1e-3, 0.5))
    return replace(base, **{k: float(v) for k, v in params.items() if np.isfinite(v)})
