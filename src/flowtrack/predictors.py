"""Predictions from tracks: what the current tracks say about each vehicle leaving a detection.

A :class:`TrackPredictor` implements :class:`flowtrack.graph.LinkPredictor` from a labelling
of the detections into tracks (a first solution): a source detection that belongs to a track
predicts from that track's *causal* state — a constant-velocity Kalman filter over the track's
detections up to and including the source, its lane distribution filtered over the same
detections (:func:`lane_filter`), its last field strength seen on every lane line, and its
magnetic length. Sources in no track fall back to the bare-detection prior.

In congested traffic (below ``LinkModel.follow_speed_mps``) a tracked source's travel times come
mostly from the track of the vehicle ahead of it (:class:`LeaderPaths`): Newell's
car-following model makes a follower's trajectory its leader's moved by one jam spacing in
space and a delay in time, so the leader's track says when the follower will stop and move
on, which its own speed cannot. The own prediction keeps a share (:data:`OWN_WEIGHT`) for
where the leader found is the wrong one.

Re-costing the time-space graph with it and solving again is the iterative re-weighting of the
global optimiser: a constant-velocity vehicle's consecutive links are not independent, and the
track state carries what one detection cannot (its speed before a stop, the strength it shows
the far line of its lane).

A predictor also names each source's next detection in its track (:meth:`TrackPredictor.successor`):
the graph costed from it favours that link by ``LinkModel.keep_nats``, so that a sweep moves
off the solution it was made from only where its costs clearly prefer another link.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from flowtrack import costs, kalman
from flowtrack.costs import LinkModel
from flowtrack.graph import DetectionPrior
from flowtrack.layout import Layout
from flowtrack.tracks import SMOOTHING_Q, track_states

LANE_CONFIDENCE = 0.999
"""Most probability a track's lane distribution at a source gives one lane (the filter of
:func:`lane_filter` is surer after a few edge-line readings); the rest is shared by the
others."""

OCCUPANCY_MEMORY = 4
"""Detections of a track over which its occupancy is averaged."""

STEADY_SPEED_MPS = 10.0
"""Below this Kalman speed a vehicle's next arrival is not predicted from its own state: in a
queue a vehicle's speed says little about when it moves on. It is predicted from its leader's
track where it has one (``LinkModel.follow_speed_mps``), else from the local traffic speed."""

JAM_SPACING_M = 6.5
"""Newell's jam spacing, m: front to front of two cars stopped in a queue (a car's ~4.5 m and
the ~2 m gap the simulator's IDM keeps, ``min_gap_m``). A GUESS for real traffic. One spacing
for every leader: the leader's own, from its magnetic length (the median of speed ×
occupancy over its detections at 10 m/s or more, its excess over a car's 6.5 m added), scored
IDF1 0.848 against 0.845 on ``bench_accuracy``'s ``stopgo`` seeds 1–3 but 0.887 against 0.891
on seeds 4–7 (ad hoc runs before the sensor gains, da3da6c, not kept)."""

FOLLOW_SD_S, FOLLOW_CV, FOLLOW_STOP_PER_S = 0.1, 0.2, 0.04
"""Spread of a travel time ``τ`` predicted from the leader's track (:func:`follow_var`):
``0.1 s ⊕ 20 % of τ ⊕ 0.04 τ²/s``. The leader's passing times are interpolated between its
detections a sensor spacing apart, so where it stopped in between the error grows with the
stop, faster than ``τ``; from the truth tracks this prediction errs by about a tenth of a
second above 5 m/s and by seconds below 2 m/s (``benchmarks/bench_link_limit.py``,
``queue``). The wrong leaders and swapped tails of a solution's tracks are left to the time
term's stop component and to the own prediction kept beside it (:data:`OWN_WEIGHT`). Chosen
ad hoc among eight such spreads, for the leader's prediction alone (before the own one was
kept), by the windowed flow with following on ``bench_accuracy``'s ``stopgo`` seeds 1–3 and
``bench_ngsim``'s ``15m`` seeds 1–2 (those runs are not kept); ``stopgo`` seeds 4–7 and
NGSIM at 8 m were not used. The earlier ``1 s ⊕ 20 %`` lost on NGSIM, where most slow hops
are at 5–15 m/s and the vehicle's own state already predicts them to a tenth of a
second. Where the leader waited between two detections, its passing time in between is
really one of two (before the wait or after it); taking those two as the density's parts,
weighted by where the position falls between the detections, in place of the own prediction,
scored 0.842–0.843 against 0.845 on ``stopgo`` seeds 1–3 for waits above 2, 6 or 15 s, and
as three parts with the own one kept at :data:`OWN_WEIGHT`, 0.843 for waits above 2 or 6 s
(ad hoc runs before the sensor gains, da3da6c, not kept; the candidate search was not
widened for the later mode)."""


OWN_WEIGHT = 0.2
"""Weight of a follower's own prediction in its travel-time density, the leader's taking the
rest (:meth:`TrackPredictor.travel_parts`): a solution's tracks give wrong leaders
(a vehicle ahead missed at the sensor, a lane misread, a swapped tail), and the leader's
sharp prediction alone would then rule out the true link. Chosen ad hoc between 0.2 and 0.5
on the same runs as :data:`FOLLOW_SD_S` (not kept)."""


def follow_var(tau_s: np.ndarray) -> np.ndarray:
    """Variance (s²) of a travel time ``tau_s`` (s) predicted from a leader's track:
    :data:`FOLLOW_SD_S` ⊕ :data:`FOLLOW_CV` ⊕ :data:`FOLLOW_STOP_PER_S`."""
    tau = np.asarray(tau_s, dtype=float)
    return FOLLOW_SD_S**2 + (FOLLOW_CV * tau) ** 2 + (FOLLOW_STOP_PER_S * tau * tau) ** 2


class TrackPredictor:
    """Link predictions from each source's track state, for re-costing the graph.

    Parameters
    ----------
    features : DataFrame
        :func:`flowtrack.features.detection_features` of the detections.
    layout : Layout
    model : LinkModel
    labels : int array (n_detections,)
        Track of each detection (−1: none), e.g. a previous solution's ``labels_``.
    q : float
        White-acceleration intensity of the CV filter, m²/s³.
    speed_mps : array, optional
        Speed prior per detection (m/s) for sources in no track and slow tracks, passed to
        :class:`flowtrack.graph.DetectionPrior`; :func:`features.local_speed` if omitted.
    previous : TrackPredictor, optional
        A predictor over the same features, speed prior and ``q`` (the previous pass's):
        the Kalman states and filtered lanes of tracks whose members are the same in both
        labellings are taken from it instead of filtered again (they would be identical), and
        ``same_as_previous`` says which predictions are unchanged.
    follow : bool
        Whether slow tracked sources are predicted from their leaders' tracks
        (``LinkModel.follow_speed_mps``). False where ``labels`` do not hold whole tracks of every
        vehicle: a window's tracks cut at its end, or a few tracks' alternatives.
    keep : bool
        Whether a graph costed from it favours the links of ``labels`` (:meth:`successor`,
        ``LinkModel.keep_nats``). False for a labelling found on other times: the clock
        sweep's, on the sensors' own clocks, whose links the calibration may undo.

    Attributes
    ----------
    tracked : bool array (n_detections,)
        Whether each detection is in a track (predicts from its track's state).
    speed_mps : array (n_detections,)
        The track's filtered speed at each tracked detection, the prior elsewhere (m/s).
    same_as_previous : bool array (n_detections,)
        Whether each source's predictions equal ``previous``'s.
    leaders : LeaderPaths or None
        Each detection's leader and the tracks' passing times, where following is on (else
        None); :meth:`followed` says which sources use them.

    Notes
    -----
    The state at a source is *filtered*, not smoothed: it uses the track's detections up to
    the source only, so re-costing does not reward the current solution's own future links
    over their alternatives; the lane too (:func:`lane_filter`). The Kalman prior of a
    track's first detection is its occupancy-speed prior with a wide variance; the first few
    links of a track are therefore scored about as loosely as the bare-detection prior
    scores them. A follower's prediction reads its leader's track beyond the source's time
    (the leader passed there first). In a correct labelling that is another vehicle's; where
    the labelling swapped the two vehicles' tails, it may be the follower's own later
    detections, which then confirm the swap. Following also ties the tracks of a queue
    together: a leader's track that changes changes its followers' predictions, so the
    result moves more with the previous solution (with the window grid: see
    :mod:`flowtrack.windows`). The tail exchanges judge their tails by the tracks' own
    states (:mod:`flowtrack.exchanges`, in steady traffic only), so between
    :data:`STEADY_SPEED_MPS` and ``follow_speed_mps`` they judge by another model than the
    graph's.
    """

    def __init__(
        self,
        features: pd.DataFrame,
        layout: Layout,
        model: LinkModel,
        labels: np.ndarray,
        q: float = SMOOTHING_Q,
        speed_mps: np.ndarray | None = None,
        previous: TrackPredictor | None = None,
        follow: bool = True,
        keep: bool = True,
    ):
        self.model = model
        self.keep = keep
        self.q = q
        self._prior = DetectionPrior(features, layout, model, speed_mps)
        labels = np.asarray(labels)
        self.labels = labels
        n = len(features)
        self.tracked = labels >= 0
        # Rows whose every prediction is the previous predictor's: the same track, or none
        # in both (the bare-detection prior).
        self.same_as_previous = np.zeros(n, dtype=bool)
        if previous is not None:
            self.same_as_previous = ~self.tracked & ~previous.tracked
        rows = np.flatnonzero(self.tracked)
        self.speed_mps = self._prior.speed_mps.copy()
        self._x = np.zeros((n, 2))
        self._P = np.zeros((n, 2, 2))
        self._log_occ = np.zeros(n)
        self._log_occ_var = np.zeros(n)
        self._line_strength = np.full((n, layout.n_lines), np.nan)
        self._lane_prob = self._prior.lane_prob(np.arange(n)).copy()
        self._successor = np.full(n, -1, dtype=np.int64)
        self.leaders = None
        if rows.size == 0:
            return
        t = features["t_on"].to_numpy()[rows]
        same = np.zeros(n, dtype=bool)
        if previous is not None:
            same = _same_tracks(previous.labels, labels)
            self.same_as_previous |= same
        x, P = track_states(features, np.where(same, -1, labels), self.speed_mps, q, smooth=False)
        if previous is not None:
            x[same], P[same] = previous._x[same], previous._P[same]
        self._x[rows], self._P[rows] = x[rows], P[rows]
        speed = np.maximum(self._x[rows, 1], model.v_min_mps)
        self.speed_mps[rows] = speed

        # Causal running statistics along each track in time order.
        order = rows[np.lexsort((t, labels[rows]))]
        group = labels[order]
        # A chain's links go up the road's (x, line) order, which at a cross-section whose
        # two lines a vehicle passes at once is not their order in time.
        x_m, self._line = features["x_m"].to_numpy(), features["line"].to_numpy()
        chain = rows[np.lexsort((t, self._line[rows], x_m[rows], labels[rows]))]
        later = labels[chain][1:] == labels[chain][:-1]
        self._successor[chain[:-1][later]] = chain[1:][later]
        # A trailing mean within each track, summed term by term so that a track's values
        # do not depend on the other tracks (as a running sum over all of them would).
        log_occ = np.log(features["occupancy_s"].to_numpy()[order])
        pos = np.arange(order.size)
        count = np.minimum(pos + 1 - np.searchsorted(group, group, side="left"), OCCUPANCY_MEMORY)
        total = np.zeros(order.size)
        for back in range(OCCUPANCY_MEMORY):
            total += np.where(back < count, log_occ[np.maximum(pos - back, 0)], 0.0)
        self._log_occ[order] = total / count
        # The mean of the last few readings: their quantisation noise averages out.
        self._log_occ_var[order] = self._prior.signature(order, order, order >= 0)[1] / count
        line = self._line[order]
        strength = features["log_strength"].to_numpy()[order]
        for j in range(layout.n_lines):
            on_line = pd.Series(np.where(line == j, strength, np.nan))
            self._line_strength[order, j] = on_line.groupby(group).ffill().to_numpy()
        if layout.n_lanes > 1:
            # The filter runs along each track alone: an unchanged track keeps its lanes.
            prob = lane_filter(model, features, np.where(same, -1, labels), layout.n_lanes)
            prob = np.maximum(prob, (1.0 - LANE_CONFIDENCE) / (layout.n_lanes - 1))
            self._lane_prob[rows] = (prob / prob.sum(axis=1, keepdims=True))[rows]
            if previous is not None:
                self._lane_prob[same] = previous._lane_prob[same]
        if follow and model.follow_speed_mps > 0:
            self.leaders = LeaderPaths(features, labels, self._lane_prob.argmax(axis=1))
        # A follower's prediction is its leader's track's: unchanged only if that is too.
        follows = self._follows(np.arange(n))
        if previous is not None:
            follows |= previous._follows(np.arange(n))
        self.same_as_previous &= ~follows
        if previous is not None and previous.keep != keep:
            # A kept link's search reaches further than an unkept one's.
            self.same_as_previous &= self._successor < 0

    def successor(self, source):
        """The detection after each source in its track of ``labels``, in the road's
        ``(x, line)`` order as a chain's links go (−1: none, or the source in no track): the
        link ``LinkModel.keep_nats`` favours; None where ``keep`` is False."""
        return self._successor[source] if self.keep else None

    def _follows(self, source):
        """Whether each source's arrivals are predicted from its leader's track."""
        if self.leaders is None:
            return np.zeros(np.shape(source), dtype=bool)
        slow = self.tracked[source] & (self.speed_mps[source] < self.model.follow_speed_mps)
        return slow & (self.leaders.leader[source] >= 0)

    def travel(self, source, dx_m):
        """Travel time (s) over ``dx_m`` from the source's Kalman state, and its variance (s²).

        A source slower than ``model.follow_speed_mps`` with a leader takes Newell's
        car-following prediction instead (:meth:`LeaderPaths.travel`: its leader's travel
        time one jam spacing further on), within :func:`follow_var`, and its own prediction
        becomes the second part (:meth:`travel_parts`); where the leader's track does not
        span the hop, the own state's prediction alone (the local traffic speed's below
        :data:`STEADY_SPEED_MPS`).
        """
        return self.travel_parts(source, dx_m)[:2]

    def travel_parts(self, source, dx_m):
        """:meth:`travel`, and its second part (:func:`flowtrack.graph.travel_parts`): for
        the sources predicted from their leaders, their own prediction with weight
        :data:`OWN_WEIGHT`; None where no source follows.

        Returns mean (s), variance (s²), and (mean s, variance s², log weight; −inf where
        there is no second part) or None.
        """
        source = np.atleast_1d(source)
        dx = np.broadcast_to(np.asarray(dx_m, dtype=float), source.shape)
        own_mean, own_var = self._own_travel(source, dx)
        at, tau = self.followed(source, dx)
        if at.size == 0:
            return own_mean, own_var, None
        mean, var = own_mean.copy(), own_var.copy()
        mean[at], var[at] = tau, follow_var(tau)
        log_weight = np.full(source.shape, -np.inf)
        log_weight[at] = np.log(OWN_WEIGHT)
        return mean, var, (own_mean, own_var, log_weight)

    def followed(self, source, dx):
        """Which of the ``source`` detections are predicted from their leaders over ``dx``
        (m): their positions in ``source``, and the leaders' travel times (s)."""
        follows = np.flatnonzero(self._follows(source) & (dx > 0))
        if follows.size == 0:
            return follows, np.zeros(0)
        tau = self.leaders.travel(source[follows], dx[follows])
        ok = np.isfinite(tau)
        return follows[ok], tau[ok]

    def _own_travel(self, source, dx):
        """The own state's travel time (s) and variance (s²), writable copies."""
        mean, var = self._prior.travel(source, dx)
        mean, var = mean.copy(), var.copy()
        tracked = self.tracked[source] & (self.speed_mps[source] >= STEADY_SPEED_MPS)
        if tracked.any():
            src = source[tracked]
            x, P = self._x[src], self._P[src]
            target = x[:, 0] + dx[tracked]
            tau, tau_var = kalman.predict_arrival(x, P, target, self.q, v_min=self.model.v_min_mps)
            mean[tracked], var[tracked] = tau, tau_var
        return mean, var

    def lane_prob(self, source):
        """The source's track lane distribution (:func:`lane_filter`, no lane above
        :data:`LANE_CONFIDENCE`), (n, n_lanes)."""
        return self._lane_prob[np.asarray(source)]

    def signature(self, source, target, same_line):
        """Log occupancy and log strength expected at the target, their variances, and
        whether the strength is predicted from a reading on the target's own line.

        Occupancy: the mean of the track's last :data:`OCCUPANCY_MEMORY` log occupancies.
        Strength: the track's last reading on the target's line where it has one, else the
        source's.

        Rejected (ad hoc runs of the gains release, not kept; ``bench_accuracy``'s
        ``stopgo``, IDF1 0.8557 on seeds 1–3 and 0.9062 on seeds 4–7 as it was): the mean of
        the track's last 2, 4 or 8 log strengths on the target's line, its variance reduced
        accordingly, scored 0.8501, 0.8579 and 0.8515 (4: 0.9065 on seeds 4–7, within the
        seeds' spread: seed 3 lost 0.005, and 2 and 8 lost, so not worth a rerun of every
        benchmark); for a hop to
        the other line of the source's cross-section, the source's own occupancy (the same
        passage seen twice) without the speed-change variance, 0.8572 and 0.9021.
        """
        source, target = np.asarray(source), np.asarray(target)
        log_occ, occ_var, log_str, str_var, same = self._prior.signature(source, target, same_line)
        tracked = self.tracked[source]
        if not tracked.any():
            return log_occ, occ_var, log_str, str_var, same
        log_occ, occ_var, log_str, same = (
            log_occ.copy(),
            occ_var.copy(),
            log_str.copy(),
            same.copy(),
        )
        src = source[tracked]
        log_occ[tracked] = self._log_occ[src]
        occ_var[tracked] = self._log_occ_var[src]
        on_line = self._line_strength[src, self._line[target[tracked]]]
        known = np.isfinite(on_line)
        idx = np.flatnonzero(tracked)
        log_str[idx[known]] = on_line[known]
        same[idx[known]] = True
        return log_occ, occ_var, log_str, str_var, same


class LeaderPaths:
    """Each tracked detection's leader and every track's passing times, for Newell's
    car-following prediction (:meth:`TrackPredictor.travel`).

    A detection's leader is the track of the detection before it in time at the same sensor
    among those whose tracks are in the same lane there (``lane``, e.g. each detection's most
    probable); −1 for the first. A track passes a position at the time linearly interpolated
    between its detections on either side (any line), in the road's ``(x, t)`` order.

    Notes
    -----
    Only tracked detections count: where the vehicle ahead was missed at the sensor (or left
    out), the leader is the one two ahead, moved by one jam spacing where Newell's model
    would move it by two; and no headway bounds the leader (a follower may be predicted from
    a vehicle a minute ahead). Made from the truth labels, the leader so found is the true
    vehicle ahead for about nine in ten slow detections, on the simulator's stop-and-go and
    on NGSIM alike (``benchmarks/bench_link_limit.py``, ``leaders``).
    """

    def __init__(self, features: pd.DataFrame, labels: np.ndarray, lane: np.ndarray):
        labels = np.asarray(labels)
        self.x = features["x_m"].to_numpy()
        t = features["t_on"].to_numpy()
        sensor = features["sensor"].to_numpy()
        rows = np.flatnonzero(labels >= 0)
        self.leader = np.full(labels.size, -1, dtype=np.int64)
        order = rows[np.lexsort((t[rows], lane[rows], sensor[rows]))]
        behind = (sensor[order][1:] == sensor[order][:-1]) & (lane[order][1:] == lane[order][:-1])
        self.leader[order[1:][behind]] = labels[order[:-1][behind]]
        path = rows[np.lexsort((t[rows], self.x[rows], labels[rows]))]
        self._track, self._px, self._pt = labels[path], self.x[path], t[path]
        self._x0 = float(self.x.min(initial=0.0))
        self._stride = float(self.x.max(initial=0.0)) - self._x0 + 1.0
        self._key = self._track * self._stride + (self._px - self._x0)

    def travel(self, source: np.ndarray, dx_m: np.ndarray) -> np.ndarray:
        """Newell's travel time (s) over ``dx_m`` (m) from each source: its leader's from
        ``x + δ`` to ``x + dx + δ`` (``δ`` = :data:`JAM_SPACING_M`); NaN where the source has
        no leader or the leader's track does not span that.

        A travel time, not an arrival time: Newell's arrival ``t(x + δ) + τ`` needs the
        wave's delay ``τ``, and with one ``τ`` (the median over the followers) it scored IDF1
        0.822 against 0.845 on ``bench_accuracy``'s ``stopgo`` seeds 1–3 (ad hoc, before the
        sensor gains, da3da6c, not kept). The vehicle two ahead moved by ``2δ`` (13 m, near
        the next sensor of a 15 m spacing, so less interpolated across a wait), in place of
        the leader where it has one, scored 0.8517 against 0.8557 in the gains release, the mean
        of the two 0.8527 (ad hoc, not kept).
        """
        source, dx = np.asarray(source), np.asarray(dx_m, dtype=float)
        lead, start = self.leader[source], self.x[source] + JAM_SPACING_M
        tau = self.time_at(lead, start + dx) - self.time_at(lead, start)
        return np.where(tau > 0, tau, np.nan)

    def time_at(self, track: np.ndarray, x_m: np.ndarray) -> np.ndarray:
        """When each ``track`` passes each position ``x_m`` (m), s; NaN outside its span."""
        track, x_m = np.asarray(track), np.asarray(x_m, dtype=float)
        n = self._key.size
        if n == 0:
            return np.full(x_m.shape, np.nan)
        j = np.searchsorted(self._key, track * self._stride + (x_m - self._x0), side="left")
        hi, lo = np.clip(j, 0, n - 1), np.clip(j - 1, 0, n - 1)
        exact = (j < n) & (self._track[hi] == track) & (self._px[hi] == x_m)
        inside = (j > 0) & (j < n) & (self._track[hi] == track) & (self._track[lo] == track)
        span = np.maximum(self._px[hi] - self._px[lo], 1e-9)
        frac = (x_m - self._px[lo]) / span
        out = self._pt[lo] + frac * (self._pt[hi] - self._pt[lo])
        return np.where(exact, self._pt[hi], np.where(inside, out, np.nan))


def lane_filter(
    model: LinkModel, features: pd.DataFrame, labels: np.ndarray, n_lanes: int
) -> np.ndarray:
    """Lane distribution (n, n_lanes) of each detection's track at that detection, from the
    track's detections up to it: a forward filter over the lanes (NaN rows: in no track).

    Along each track in time order, the distribution moves over each hop with
    :func:`flowtrack.costs.lane_transition` (its length, metres) and is weighed by the
    detection's line and side reading (:func:`flowtrack.costs.side_probability`), as a
    tracker that follows the vehicle would; a track's first detection starts it from its
    reading alone.

    Notes
    -----
    Causal, as the Kalman states are: a re-costed link out of a source does not see the
    links after it. A majority of the track's readings around the source would, and then two
    side-by-side vehicles whose tracks swapped tails keep the swap at no lane cost, the
    lanes on either side of the swap outvoting the lane change it needs. Filtered, a genuine
    lane change pays its prior once, and an inner-line reading (side errors
    ``p_side_error``) moves the distribution less than an edge-line one.
    """
    n = len(features)
    out = np.full((n, n_lanes), np.nan)
    rows = np.flatnonzero(np.asarray(labels) >= 0)
    if rows.size == 0:
        return out
    padded = kalman.pad_tracks(
        np.asarray(labels)[rows],
        features["t_on"].to_numpy()[rows],
        features["x_m"].to_numpy()[rows],
    )
    lanes = np.arange(n_lanes)[None, :]
    reading = costs.side_probability(
        model,
        lanes,
        features["line"].to_numpy()[rows][:, None],
        features["side"].to_numpy()[rows][:, None],
    )
    emit = np.ones((*padded.z.shape, n_lanes))
    emit[padded.row, padded.col] = reading
    # Padding has no position (NaN): its hop counts 0 m and its reading 1, which leave it be.
    hop = np.nan_to_num(np.abs(np.diff(padded.z, axis=1)), nan=0.0)
    filtered = np.empty_like(emit)
    prob = emit[:, 0]
    moved = np.full(prob.shape, 1.0 / n_lanes)
    for k in range(padded.z.shape[1]):
        if k:
            moved = costs.lane_transition(model, prob, hop[:, k - 1])
            prob = moved * emit[:, k]
        total = prob.sum(axis=1, keepdims=True)
        # A reading impossible in every lane (p_side_error = 0) says nothing.
        prob = np.where(total > 0, prob / np.where(total > 0, total, 1.0), moved)
        filtered[:, k] = prob
    out[rows] = filtered[padded.row, padded.col]
    return out


def _same_tracks(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Per detection: its track under ``new`` has exactly the same members under ``old``
    (track labels, −1 none; the numbers themselves may differ)."""

    def first_and_size(labels):
        tracked = labels >= 0
        group = pd.Series(np.arange(labels.size)[tracked]).groupby(labels[tracked])
        first = np.full(labels.size, -1, dtype=np.int64)
        size = np.zeros(labels.size, dtype=np.int64)
        first[tracked] = group.transform("min").to_numpy()
        size[tracked] = group.transform("size").to_numpy()
        return first, size

    (first_old, size_old), (first_new, size_new) = first_and_size(old), first_and_size(new)
    match = (first_old == first_new) & (size_old == size_new) & (new >= 0)
    # A track is the same if every member is in the old track of its own first member.
    rows = np.flatnonzero(new >= 0)
    _, track = np.unique(new[rows], return_inverse=True)
    bad = np.bincount(track, weights=~match[rows], minlength=track.max(initial=-1) + 1)
    same = np.zeros(new.size, dtype=bool)
    same[rows] = bad[track] == 0
    return same
