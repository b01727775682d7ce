"""Is it the search or the link model that limits the flow tracker in stop-and-go traffic?

Run from the repository root::

    PYTHONPATH=src nice python benchmarks/bench_link_limit.py      # ~8 min

Cases: those of ``bench_accuracy.py`` (the simulator's ``free``, ``dense`` and ``stopgo`` on
the paper's road, 5 min, seeds 1–3, default faults), and NGSIM at 15 m (``bench_ngsim.py``'s
case ``15m``, fault seeds 1–2) when ``../shared`` holds the data. Four measurements:

``oracle``
    Each case is tracked by :class:`flowtrack.flow.FlowTracker` (one window over the case,
    the default sweeps) without following (``LinkModel.follow_speed_mps`` 0), and by the
    default, with slow vehicles predicted from their leaders' tracks (below
    ``costs.FOLLOW_SPEED_MPS``). Then once more, on the first's clock-corrected detections,
    with one pass costed from the *truth*: a :class:`flowtrack.predictors.TrackPredictor`
    made from the truth vehicles' own detections (kind ``vehicle``), so every link's source
    has the state that perfect earlier decisions would give it (its links gain no
    ``LinkModel.keep_nats``); without following (its own state only), and with (its
    leader's truth track). If the re-weighting's own tracks were what held the tracker back,
    these passes would score far higher. IDF1 and track accuracy
    (:func:`flowtrack.metrics.evaluate`). Then the pass without following with the travel
    times of :class:`NewellTimes`: where a source's truth vehicle has a leader, the link's
    travel time is predicted from that leader's true trajectory (see ``queue``), an upper
    bound on what a car-following prediction could buy.
``terms``
    In the truth-costed pass without following: the wrong hops (a truth vehicle's detection
    whose chain successor belongs to another vehicle) whose wrong target is at the sensor of
    the true one, so that both links miss the same sensors. Per score term of
    :func:`flowtrack.costs.link_loglik`: the share of those hops on which the term scores the
    wrong link higher, and the median difference (wrong − true, nats).
``queue``
    On the ``stopgo`` and NGSIM cases, the true hops of a vehicle from one sensor to the next
    on the same line (5–20 m apart) at a true mean speed below 15 m/s: the error (s) of the
    arrival time at the second sensor predicted by (a) the truth-made track predictor
    without following (the vehicle's own filtered state), with the spread it claims; (b)
    the same with following, on the hops its leader's track predicts (their share), with
    that component's spread (the own prediction is the second, ``predictors.OWN_WEIGHT``);
    and (c) Newell's car-following model with the vehicle's true leader: the follower's
    trajectory is its leader's moved by one jam spacing ``δ`` (the leader's length + 2 m, the
    simulator's IDM jam gap) in space and some delay in time, so that its travel time between
    ``x₁`` and ``x₂`` is the leader's between ``x₁ + δ`` and ``x₂ + δ`` (the leader's true
    trajectory interpolated). The leader is the nearest vehicle ahead in the same lane at the
    second of the hop's start. Median and 90th percentile of the absolute errors.
``leaders``
    On the ``stopgo`` and NGSIM cases: over the truth vehicles' detections whose speed (the
    truth-made predictor's with following, on the clock-corrected detections) is
    below ``costs.FOLLOW_SPEED_MPS``, the share that
    :class:`flowtrack.predictors.LeaderPaths` (from the truth labels, each detection's most
    probable lane) gives a leader, the share of those whose true leader is known (as in
    ``queue``: none where the vehicle ahead is outside the recorded trajectories), and the
    share of these whose leader is the true one.

Prints the tables and writes ``benchmarks/results/bench_link_limit.json``. Measures, never
asserts.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from _cases import PAPER_ROAD, paper_case, truth_labels
from _results import RESULTS_DIR, command, machine, write_json
from bench_ngsim import NGSIM_FILE, ngsim_case

SCENARIOS = ("free", "dense", "stopgo")
TERMS = ("time", "lane", "occupancy", "strength", "merged", "total")
SPEED_BINS = (0.0, 1.0, 2.0, 5.0, 10.0, 15.0)
"""True mean speeds (m/s) of the ``queue`` measurement's hops, bin edges (the last, the
benchmark's following speed ``costs.FOLLOW_SPEED_MPS``)."""
SPEED_LABELS = [f"{a:g}-{b:g}" for a, b in itertools.pairwise(SPEED_BINS)]
NGSIM_SEEDS = (1, 2)
"""Seeds of the sensor faults on NGSIM at 15 m (``bench_ngsim.py``'s case ``15m``)."""
QUEUE_CASES = ("stopgo", "ngsim 15m")
"""The cases of the ``queue`` and ``leaders`` measurements."""
JAM_GAP_M = 2.0
"""The simulator's IDM jam gap ``s0`` for every class (m): jam spacing = length + s0."""
NEWELL_SD_S, NEWELL_CV = 0.5, 0.1
"""Spread claimed for a Newell travel time: 0.5 s ⊕ 10 % of it (a choice of this benchmark,
about the errors ``queue`` measures in slow traffic)."""


@dataclass(frozen=True)
class Case:
    """A case read once: its tables, layout, each detection's truth vehicle (``names``)
    and truth label (``labels``: the vehicle's number for detections of kind ``vehicle``,
    −1 for every other)."""

    sensors: pd.DataFrame
    detections: pd.DataFrame
    truth: object
    layout: object
    names: np.ndarray
    labels: np.ndarray


def load(folder: Path) -> Case:
    """Read the case in ``folder``."""
    from flowtrack import io
    from flowtrack.layout import Layout

    sensors = io.read_sensors(folder / "sensors.csv")
    detections = io.read_detections(folder / "detections.csv", sensors)
    truth = io.read_truth(folder)
    names, labels = truth_labels(detections, truth.detections)
    layout = Layout.from_frame(sensors)
    return Case(sensors, detections, truth, layout, names, labels)


def scores(case: Case, features, labels, satellite) -> dict:
    """IDF1 and track accuracy of a labelling (:func:`flowtrack.metrics.evaluate`)."""
    from flowtrack import io, metrics
    from flowtrack.tracks import build_result

    n_lanes = case.layout.n_lanes
    result = build_result(case.detections, features, labels, n_lanes, satellite=satellite)
    plain = io.Truth(case.truth.detections, case.truth.vehicles, None)
    s = metrics.evaluate(result, plain, sensors=case.sensors, detections=case.detections)
    return {"idf1": s.idf1, "track_accuracy": s.track_accuracy}


def oracle_run(case: Case):
    """The FlowTracker without following, the default (with it), and the truth-costed passes
    on the first's features (see the module docstring)."""
    from flowtrack.costs import LinkModel
    from flowtrack.features import local_speed
    from flowtrack.flow import FlowTracker, solve_passes
    from flowtrack.predictors import TrackPredictor

    model, follower = LinkModel(follow_speed_mps=0.0), LinkModel()
    tracker = FlowTracker(model=model).fit(case.detections, case.sensors)
    following_flow = FlowTracker(model=follower).fit(case.detections, case.sensors)
    features = tracker.features_
    speed = local_speed(features, v_min_mps=model.v_min_mps, v_max_mps=model.v_max_mps)
    own = TrackPredictor(features, case.layout, model, case.labels, speed_mps=speed)
    following = TrackPredictor(features, case.layout, follower, case.labels, speed_mps=speed)
    newell = NewellTimes(own, features, case)
    rows = {
        "flow": scores(case, features, tracker.labels_, tracker.satellite_),
        "flow, following": scores(
            case, features, following_flow.labels_, following_flow.satellite_
        ),
    }
    # The truth's own links gain nothing (LinkModel.keep_nats): the pass finds them by costs.
    costs_only = replace(model, keep_nats=0.0)
    first = solve_passes(features, case.layout, costs_only, n_passes=1, predictor=own)
    rows["truth-costed pass, no following"] = scores(case, features, first.labels, first.satellite)
    for name, predictor in (("following", following), ("Newell times", newell)):
        found = solve_passes(features, case.layout, costs_only, n_passes=1, predictor=predictor)
        rows[f"truth-costed pass, {name}"] = scores(case, features, found.labels, found.satellite)
    return rows, (model, features, own, following, newell, first)


class NewellTimes:
    """A :class:`flowtrack.graph.LinkPredictor`: ``predictor``'s, except that the travel
    time from a detection whose truth vehicle has a leader (:func:`leaders`) over ``dx`` is
    the leader's true one between ``x + δ`` and ``x + dx + δ`` (``δ`` its jam spacing), with
    spread :data:`NEWELL_SD_S` ⊕ :data:`NEWELL_CV`, at every speed. Unlike the tracker's
    own following (:meth:`flowtrack.predictors.TrackPredictor.travel`) it reads the truth,
    not a labelling, hence its own thresholds: the bound it gives is for the prediction, not
    for that implementation."""

    def __init__(self, predictor, features, case: Case):
        self.predictor, self.speed_mps = predictor, predictor.speed_mps
        self.x = features["x_m"].to_numpy()
        own = np.flatnonzero(case.labels >= 0)
        self.leader = np.full(self.x.size, "", dtype=object)
        t = features["t_on"].to_numpy()
        self.leader[own] = leaders(case.truth.trajectories, case.names[own], t[own])
        self.spacing = case.truth.vehicles.set_index("vehicle_id")["length_m"] + JAM_GAP_M
        self.paths = passing_times(case.truth.trajectories)

    def lane_prob(self, source):
        return self.predictor.lane_prob(source)

    def signature(self, source, target, same_line):
        return self.predictor.signature(source, target, same_line)

    def newell(self, source, dx_m) -> np.ndarray:
        """The leader's true travel time (s) from ``x + δ`` to ``x + dx + δ``; NaN where the
        source has no leader or the leader's trajectory does not span that."""
        source = np.asarray(source)
        dx = np.broadcast_to(np.asarray(dx_m, dtype=float), source.shape)
        tau = np.full(source.size, np.nan)
        lead = self.leader[source]
        for leader in np.unique(lead[lead != ""]):
            e = np.flatnonzero(lead == leader)
            start = self.x[source[e]] + self.spacing[leader]
            path = self.paths[leader]
            tau[e] = time_at(path, start + dx[e]) - time_at(path, start)
        return tau

    def travel(self, source, dx_m):
        source = np.asarray(source)
        dx = np.broadcast_to(np.asarray(dx_m, dtype=float), source.shape)
        mean, var = (v.copy() for v in self.predictor.travel(source, dx))
        tau = self.newell(source, dx)
        e = np.flatnonzero(np.isfinite(tau) & (dx > 1.0))
        tau = np.maximum(tau[e], 1e-3)
        mean[e], var[e] = tau, NEWELL_SD_S**2 + (NEWELL_CV * tau) ** 2
        return mean, var


def wrong_hops(features, truth_label, labels, satellite):
    """Sources, true targets and wrong targets of the wrong hops: a truth vehicle's chain
    detection whose successor in its track's chain (road order) is another vehicle's."""
    order = np.lexsort((features["t_on"].to_numpy(), features["x_m"].to_numpy(), labels))
    order = order[(labels[order] >= 0) & ~satellite[order]]
    successor = np.full(labels.size, -1)
    same = labels[order][1:] == labels[order][:-1]
    successor[order[:-1][same]] = order[1:][same]
    own = np.flatnonzero(truth_label >= 0)
    own = own[np.lexsort((features["t_on"].to_numpy()[own], features["x_m"].to_numpy()[own]))]
    own = own[np.argsort(truth_label[own], kind="stable")]
    same = truth_label[own][1:] == truth_label[own][:-1]
    source, true = own[:-1][same], own[1:][same]
    took = successor[source]
    wrong = (took >= 0) & (truth_label[np.maximum(took, 0)] != truth_label[source])
    return source[wrong], true[wrong], took[wrong]


def term_table(model, features, predictor, truth_label, found) -> dict:
    """Which score terms prefer the wrong targets (see the module docstring)."""
    from flowtrack.graph import link_scores

    source, true, took = wrong_hops(features, truth_label, found.labels, found.satellite)
    sensor = features["sensor"].to_numpy()
    at = sensor[true] == sensor[took]
    source, true, took = source[at], true[at], took[at]
    zero = np.zeros(source.size, dtype=np.int64)
    right = link_scores(model, features, predictor, source, true, zero)
    wrong = link_scores(model, features, predictor, source, took, zero)
    diff = {t: wrong[t].to_numpy() - right[t].to_numpy() for t in TERMS}
    row = {"wrong_hops": int(source.size)}
    for t in TERMS:
        row[f"{t} prefers wrong"] = float(np.mean(diff[t] > 0)) if source.size else np.nan
        row[f"{t} median diff"] = float(np.median(diff[t])) if source.size else np.nan
    return row


def passing_times(trajectories: pd.DataFrame):
    """Per vehicle, its truth trajectory as (t, running-maximum x) arrays, for the time at
    which it first reaches a position."""
    return {
        v: (g["t"].to_numpy(), np.maximum.accumulate(g["x_m"].to_numpy()))
        for v, g in trajectories.groupby("vehicle_id", sort=False)
    }


def time_at(track, x: np.ndarray) -> np.ndarray:
    """When a vehicle first reaches each position ``x`` (s); NaN outside its trajectory."""
    t, pos = track
    j = np.searchsorted(pos, x)
    inside = (j > 0) & (j < pos.size)
    j = np.clip(j, 1, pos.size - 1)
    span = np.maximum(pos[j] - pos[j - 1], 1e-9)
    out = t[j - 1] + (x - pos[j - 1]) / span * (t[j] - t[j - 1])
    return np.where(inside, out, np.nan)


def leaders(trajectories: pd.DataFrame, vehicle: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The nearest vehicle ahead in the same lane of each ``vehicle`` at the second nearest
    ``t`` ("" where none)."""
    frame = trajectories.assign(second=trajectories["t"].round().astype(np.int64))
    # One sample per vehicle and second, whatever the trajectories' sampling.
    frame = frame.drop_duplicates(["second", "vehicle_id"])
    frame = frame.sort_values(["second", "lane", "x_m"], kind="stable")
    ahead = frame["vehicle_id"].shift(-1)
    same = (frame["second"].shift(-1) == frame["second"]) & (
        frame["lane"].shift(-1) == frame["lane"]
    )
    frame = frame.assign(leader=ahead.where(same, ""))
    query = pd.DataFrame({"vehicle_id": vehicle, "second": np.round(t).astype(np.int64)})
    found = query.merge(frame[["vehicle_id", "second", "leader"]], how="left")
    return found["leader"].fillna("").to_numpy()


def queue_table(case: Case, features, predictor, following, newell: NewellTimes) -> pd.DataFrame:
    """Arrival-time errors of the own-state, following and Newell predictions (module
    docstring)."""
    truth_label = case.labels
    x, t = features["x_m"].to_numpy(), features["t_on"].to_numpy()
    line = features["line"].to_numpy()
    own = np.flatnonzero(truth_label >= 0)
    own = own[np.lexsort((x[own], line[own], truth_label[own]))]
    nxt = (truth_label[own][1:] == truth_label[own][:-1]) & (line[own][1:] == line[own][:-1])
    a, b = own[:-1][nxt], own[1:][nxt]
    dx = x[b] - x[a]
    speed = dx / np.maximum(t[b] - t[a], 1e-6)
    keep = (dx > 5.0) & (dx < 20.0) & (speed < SPEED_BINS[-1])
    a, b, dx, speed = a[keep], b[keep], dx[keep], speed[keep]
    mean, var = predictor.travel(a, dx)
    follows = np.zeros(a.size, dtype=bool)
    follows[following.followed(a, dx)[0]] = True
    f_mean, f_var = following.travel(a, dx)
    return pd.DataFrame(
        {
            "speed_bin": pd.cut(speed, SPEED_BINS, labels=SPEED_LABELS),
            "own_error_s": np.abs(t[b] - t[a] - mean),
            "own_claimed_sd_s": np.sqrt(var),
            "follow_error_s": np.where(follows, np.abs(t[b] - t[a] - f_mean), np.nan),
            "follow_claimed_sd_s": np.where(follows, np.sqrt(f_var), np.nan),
            "newell_error_s": np.abs(t[b] - t[a] - newell.newell(a, dx)),
        }
    )


def summarise_queue(hops: pd.DataFrame) -> pd.DataFrame:
    """Median and 90th percentile of the errors per speed bin."""
    g = hops.groupby(["case", "speed_bin"], sort=True, observed=True)
    return pd.DataFrame(
        {
            "hops": g.size(),
            "own median s": g["own_error_s"].median(),
            "own p90 s": g["own_error_s"].quantile(0.9),
            "own claimed sd s": g["own_claimed_sd_s"].median(),
            "following": g["follow_error_s"].apply(lambda s: float(s.notna().mean())),
            "following median s": g["follow_error_s"].median(),
            "following p90 s": g["follow_error_s"].quantile(0.9),
            "leader's sd s": g["follow_claimed_sd_s"].median(),
            "newell median s": g["newell_error_s"].median(),
            "newell p90 s": g["newell_error_s"].quantile(0.9),
            "newell with leader": g["newell_error_s"].apply(lambda s: float(s.notna().mean())),
        }
    )


def leader_agreement(case: Case, features, following) -> dict:
    """How often the tracker's leader (:class:`flowtrack.predictors.LeaderPaths` of
    ``following``, the truth-made predictor with following over ``features``) is the true
    one, over the detections that would follow it."""
    from flowtrack.costs import FOLLOW_SPEED_MPS

    found = following.leaders.leader
    slow = np.flatnonzero((case.labels >= 0) & (following.speed_mps < FOLLOW_SPEED_MPS))
    label_of = pd.Series(case.labels, index=case.names)
    label_of = label_of[label_of >= 0].groupby(level=0).first()
    t = features["t_on"].to_numpy()[slow]
    true = pd.Series(leaders(case.truth.trajectories, case.names[slow], t)).map(label_of)
    true = true.fillna(-1).to_numpy().astype(np.int64)
    has = found[slow] >= 0
    # The truth has no leader where the vehicle ahead is beyond the recorded stretch (NGSIM's
    # 84 m) or the follower has no trajectory sample at that second: not a wrong leader.
    known = has & (true >= 0)
    return {
        "slow_detections": int(slow.size),
        "with_leader": float(has.mean()) if slow.size else np.nan,
        "true_leader_known": float(np.mean(known[has])) if has.any() else np.nan,
        "leader_is_true": float(np.mean(found[slow][known] == true[known]))
        if known.any()
        else np.nan,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="1,2,3", help="comma-separated simulator seeds")
    parser.add_argument("--duration", type=float, default=300.0, help="seconds per case")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "bench_link_limit.json")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    folders = [
        (scenario, seed, paper_case(scenario, seed, args.duration))
        for scenario in SCENARIOS
        for seed in seeds
    ]
    if NGSIM_FILE.exists():
        folders += [("ngsim 15m", seed, ngsim_case("15m", seed)) for seed in NGSIM_SEEDS]
    else:
        print(f"{NGSIM_FILE} is absent: no NGSIM cases", flush=True)
    oracle, terms, hops, agreement = [], [], [], []
    for scenario, seed, folder in folders:
        case = load(folder)
        rows, (model, features, own, following, newell, first) = oracle_run(case)
        for method, row in rows.items():
            oracle.append({"scenario": scenario, "seed": seed, "method": method, **row})
        term = term_table(model, features, own, case.labels, first)
        terms.append({"scenario": scenario, "seed": seed, **term})
        if scenario in QUEUE_CASES:
            table = queue_table(case, features, own, following, newell)
            hops.append(table.assign(case=scenario, seed=seed))
            agreement.append(
                {"case": scenario, "seed": seed, **leader_agreement(case, features, following)}
            )
        print(f"{scenario} seed {seed}: {rows}", flush=True)
    oracle = pd.DataFrame(oracle)
    terms = pd.DataFrame(terms)
    mean = oracle.groupby(["scenario", "method"], sort=False)[["idf1", "track_accuracy"]].mean()
    print("\nIDF1 and track accuracy, mean over seeds")
    print(mean.to_string(float_format="{:.4f}".format))
    shares = terms.groupby("scenario", sort=False).mean(numeric_only=True).drop(columns="seed")
    print("\nWrong hops of the truth-costed pass: which terms prefer the wrong target")
    print(shares.T.to_string(float_format="{:.3f}".format))
    queue = summarise_queue(pd.concat(hops, ignore_index=True))
    print("\nArrival-time errors of slow true hops: own state, following, Newell")
    print(queue.to_string(float_format="{:.2f}".format))
    agreement = pd.DataFrame(agreement)
    print("\nThe tracker's leader against the true one (detections below following speed)")
    print(agreement.to_string(float_format="{:.3f}".format))
    write_json(
        args.out,
        {
            "benchmark": "bench_link_limit: the search or the link model",
            "command": command("bench_link_limit.py", argv),
            "machine": machine(),
            "road": PAPER_ROAD,
            "duration_s": args.duration,
            "seeds": seeds,
            "oracle_mean": mean.reset_index().to_dict(orient="records"),
            "oracle_runs": oracle.to_dict(orient="records"),
            "terms_mean": shares.reset_index().to_dict(orient="records"),
            "terms_runs": terms.to_dict(orient="records"),
            "queue": queue.reset_index().to_dict(orient="records"),
            "leader_agreement": agreement.to_dict(orient="records"),
        },
    )
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
