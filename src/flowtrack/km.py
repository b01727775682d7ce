r"""The paper's baseline: one-hop Kuhn–Munkres association with a CV or CA Kalman filter.

:class:`KMTracker` is ``G_Association`` (Ren, Tu & Geng, Algorithm 1) done as well as its
one-hop structure allows, so that the global optimiser is measured against a fair baseline.
It scores every link with the shared :func:`flowtrack.costs.link_loglik`, exactly as the
global optimiser does; the two differ in how they optimise and in their break prior
(:data:`KM_P_BREAK`).

The algorithm
-------------
1. **Pre-process.** Detections are turned into :func:`flowtrack.features.detection_features`;
   a detection is dropped as obviously false when no sensor near it (the co-located sensor of
   the other lane line, and the two nearest sensors up- and downstream on its own line and
   the adjacent ones) has a detection inside the window in which a vehicle at the local
   traffic speed (:func:`flowtrack.features.local_speed`, taken within a factor
   :data:`ISOLATION_SPEED_FACTOR` either way) would have reached it. A real vehicle is seen
   by several of those sensors; a random false event usually by none.
2. **Sensors in road order**, sorted by ``(x, line)``, so that a vehicle meets the sensors
   of its lane in the order it passes them, co-located (two lines abreast) or staggered alike;
   the second line of a cross-section is a hop of 0 m a few milliseconds long.
3. **At each sensor**, every live vehicle's latest Kalman state predicts its arrival time
   there (:func:`flowtrack.kalman.predict_arrival`, speed floored at ``v_min``). Candidate
   detections are those whose ``t_on`` lies within ``gate_sigmas`` standard deviations of the
   prediction (the time term's Gaussian widened by its clock-outlier part) and within the
   feasible travel times (:func:`flowtrack.costs.travel_time_bounds`); they are found with
   :func:`numpy.searchsorted` on the sensor's sorted times, never by forming all pairs. Each
   candidate link is scored by :func:`flowtrack.costs.link_loglik` from the vehicle's state
   (``n_timing=1``: its own timing noise is already in its covariance): arrival time, lane
   distribution (moved by the lane-change rate, read against the detection's line and
   ``side``, far lines seeing the vehicle as often as its strength says), occupancy predicted
   from the vehicle's magnetic length and arrival speed (the speed's variance added), and
   strength against the vehicle's running mean on the same line role.
4. **Options and matching.** A vehicle may miss the sensor: weight ``log p_l`` when the
   sensor's line bounds its lane (the paper's :math:`a_{b'_{ik} b'_j} = p_l`), 0 when it does
   not. A detection may start a new vehicle: weight the best of
   :func:`flowtrack.costs.entry_loglik` (at the road's start after the lane's upstream
   sensors were missed, on the road between the previous cross-section and this one when the
   recording started, or as a break mid-road) and 0 (a false detection). A link is worth
   taking when its score beats both of its ends' alternatives; the maximum-weight matching
   over those gains is solved exactly per connected component: a component with one vehicle
   or one detection takes its best link, a larger one
   :func:`scipy.optimize.linear_sum_assignment` on its own dense block. A second matching,
   between the vehicles the sensor should have seen and the detections left over, opens the
   gate to the time term's stop / restart part (a vehicle that queued between two sensors);
   it is small, so the wide gate costs little.
5. **Split events.** An unmatched detection right before or after a matched one at the same
   sensor, on the same side, within ``split_gap_m`` metres of travel at the vehicle's speed,
   joins it when the two together fit the vehicle's occupancy better than the matched one
   alone (a long vehicle the sensor lost for a moment). Unmatched detections that look like
   two parts of one event start one vehicle.
6. **Update.** Matched vehicles get a Kalman predict + update with the event's start
   (position measurement at the sensor, variance :func:`flowtrack.kalman.measurement_variance`
   plus the posterior-weighted variance of a clock outlier, so that a merged event starting
   with the vehicle ahead barely moves the state); their lane distribution becomes the
   posterior :func:`flowtrack.costs.lane_posterior`, their signature a running mean.
   Unmatched detections start vehicles (speed from the local traffic speed). A vehicle ends
   when its leaky miss count (+1 per missed sensor of its lane, −``miss_recovery`` per
   detection) exceeds ``max_misses``, or when it could only reach the sensor after the end of
   the recording; a vehicle past the last sensor of its lane simply has nothing left.
7. **Result.** Vehicles with fewer than ``min_detections`` detections are declared false;
   :func:`flowtrack.tracks.build_result` numbers, smooths and writes the tracks.

Notes
-----
Because each sensor is solved on its own, a wrong link is never revisited; in stop-and-go
traffic a vehicle whose arrival is far from its prediction can take the detection of the one
behind it, or be lost and restarted. That is the one-hop method's limit, which the global
optimiser removes. Nothing loops over pairs: the loop is over sensors, the work per sensor is
vectorised over vehicles (the batched Kalman filter) and candidate links.
"""

from __future__ import annotations

import inspect
import time
from dataclasses import replace
from typing import NamedTuple

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from flowtrack import calibration, costs, kalman, tracks
from flowtrack.costs import LinkModel
from flowtrack.features import MIN_OCCUPANCY_S, detection_features, local_speed
from flowtrack.layout import Layout

PAPER_QA_M2S4 = (0.5 * kalman.A_MAX_MPS2) ** 2
"""The paper's process noise ``Q_a = (0.5 a_max)²`` (m²/s⁴), the lower end of its range."""

REFERENCE_PERIOD_S = 15.0 / (50.0 / 3.6)
"""Time between sensors (s) at which ``Q_a`` is converted to a continuous intensity: 15 m at
50 km/h, the Fig. 5(b) setting."""

ISOLATION_SPEED_FACTOR = 3.0
"""How far (×, ÷) a vehicle's speed may be from the local traffic speed when deciding whether
a detection has neighbours (pre-processing)."""

SPLIT_GAP_M = 2.0
"""Longest stretch of vehicle (m) passing between two events of one sensor for them to be the
two parts of one split event: the field of a long vehicle falls back below threshold over
about a metre of its body (a GUESS; ../shared/docs/sensing.md: 5–15 % of trucks split), and
quantisation adds up to one sampling period (66 ms, 1.6 m at 25 m/s)."""

SPLIT_MAX_DLOG_STRENGTH = 0.7
"""Largest difference of log strength between two parts of one split event of a new vehicle."""

KM_P_BREAK = 1e-2
"""The KM baseline's break prior (``LinkModel.p_break``): the best of 1e-4, 1e-3 and 1e-2 on
``bench_accuracy``'s cases (IDF1 ``stopgo`` 0.761, 0.769, 0.776; ``free`` 0.939 at 1e-3,
0.942 at 1e-2; ``dense`` 0.941, 0.944; variants ``km-break-1e-4`` and ``km-break-1e-3``),
checked on seeds 4–7 (``stopgo`` 0.802 at 1e-3, 0.813 at 1e-2;
``bench_accuracy_heldout.json``) and on NGSIM I-80 (``bench_ngsim_breaks.json``). Each hop
is decided once: a cheap break lets the tracker restart a vehicle whose track went wrong;
the flow trackers, which revise every link, score best with dearer ones
(:class:`flowtrack.costs.LinkModel` ``p_break``)."""

DEFAULT_MODEL = LinkModel(p_break=KM_P_BREAK)
"""The link model's defaults with the KM baseline's :data:`KM_P_BREAK` (a frozen
dataclass, safe to share)."""

NO_PREDICTION = np.inf
"""Predicted variance meaning "nothing known": the signature term scores 0."""


def default_q(motion: str) -> float:
    """Default process-noise intensity: the paper's ``Q_a = (0.5 a_max)²`` converted with
    :func:`flowtrack.kalman.white_noise_intensity` at :data:`REFERENCE_PERIOD_S`.

    About 2.1 m²/s³ for CV and 1.8 m²/s⁵ for CA.
    """
    return float(kalman.white_noise_intensity(PAPER_QA_M2S4, REFERENCE_PERIOD_S, motion))


class KMTracker:
    """One-hop Kuhn–Munkres tracker with a Kalman filter (the paper's ``G_Association``).

    Parameters
    ----------
    model : LinkModel
        Link-likelihood parameters (shared with every tracker); default
        :data:`DEFAULT_MODEL`, whose break prior is the baseline's own (:data:`KM_P_BREAK`).
    motion : {"cv", "ca"}
        Kalman motion model: constant velocity (the paper's choice) or constant acceleration.
    q : float, optional
        Process-noise intensity, m²/s³ (CV) or m²/s⁵ (CA); default :func:`default_q`.
    max_misses : int
        A vehicle ends when its miss count exceeds this: +1 for each sensor of its lane it
        misses, −``miss_recovery`` for each detection (6: seven sensors in a row, three and a
        half cross-sections of a two-line lane).
    miss_recovery : float
        How much a detection takes off the miss count. Below 1 so that a ghost track living
        on one line of a lane (a heavy vehicle's far-lane sightings, one of two tracks that
        share a vehicle's detections) and missing every other sensor ends, while a real
        vehicle's occasional misses are forgotten.
    gate_sigmas : float
        Half-width of the arrival-time gates, in standard deviations (of the prediction
        with the clock-outlier spread; of the stop / restart part's log travel time).
    min_detections : int
        Vehicles with fewer detections are declared false.
    signature_memory : int
        Detections over which the magnetic length (occupancy × speed, m) and strength
        signature is averaged (a running mean over the first ones, then an exponential mean
        with weight ``1 / memory``).
    sigma_x_m : float
        Spread of the position at which a detection fires, metres (Kalman measurement noise
        with the model's timing noise, :func:`flowtrack.kalman.measurement_variance`).
    prefilter : bool
        Drop isolated detections before association (:func:`isolated_detections`).
    split_gap_m : float or None
        Longest gap (metres of travel) between the two parts of a split event; ``None``
        disables joining them.
    refit : int
        Self-training passes: after each pass the link model is re-estimated from the result
        with :func:`flowtrack.costs.fit_link_model` and the association run again.
    calibrate_clocks : bool
        Not in the paper (default False): after a first association, estimate every sensor's
        clock offset and strength gain from its tracks as the flow method does
        (:mod:`flowtrack.clocks`, :mod:`flowtrack.gains`), remove them from the detection
        times and log strengths and associate again; the result's times are corrected. For
        a comparison in which only the optimisation (and the break prior,
        :data:`KM_P_BREAK`) differs.

    Attributes
    ----------
    labels_ : ndarray of int64
        Vehicle of each input detection (input row order), −1 for one judged false.
    result_ : Result
        The contract's tables (:func:`flowtrack.tracks.build_result`).
    assignments_, tracks_, trajectories_ : DataFrame
        The same three tables.
    model_ : LinkModel
        The link model of the last pass (``model`` unless ``refit`` > 0).
    prefiltered_ : ndarray of bool
        Detections dropped by the pre-processing.
    clock_offsets_ : ndarray of float (n_sensors,)
        Estimated clock offset of each sensor, s (zeros unless ``calibrate_clocks``; the
        median over the sensor's detections where its offset moved).
    sensor_gains_ : ndarray of float (n_sensors,)
        Estimated log gain of each sensor's strengths (zeros unless ``calibrate_clocks``).
    timings_ : dict
        Seconds spent in ``features``, ``prefilter``, ``associate`` (all passes), ``result``,
        and ``total``; ``build`` (features + prefilter) and ``solve`` (associate) as every
        estimator reports them (:mod:`flowtrack.solve`).
    """

    def __init__(
        self,
        model: LinkModel = DEFAULT_MODEL,
        motion: str = "cv",
        q: float | None = None,
        max_misses: int = 6,
        miss_recovery: float = 0.5,
        gate_sigmas: float = 4.0,
        min_detections: int = 2,
        signature_memory: int = 8,
        sigma_x_m: float = kalman.SIGMA_X_M,
        prefilter: bool = True,
        split_gap_m: float | None = SPLIT_GAP_M,
        refit: int = 0,
        calibrate_clocks: bool = False,
    ):
        self.model = model
        self.motion = motion
        self.q = q
        self.max_misses = max_misses
        self.miss_recovery = miss_recovery
        self.gate_sigmas = gate_sigmas
        self.min_detections = min_detections
        self.signature_memory = signature_memory
        self.sigma_x_m = sigma_x_m
        self.prefilter = prefilter
        self.split_gap_m = split_gap_m
        self.refit = refit
        self.calibrate_clocks = calibrate_clocks

    def fit(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> KMTracker:
        """Track the vehicles behind ``detections``.

        Parameters
        ----------
        detections : DataFrame
            The contract's detections (``det_id, sensor_id, t_on, t_off`` s,
            ``strength_nT, side``), e.g. from :func:`flowtrack.io.read_detections`. May be empty.
        layout : Layout or DataFrame
            The sensor geometry, or the contract's sensors table.

        Returns
        -------
        KMTracker
            ``self``, with the attributes ending in ``_`` set.
        """
        if self.motion not in kalman.STATE_DIM:
            raise ValueError(
                f"motion must be one of {sorted(kalman.STATE_DIM)}, not {self.motion!r}"
            )
        geo = layout if isinstance(layout, Layout) else Layout.from_frame(layout)
        clock = time.perf_counter()
        start = clock
        timings = {}
        feats = detection_features(detections, geo, self.model.effective_length_m)
        timings["features"] = time.perf_counter() - clock

        timings["prefilter"] = timings["associate"] = 0.0
        labels, model, drop = self._associate(feats, geo, timings)
        self.clock_offsets_, self.sensor_gains_ = np.zeros(geo.n_sensors), np.zeros(geo.n_sensors)
        if self.calibrate_clocks:
            _, self.clock_offsets_, self.sensor_gains_, feats = calibration.calibrate(
                feats, labels, geo.n_sensors
            )
            labels, model, drop = self._associate(feats, geo, timings)

        clock = time.perf_counter()
        self.labels_ = labels
        self.model_ = model
        self.prefiltered_ = drop
        self.result_ = tracks.build_result(detections, feats, labels, geo.n_lanes)
        self.assignments_ = self.result_.assignments
        self.tracks_ = self.result_.tracks
        self.trajectories_ = self.result_.trajectories
        timings["result"] = time.perf_counter() - clock
        timings["total"] = time.perf_counter() - start
        timings["build"] = timings["features"] + timings["prefilter"]
        timings["solve"] = timings["associate"]
        self.timings_ = timings
        return self

    def _associate(self, feats, geo: Layout, timings: dict):
        """Pre-filter and associate (with the self-training passes); adds the seconds spent
        to ``timings``. Returns the labels, the last link model and the dropped mask."""
        clock = time.perf_counter()
        speed = local_speed(feats, v_min_mps=self.model.v_min_mps, v_max_mps=self.model.v_max_mps)
        drop = np.zeros(len(feats), dtype=bool)
        if self.prefilter:
            drop = isolated_detections(feats, geo, self.model, speed)
        timings["prefilter"] += time.perf_counter() - clock

        clock = time.perf_counter()
        model = self.model
        labels = _Association(self, feats, geo, model, speed, ~drop).run()
        for _ in range(self.refit):
            model = costs.fit_link_model(feats, geo, labels, base=model)
            labels = _Association(self, feats, geo, model, speed, ~drop).run()
        timings["associate"] += time.perf_counter() - clock
        return labels, model, drop

    def get_params(self) -> dict:
        """The constructor's parameters (scikit-learn convention)."""
        names = list(inspect.signature(type(self).__init__).parameters)[1:]
        return {name: getattr(self, name) for name in names}

    def set_params(self, **params) -> KMTracker:
        """Change constructor parameters; a ``LinkModel`` field name changes ``model``."""
        fields = {k: v for k, v in params.items() if k in LinkModel.__dataclass_fields__}
        if fields:
            self.model = replace(self.model, **fields)
        for name, value in params.items():
            if name in fields:
                continue
            if name not in self.get_params():
                raise ValueError(f"KMTracker has no parameter {name!r}")
            setattr(self, name, value)
        return self


# --------------------------------------------------------------------------- association


class _Association:
    """One pass of ``G_Association`` over the kept detections, sensor by sensor."""

    def __init__(self, tracker: KMTracker, feats, geo: Layout, model: LinkModel, speed, keep):
        self.p = tracker
        self.geo, self.model, self.speed = geo, model, speed
        self.q = default_q(tracker.motion) if tracker.q is None else float(tracker.q)
        self.motion = kalman.MOTION_MODELS[tracker.motion]
        self.memory = max(int(tracker.signature_memory), 1)
        self.sensor = feats["sensor"].to_numpy()
        self.t_on = feats["t_on"].to_numpy()
        self.t_off = feats["t_off"].to_numpy()
        self.side = feats["side"].to_numpy()
        self.log_str = feats["log_strength"].to_numpy()
        self.keep = keep
        self.labels = np.full(len(feats), -1, dtype=np.int64)
        self.fleet = _Fleet(kalman.STATE_DIM[tracker.motion], geo.n_lanes)
        if len(feats):
            self.t_end = float(self.t_on.max())
            self.entry = _entry_scores(feats, geo, model, speed, float(self.t_on.min()))

    def run(self) -> np.ndarray:
        """The vehicle of each detection, −1 for one judged false."""
        rows = np.flatnonzero(self.keep)
        if rows.size == 0:
            return self.labels
        rows = rows[np.lexsort((self.t_on[rows], self.sensor[rows]))]
        bounds = np.searchsorted(self.sensor[rows], np.arange(self.geo.n_sensors + 1))
        for s in np.lexsort((self.geo.line, self.geo.x_m)):
            self._sensor(int(s), rows[bounds[s] : bounds[s + 1]])
        labels = self.labels
        n_det = np.bincount(labels[labels >= 0], minlength=self.fleet.n)
        labels[(labels >= 0) & (n_det[np.maximum(labels, 0)] < self.p.min_detections)] = -1
        return labels

    def _sensor(self, s: int, det: np.ndarray) -> None:
        """Match the live vehicles to the detections ``det`` (sorted by time) of sensor ``s``,
        update the matched, count the misses, start vehicles for the rest."""
        fleet = self.fleet
        line, x_s = int(self.geo.line[s]), float(self.geo.x_m[s])
        owner = np.full(det.size, -1, dtype=np.int64)
        live = fleet.live()
        if live.size:
            links = self._links(live, det, line, x_s, broad=False)
            take = _max_weight_matching(links.vehicle, links.detection, links.gain)
            owner[links.detection[take]] = live[links.vehicle[take]]
            idle = np.ones(live.size, dtype=bool)
            idle[links.vehicle[take]] = False
            # Second stage: the vehicles this sensor should have seen and the detections
            # left over, with the gate opened to the broad (stop / restart) travel times.
            late = np.flatnonzero(idle & (links.p_bound > 0.5))
            left = np.flatnonzero(owner < 0)
            if late.size and left.size:
                more = self._links(live[late], det[left], line, x_s, broad=True)
                take = _max_weight_matching(more.vehicle, more.detection, more.gain)
                owner[left[more.detection[take]]] = live[late[more.vehicle[take]]]
                idle[late[more.vehicle[take]]] = False
            expected = idle & (links.p_bound > 0.5)
            fleet.misses[live[expected]] += 1
            gone = idle & ((fleet.misses[live] > self.p.max_misses) | (links.earliest > self.t_end))
            fleet.alive[live[gone]] = False
        first, last = self._attach_split_parts(det, owner)
        self.labels[det[owner >= 0]] = owner[owner >= 0]
        v = owner[first]
        if v.size:
            self._update(v, det[first], det[last], line, x_s)
        self._start(det[owner < 0], line, x_s)

    def _links(self, live, det, line: int, x_s: float, broad: bool) -> _Links:
        """Gated candidate links from vehicles ``live`` to detections ``det`` (sorted by time)
        of one sensor. The gate is the prediction ± ``gate_sigmas`` of the time term's
        Gaussian and clock-outlier parts, or with ``broad`` the log-normal stop / restart
        part's window (:func:`flowtrack.costs.broad_travel_window`) where a stop is possible."""
        fleet, model, p = self.fleet, self.model, self.p
        tau, var = kalman.predict_arrival(
            fleet.x[live],
            fleet.P[live],
            x_s - tracks.DETECTION_LEAD_M,
            self.q,
            r=p.sigma_x_m**2,
            v_min=max(model.v_min_mps, 1e-3),
        )
        t_arr = fleet.t[live] + tau
        # Gate on the broad (clock outlier) component of the time term, so that the gate
        # only saves work and never overrules the score.
        outlier_var = model.sigma_time_outlier_s**2 if model.p_time_outlier > 0 else 0.0
        sigma = np.sqrt(var + model.sigma_time_s**2 + outlier_var)
        dx = x_s - fleet.pos[live]
        lo_b, hi_b = costs.travel_time_bounds(model, dx)
        if broad:
            short, long = costs.broad_travel_window(model, tau, p.gate_sigmas)
            stop = costs.stop_possible(model, dx, tau) & (model.p_travel_broad > 0)
            lo = np.where(stop, fleet.t[live] + short, np.inf)
            hi = np.where(stop, fleet.t[live] + long, -np.inf)
        else:
            lo = t_arr - p.gate_sigmas * sigma
            hi = t_arr + p.gate_sigmas * sigma
        lo = np.maximum(lo, fleet.t[live] + lo_b)
        hi = np.minimum(hi, fleet.t[live] + hi_b)
        bound_lanes = [j for j in (line - 1, line) if 0 <= j < self.geo.n_lanes]
        p_bound = fleet.lane_prob[live][:, bound_lanes].sum(axis=1)
        miss = np.log(p_bound * model.p_miss + (1.0 - p_bound))

        td = self.t_on[det]
        first = np.searchsorted(td, lo, side="left")
        count = np.maximum(np.searchsorted(td, hi, side="right") - first, 0)
        pv = np.repeat(np.arange(live.size), count)
        pd_ = first[pv] + np.arange(pv.size) - np.repeat(np.cumsum(count) - count, count)
        gain = np.zeros(pv.size)
        if pv.size:
            v, d = live[pv], det[pd_]
            v_arr = self._speed(fleet.x[live], tau)
            same_line, pred_str, var_str = fleet.strength_prediction(
                v, line, model.sigma_log_strength_same, self.memory
            )
            score = costs.link_loglik(
                model,
                dt_s=self.t_on[d] - fleet.t[v],
                mean_s=tau[pv],
                var_s2=var[pv],
                source_lane_prob=fleet.lane_prob[v],
                line=np.full(v.size, line),
                side=self.side[d],
                dx_m=dx[pv],
                n_missed=np.zeros(v.size),
                occupancy_s=self._occupancy(d, d),
                predicted_log_occupancy=fleet.log_len[v] - np.log(v_arr[pv]),
                log_strength=self.log_str[d],
                predicted_log_strength=pred_str,
                same_line=same_line,
                occupancy_var=model.sigma_log_occupancy**2 / np.minimum(fleet.n_occ[v], self.memory)
                + fleet.P[v, 1, 1] / v_arr[pv] ** 2,
                strength_var=var_str,
                n_timing=1,
                source_log_strength=fleet.own_strength(v, model.reference_log_strength),
            )["total"].to_numpy()
            gain = score - miss[pv] - self.entry[d]
        return _Links(pv, pd_, gain, p_bound, lo)

    def _speed(self, x, dt) -> np.ndarray:
        """Speed (m/s) of states ``x`` after ``dt`` seconds, floored at ``v_min_mps``."""
        v = x[:, 1] + (x[:, 2] * dt if x.shape[1] == 3 else 0.0)
        return np.maximum(np.abs(v), self.model.v_min_mps)

    def _occupancy(self, first, last) -> np.ndarray:
        """Occupancy (s) of the events running from detections ``first`` to ``last``."""
        return np.maximum(self.t_off[last] - self.t_on[first], MIN_OCCUPANCY_S)

    def _attach_split_parts(self, det, owner):
        """Give a matched detection's unmatched neighbour at the same sensor to its vehicle
        when the two look like one split event; returns, per vehicle, the positions in ``det``
        of its event's first and last part.

        The two must report the same side, follow each other with a gap of at most
        ``split_gap_m`` metres at the vehicle's speed, and together match the vehicle's
        occupancy signature better than the matched part alone. ``owner`` is updated.
        """
        matched = np.flatnonzero(owner >= 0)
        first, last = matched.copy(), matched.copy()
        max_gap = self.p.split_gap_m
        if max_gap is None or det.size < 2 or matched.size == 0:
            return first, last
        a, b = np.arange(det.size - 1), np.arange(1, det.size)
        gap = self.t_on[det[b]] - self.t_off[det[a]]
        pair = (self.side[det[a]] == self.side[det[b]]) & (gap >= 0)
        where = np.full(det.size, -1, dtype=np.int64)
        where[matched] = np.arange(matched.size)
        # The matched part first (its successor unmatched), then the matched part second.
        for part, other in ((a, b), (b, a)):
            ok = pair & (where[part] >= 0) & (owner[other] < 0)
            part, other, g = part[ok], other[ok], gap[ok]
            v = owner[part]
            speed = self._speed(self.fleet.x[v], 0.0)
            lo, hi = np.minimum(part, other), np.maximum(part, other)
            whole = np.log(self._occupancy(det[lo], det[hi]))
            alone = np.log(self._occupancy(det[part], det[part]))
            sig = self.fleet.log_len[v] - np.log(speed)
            slot = where[part]
            ok = (
                (g * speed <= max_gap)
                & (np.abs(whole - sig) < np.abs(alone - sig))
                & (first[slot] == last[slot])  # one extra part per vehicle
            )
            owner[other[ok]] = v[ok]
            first[slot[ok]], last[slot[ok]] = lo[ok], hi[ok]
        return first, last

    def _update(self, v, first, last, line: int, x_s: float) -> None:
        """Kalman predict + update of vehicles ``v`` with their events at this sensor."""
        fleet, model = self.fleet, self.model
        dt = self.t_on[first] - fleet.t[v]
        xp, Pp = kalman.predict(fleet.x[v], fleet.P[v], *self.motion(dt, self.q))
        r = kalman.measurement_variance(xp[:, 1], model.sigma_time_s, self.p.sigma_x_m)
        z = np.full(v.size, x_s - tracks.DETECTION_LEAD_M)
        r = r + _outlier_variance(model, xp, Pp, z, r)
        fleet.x[v], fleet.P[v], _, _ = kalman.update(xp, Pp, z, r)
        fleet.lane_prob[v] = costs.lane_posterior(
            model,
            fleet.lane_prob[v],
            np.full(v.size, line),
            self.side[first],
            x_s - fleet.pos[v],
            fleet.own_strength(v, model.reference_log_strength),
        )
        strength = np.maximum(self.log_str[first], self.log_str[last])
        length = np.log(self._occupancy(first, last) * self._speed(fleet.x[v], 0.0))
        fleet.observe(
            v, self.t_on[first], x_s, line, length, strength, self.memory, self.p.miss_recovery
        )

    def _start(self, det, line: int, x_s: float) -> None:
        """New vehicles for the unmatched detections ``det`` (sorted by time); consecutive
        ones that look like the parts of one split event start one vehicle."""
        if det.size == 0:
            return
        model = self.model
        join = np.zeros(det.size, dtype=bool)
        if self.p.split_gap_m is not None and det.size > 1:
            a, b = det[:-1], det[1:]
            gap = self.t_on[b] - self.t_off[a]
            join[1:] = (
                (self.side[a] == self.side[b])
                & (gap >= 0)
                & (gap * self.speed[a] <= self.p.split_gap_m)
                & (np.abs(self.log_str[b] - self.log_str[a]) <= SPLIT_MAX_DLOG_STRENGTH)
            )
        group = np.cumsum(~join) - 1
        heads = np.flatnonzero(~join)
        tails = np.r_[heads[1:], det.size] - 1
        first, last = det[heads], det[tails]
        v0 = self.speed[first]
        r0 = kalman.measurement_variance(v0, model.sigma_time_s, self.p.sigma_x_m)
        x0, P0 = kalman.initial_state(
            self.p.motion,
            np.full(first.size, x_s - tracks.DETECTION_LEAD_M),
            v0,
            r0,
            (model.speed_cv * v0) ** 2 + 1.0,
        )
        lane_prob = costs.detection_lane_prob(
            model, self.geo, np.full(first.size, line), self.side[first]
        )
        v = self.fleet.add(x0, P0, lane_prob)
        strength = np.maximum.reduceat(self.log_str[det], heads)
        length = np.log(self._occupancy(first, last) * np.maximum(v0, model.v_min_mps))
        self.fleet.observe(
            v, self.t_on[first], x_s, line, length, strength, self.memory, self.p.miss_recovery
        )
        self.labels[det] = v[group]


class _Links(NamedTuple):
    """Gated candidate links at one sensor, and per live vehicle its miss quantities."""

    vehicle: np.ndarray
    """Position of each link's vehicle among the live ones."""
    detection: np.ndarray
    """Position of each link's detection among the sensor's."""
    gain: np.ndarray
    """Link score minus the vehicle's miss weight and the detection's new-vehicle weight."""
    p_bound: np.ndarray
    """Per live vehicle: probability that the sensor's line bounds its lane."""
    earliest: np.ndarray
    """Per live vehicle: earliest time it can reach the sensor, s."""


# --------------------------------------------------------------------------- vehicles


class _Fleet:
    """The vehicles' latest states, one row per vehicle, in arrays that grow by doubling."""

    def __init__(self, k: int, n_lanes: int, capacity: int = 1024):
        self.n = 0
        self._shapes = {
            "x": ((k,), float),
            "P": ((k, k), float),
            "t": ((), float),  # time of the latest detection, s
            "pos": ((), float),  # position of its sensor, m
            "lane_prob": ((n_lanes,), float),
            "log_len": ((), float),  # log magnetic length (occupancy × speed), m
            "n_occ": ((), np.int64),
            "log_str": ((2,), float),  # by role: 0 the lane's right line, 1 its left line
            "n_str": ((2,), np.int64),
            "misses": ((), float),  # leaky count of expected sensors missed
            "alive": ((), bool),
        }
        for name, (shape, dtype) in self._shapes.items():
            setattr(self, name, np.zeros((capacity, *shape), dtype=dtype))

    def live(self) -> np.ndarray:
        return np.flatnonzero(self.alive[: self.n])

    def add(self, x0, P0, lane_prob) -> np.ndarray:
        m = x0.shape[0]
        if self.n + m > self.x.shape[0]:
            grow = max(self.x.shape[0], m)
            for name, (shape, dtype) in self._shapes.items():
                old = getattr(self, name)
                setattr(self, name, np.concatenate([old, np.zeros((grow, *shape), dtype=dtype)]))
        v = np.arange(self.n, self.n + m)
        self.n += m
        self.x[v], self.P[v], self.lane_prob[v] = x0, P0, lane_prob
        self.alive[v] = True
        return v

    def _role(self, v, line: int) -> np.ndarray:
        """0 when ``line`` is the right line of the vehicle's likeliest lane, 1 the left, −1
        neither (a far-line detection)."""
        role = line - np.argmax(self.lane_prob[v], axis=1)
        return np.where((role == 0) | (role == 1), role, -1)

    def strength_prediction(self, v, line: int, sigma_same: float, memory: int):
        """Predicted log strength of vehicles ``v`` at a sensor on ``line`` and the variance
        of that prediction: the running mean on the same role when known (``same_line``),
        else on the other role, else none (infinite variance, the term scores 0)."""
        role = self._role(v, line)
        r = np.maximum(role, 0)
        same = (role >= 0) & (self.n_str[v, r] > 0)
        other = (role >= 0) & ~same & (self.n_str[v, 1 - r] > 0)
        pick = np.where(same, r, 1 - r)
        count = np.minimum(np.maximum(self.n_str[v, pick], 1), memory)
        var = np.where(same | other, sigma_same**2 / count, NO_PREDICTION)
        return same, self.log_str[v, pick], var

    def own_strength(self, v, default: float) -> np.ndarray:
        """Mean log strength of vehicles ``v`` on their lane's own lines (``default`` where
        none is known yet)."""
        n = self.n_str[v] > 0
        total = np.where(n, self.log_str[v], 0.0).sum(axis=1)
        count = n.sum(axis=1)
        return np.where(count > 0, total / np.maximum(count, 1), default)

    def observe(
        self, v, t, pos_m: float, line: int, log_len, log_str, memory: int, recovery: float
    ) -> None:
        """Record the signature and position of the detections just given to vehicles ``v``."""
        self.t[v] = t
        self.pos[v] = pos_m
        self.misses[v] = np.maximum(self.misses[v] - recovery, 0.0)
        self.n_occ[v] += 1
        w = 1.0 / np.minimum(self.n_occ[v], memory)
        self.log_len[v] += w * (log_len - self.log_len[v])
        role = self._role(v, line)
        ok = role >= 0
        v, role, log_str = v[ok], role[ok], log_str[ok]
        self.n_str[v, role] += 1
        w = 1.0 / np.minimum(self.n_str[v, role], memory)
        self.log_str[v, role] += w * (log_str - self.log_str[v, role])


# --------------------------------------------------------------------------- helpers


def _outlier_variance(model: LinkModel, x, P, z, r) -> np.ndarray:
    """Extra measurement variance (m²) for detections that look like timing outliers.

    The link model says a detection's time is, with probability ``p_time_outlier``, off by
    ``sigma_time_outlier_s``; the posterior probability of that given the innovation weighs
    the outlier's variance in position units, ``(v · σ_o)²``. An ordinary detection updates
    the state as usual; one 0.2 s early (a merged event that started with the vehicle ahead)
    barely moves it.
    """
    eps = model.p_time_outlier
    if eps <= 0:
        return np.zeros_like(r)
    wide = (np.maximum(np.abs(x[:, 1]), model.v_min_mps) * model.sigma_time_outlier_s) ** 2
    y2 = (z - x[:, 0]) ** 2
    S = P[:, 0, 0] + r
    core = np.log1p(-eps) + kalman.log_likelihood(np.sqrt(y2), S)
    broad = np.log(eps) + kalman.log_likelihood(np.sqrt(y2), S + wide)
    return wide / (1.0 + np.exp(core - broad))


def _entry_scores(feats, geo: Layout, model: LinkModel, speed, t_first: float) -> np.ndarray:
    """Value (nats, against "false") of each detection starting a new vehicle.

    The best of: entering at the start of its apparent lane after missing the lane's
    upstream sensors; having been on the road, between the previous cross-section of its lane
    and this one, when the recording started (it reached this sensor sooner than that gap
    takes at the local speed); a break mid-road (:func:`flowtrack.costs.entry_loglik`); and
    being false (0).
    """
    sensor = feats["sensor"].to_numpy()
    lane = feats["lane"].to_numpy()
    shape = (geo.n_sensors, max(geo.n_lanes, 1))
    upstream = np.zeros(shape, dtype=np.int64)
    gap_m = np.zeros(shape)
    for j in range(geo.n_lanes):
        seq = geo.lane_sensors(j)
        upstream[seq, j] = np.arange(seq.size)
        xs = np.sort(geo.x_m[seq])
        # The previous cross-section: the nearest sensor of the lane more than 1 m behind.
        behind = np.searchsorted(xs, geo.x_m[seq] - 1.0) - 1
        gap_m[seq, j] = np.where(behind >= 0, geo.x_m[seq] - xs[np.maximum(behind, 0)], 0.0)
    n = len(feats)
    edge = np.ones(n, dtype=bool)
    road = costs.entry_loglik(model, upstream[sensor, lane], edge)
    early = feats["t_on"].to_numpy() - t_first < gap_m[sensor, lane] / speed
    window = np.where(early, costs.entry_loglik(model, np.zeros(n), edge), -np.inf)
    mid = costs.entry_loglik(model, np.zeros(n), ~edge)
    return np.maximum.reduce([road, window, mid, np.zeros(n)])


def isolated_detections(
    feats: pd.DataFrame, geo: Layout, model: LinkModel, speed: np.ndarray
) -> np.ndarray:
    """Detections no neighbouring sensor confirms (the pre-processing's false detections).

    A detection at sensor ``s`` is confirmed when one of ``s``'s neighbours — on ``s``'s line
    and the adjacent lines, the two nearest sensors behind ``s``'s position and the three
    nearest at or ahead of it (so the co-located sensor of the other lane line is one) — has
    a detection within the time a vehicle at ``speed`` (m/s, the local traffic speed, allowed
    to be :data:`ISOLATION_SPEED_FACTOR` times faster or slower) needs to cover the distance,
    widened by four timing sigmas of both detections.

    Returns
    -------
    ndarray of bool
        True for the detections to drop.

    Notes
    -----
    The windows are wide on purpose (a real vehicle must never be dropped), so in traffic of
    more than a few hundred vehicles per hour a false event nearly always has some vehicle's
    detection nearby and is left to the association, which ends it as a one-detection
    vehicle (``min_detections``). The filter matters in sparse traffic.
    """
    n = len(feats)
    confirmed = np.zeros(n, dtype=bool)
    if n == 0:
        return confirmed
    sensor = feats["sensor"].to_numpy()
    t_on = feats["t_on"].to_numpy()
    order = np.lexsort((t_on, sensor))
    bounds = np.searchsorted(sensor[order], np.arange(geo.n_sensors + 1))
    slack = 4.0 * np.sqrt(2.0) * model.sigma_time_s
    f = ISOLATION_SPEED_FACTOR
    by_line = [np.flatnonzero(geo.line == j) for j in range(geo.n_lines)]
    by_line = [m[np.argsort(geo.x_m[m], kind="stable")] for m in by_line]
    for s in range(geo.n_sensors):
        det = order[bounds[s] : bounds[s + 1]]
        if det.size == 0:
            continue
        neighbours = []
        for j in range(max(geo.line[s] - 1, 0), min(geo.line[s] + 2, geo.n_lines)):
            members = by_line[j]
            i = np.searchsorted(geo.x_m[members], geo.x_m[s])
            near = members[max(i - 2, 0) : i + 3]
            neighbours.extend(int(m) for m in near if m != s)
        v = speed[det]
        for m in neighbours:
            times = t_on[order[bounds[m] : bounds[m + 1]]]
            if times.size == 0:
                continue
            dx = geo.x_m[m] - geo.x_m[s]
            a, b = dx / (f * v), dx * f / v
            lo = t_on[det] + np.minimum(a, b) - slack
            hi = t_on[det] + np.maximum(a, b) + slack
            hits = np.searchsorted(times, hi, side="right") - np.searchsorted(times, lo)
            confirmed[det] |= hits > 0
    return ~confirmed


def _max_weight_matching(rows: np.ndarray, cols: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Maximum-weight matching on the edges with positive gain; returns a mask of edges.

    The graph is split into connected components. A component with a single row or a single
    column takes its best edge; the others are solved exactly by
    :func:`scipy.optimize.linear_sum_assignment` on their dense block, where a missing edge
    weighs 0 (the same as leaving both ends unmatched).
    """
    take = np.zeros(gain.size, dtype=bool)
    edges = np.flatnonzero(gain > 0)
    if edges.size == 0:
        return take
    r_ids, r = np.unique(rows[edges], return_inverse=True)
    c_ids, c = np.unique(cols[edges], return_inverse=True)
    n_r = r_ids.size
    graph = coo_matrix(
        (np.ones(edges.size), (r, n_r + c)), shape=(n_r + c_ids.size, n_r + c_ids.size)
    )
    _, comp = connected_components(graph, directed=False)
    comp = comp[r]
    n_rows = np.bincount(comp[np.unique(r, return_index=True)[1]], minlength=comp.max() + 1)
    n_cols = np.bincount(comp[np.unique(c, return_index=True)[1]], minlength=comp.max() + 1)
    star = (n_rows[comp] == 1) | (n_cols[comp] == 1)
    # Best edge of each star component (ties: the lower row, then column).
    s = np.flatnonzero(star)
    s = s[np.lexsort((c[s], r[s], -gain[edges][s], comp[s]))]
    best = s[np.r_[True, comp[s][1:] != comp[s][:-1]]] if s.size else s
    take[edges[best]] = True
    rest = np.flatnonzero(~star)
    if rest.size:
        rest = rest[np.argsort(comp[rest], kind="stable")]
        splits = np.flatnonzero(np.diff(comp[rest])) + 1
        for group in np.split(rest, splits):
            ur, lr = np.unique(r[group], return_inverse=True)
            uc, lc = np.unique(c[group], return_inverse=True)
            block = np.zeros((ur.size, uc.size))
            block[lr, lc] = gain[edges][group]
            ir, ic = linear_sum_assignment(block, maximize=True)
            pick = np.full((ur.size, uc.size), -1, dtype=np.int64)
            pick[lr, lc] = group
            chosen = pick[ir, ic]
            take[edges[chosen[(chosen >= 0) & (block[ir, ic] > 0)]]] = True
    return take
