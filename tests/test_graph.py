"""The time-space graph: structure, feasibility of its links, exact pruning, determinism."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from conftest import make_scene
from hypothesis import given, settings
from hypothesis import strategies as st

from flowtrack import costs, graph, satellites
from flowtrack.costs import LinkModel
from flowtrack.features import detection_features
from flowtrack.graph import EdgeKind, build_graph, sensor_pairs, track_labels
from flowtrack.layout import Layout
from flowtrack.solvers import solve_flow
from flowtrack.windows import assignment_changes


def _rank(layout: Layout) -> np.ndarray:
    order = np.lexsort((layout.line, layout.x_m))
    rank = np.empty(layout.n_sensors, dtype=int)
    rank[order] = np.arange(layout.n_sensors)
    return rank


def _link_ends(g):
    links = g.links()
    return links, g.node_detection(g.tail[links]), g.node_detection(g.head[links])


def test_sensor_pairs_follow_lane_sequences():
    sensors, _, _ = make_scene(0, n_sections=5)
    layout = Layout.from_frame(sensors)
    pairs = sensor_pairs(layout, max_skip=2)
    rank = _rank(layout)
    assert (rank[pairs["a"]] < rank[pairs["b"]]).all()
    assert not pairs.duplicated(["a", "b"]).any()
    links = pairs[pairs["kind"] == EdgeKind.LINK]
    # Every consecutive pair of each lane's sequence is a zero-miss link.
    for lane in range(layout.n_lanes):
        seq = layout.lane_sensors(lane)
        got = set(zip(links["a"], links["b"], links["n_missed"], strict=True))
        assert all((a, b, 0) in got for a, b in itertools.pairwise(seq))
    # Outer line of lane 0 to the next cross-section's outer line of lane 1: the shared line
    # is missed twice; the other way round its misses belong to the neighbouring links.
    at = {(layout.x_m[s], layout.line[s]): s for s in range(layout.n_sensors)}
    change = pairs[pairs["kind"] == EdgeKind.LANE_CHANGE].set_index(["a", "b"])["n_missed"]
    assert change[(at[(0.0, 0)], at[(15.0, 2)])] == 2
    assert change[(at[(0.0, 2)], at[(15.0, 0)])] == 0
    assert (pairs["n_missed"] <= 2).all()


def test_edge_layout_and_bookkeeping(scene):
    _, layout, detections, _ = scene
    g = build_graph(detections, layout, max_skip=2)
    n = len(detections)
    det = np.arange(n)
    assert g.n_nodes == 2 + 2 * n
    assert (g.kind[:n] == EdgeKind.DETECTION).all()
    assert (g.tail[:n] == 2 + 2 * det).all() and (g.head[:n] == 3 + 2 * det).all()
    assert (g.kind[n : 2 * n] == EdgeKind.ENTRY).all() and (g.tail[n : 2 * n] == 0).all()
    assert (g.kind[2 * n : 3 * n] == EdgeKind.EXIT).all() and (g.head[2 * n : 3 * n] == 1).all()
    assert g.kind[-1] == EdgeKind.RETURN and g.capacity[-1] == n
    assert (g.capacity[:-1] == 1).all()
    assert g.tail.dtype == np.int32 and g.kind.dtype == np.int8
    assert np.isfinite(g.cost).all()
    assert not pd.DataFrame({"t": g.tail, "h": g.head}).duplicated().any()
    assert g.summary()["edges"] == g.n_edges


def test_links_go_forward_and_are_feasible(scene):
    _, layout, detections, _ = scene
    model = LinkModel()
    g = build_graph(detections, layout, model, max_skip=2)
    _, src, tgt = _link_ends(g)
    f = detection_features(detections, layout)
    rank = _rank(layout)[f["sensor"].to_numpy()]
    assert (rank[src] < rank[tgt]).all()  # acyclic apart from the return arc
    dx = f["x_m"].to_numpy()[tgt] - f["x_m"].to_numpy()[src]
    dt = f["t_on"].to_numpy()[tgt] - f["t_on"].to_numpy()[src]
    lo, hi = costs.travel_time_bounds(model, dx)
    assert (dx >= 0).all() and (dt >= lo).all() and (dt <= hi).all()
    assert (g.n_missed[g.links()] <= 2).all()


class _SecondComponent:
    """A predictor whose travel times are twice ``right``'s, sure to 0.01 s, with
    ``right``'s as a second component of weight ``weight`` (none at 0); the rest is
    ``right``'s."""

    def __init__(self, right, weight):
        self.right, self.weight = right, weight
        self.speed_mps = right.speed_mps

    def travel(self, source, dx_m):
        return self.travel_parts(source, dx_m)[:2]

    def travel_parts(self, source, dx_m):
        mean, var = self.right.travel(source, dx_m)
        with np.errstate(divide="ignore"):
            log_weight = np.full(np.shape(mean), np.log(self.weight))
        return 2.0 * mean, np.full(np.shape(mean), 1e-4), (mean, var, log_weight)

    def lane_prob(self, source):
        return self.right.lane_prob(source)

    def signature(self, source, target, same_line):
        return self.right.signature(source, target, same_line)


def _mixed(detections, layout, model, weight=0.2):
    """:class:`_SecondComponent` of the default prior."""
    f = detection_features(detections, layout)
    return _SecondComponent(graph.DetectionPrior(f, layout, model), weight)


def _unpruned_graph(detections, layout, model, max_skip, predictor=None):
    """Every link inside the hard travel-time bounds, found by a loop over sensor pairs."""
    f = detection_features(detections, layout)
    prior = predictor or graph.DetectionPrior(f, layout, model)
    window = (f["t_on"].min(), f["t_on"].max())
    log_null = graph.detection_null_density(model, f, layout, prior)
    ends = graph._entry_exit_loglik(model, layout, f, prior.speed_mps, window, log_null)
    sensor, t = f["sensor"].to_numpy(), f["t_on"].to_numpy()
    src, tgt, miss, kind = [], [], [], []
    for a, b, m, k in sensor_pairs(layout, max_skip).itertuples(index=False):
        lo, hi = costs.travel_time_bounds(model, layout.x_m[b] - layout.x_m[a])
        i, j = np.flatnonzero(sensor == a), np.flatnonzero(sensor == b)
        dt = t[j][None, :] - t[i][:, None]
        ii, jj = np.nonzero((dt >= lo) & (dt <= hi))
        src.append(i[ii]), tgt.append(j[jj]), miss.append(np.full(ii.size, m))
        kind.append(np.full(ii.size, k))
    src, tgt, miss, kind = (np.concatenate(v) for v in (src, tgt, miss, kind))
    scores = graph.link_scores(model, f, prior, src, tgt, miss, np.zeros(len(f)))
    total = costs.with_fused(model, scores["total"], scores["fused"], log_null[tgt])
    links = (src, tgt, miss, kind, -total, scores["target_lane"].to_numpy())
    return graph._assemble(len(f), links, ends, window, max_skip)


@pytest.mark.parametrize(
    "kw, mixed",
    [
        ({}, False),
        ({"stagger_m": 6.0}, False),
        ({"headway_s": 3.0, "speed_mps": 4.0, "speed_spread": 0.02}, False),
        ({}, True),
        ({"headway_s": 3.0, "speed_mps": 4.0, "speed_spread": 0.02}, True),
    ],
)
def test_pruning_is_exact(kw, mixed):
    sensors, detections, _ = make_scene(3, n_vehicles=24, **kw)
    layout = Layout.from_frame(sensors)
    model = LinkModel()
    # With a second travel component the search must cover its window too.
    predictor = _mixed(detections, layout, model) if mixed else None
    pruned = build_graph(detections, layout, model, max_skip=2, predictor=predictor)
    full = _unpruned_graph(detections, layout, model, 2, predictor)
    assert full.n_edges > pruned.n_edges
    a, b = solve_flow(pruned, "ortools"), solve_flow(full, "ortools")
    assert a.objective == pytest.approx(b.objective, rel=1e-9)
    assert (track_labels(pruned, a.flow) == track_labels(full, b.flow)).all()


def test_build_is_deterministic(scene):
    _, layout, detections, _ = scene
    g1 = build_graph(detections, layout)
    g2 = build_graph(detections, layout)
    for name in ("tail", "head", "capacity", "cost", "cost_int", "kind", "n_missed"):
        assert np.array_equal(getattr(g1, name), getattr(g2, name)), name


def test_empty_input_and_silent_sensors():
    sensors, detections, truth = make_scene(2, n_vehicles=10)
    layout = Layout.from_frame(sensors)
    empty = build_graph(detections.iloc[:0], layout)
    assert empty.n_detections == 0 and empty.n_edges == 1 and empty.kind[0] == EdgeKind.RETURN
    # Silence one whole cross-section: tracks must bridge it with skip links.
    silent = sensors["sensor_id"][sensors["x_m"] == 60.0].to_numpy()
    keep = ~detections["sensor_id"].isin(silent).to_numpy()
    g = build_graph(detections[keep].reset_index(drop=True), layout, max_skip=2)
    labels = track_labels(g, solve_flow(g).flow)
    vehicles = truth[keep]
    for v in np.unique(vehicles[vehicles >= 0]):
        assert np.unique(labels[vehicles == v]).size == 1


def test_entry_is_cheap_only_at_the_edges(scene):
    _, layout, detections, _ = scene
    g = build_graph(detections, layout)
    n = len(detections)
    f = detection_features(detections, layout)
    model = LinkModel()
    log_null = graph.detection_null_density(
        model, f, layout, graph.DetectionPrior(f, layout, model)
    )
    # Compare detections nothing else explains (their alternative is being false only).
    plain = log_null == model.log_false_density
    entry = g.cost[n : 2 * n]
    first_section = (f["x_m"].to_numpy() == 0.0) & plain
    late = f["t_on"].to_numpy() > f["t_on"].min() + 5.0
    # Deep inside the road and late in the window a start is a break.
    mid = (f["x_m"].to_numpy() > 100.0) & late
    assert entry[first_section & late].max() < entry[mid & plain].min()
    expected = -costs.entry_loglik(model, np.zeros(n), False, log_null)
    assert entry[mid] == pytest.approx(expected[mid])


def test_predictor_is_pluggable(scene):
    _, layout, detections, _ = scene
    model = LinkModel()
    f = detection_features(detections, layout)
    slow = graph.DetectionPrior(f, layout, model, speed_mps=np.full(len(f), 5.0))
    g_default = build_graph(detections, layout, model)
    g_slow = build_graph(detections, layout, model, predictor=slow)
    # At 5 m/s instead of ~25 m/s the true 0.6 s hops are implausible: the optimum is worse.
    assert solve_flow(g_slow).objective > solve_flow(g_default).objective + 100.0
    links, src, tgt = _link_ends(g_default)
    rescored = graph.link_scores(model, f, slow, src, tgt, g_default.n_missed[links])
    cost = g_default.cost.copy()
    cost[links] = -rescored["total"].to_numpy()
    g_new = g_default.with_costs(cost)
    assert np.array_equal(g_new.cost_int, graph.integer_costs(cost, g_new.tail, g_new.head))
    with pytest.raises(ValueError, match="costs"):
        g_default.with_costs(cost[:-1])


def test_a_second_travel_component_keeps_the_links_the_first_misses(scene):
    _, layout, detections, _ = scene
    model = LinkModel()
    t = detections["t_on"].to_numpy()
    found = {}
    for name, predictor in (
        ("right", _mixed(detections, layout, model).right),
        ("wrong", _mixed(detections, layout, model, weight=0.0)),
        ("mixed", _mixed(detections, layout, model)),
    ):
        g = build_graph(detections, layout, model, predictor=predictor)
        solution = solve_flow(g)
        found[name] = track_labels(g, solution.flow), solution.objective
    # The true hops, implausible at half their speed, are found and scored by the second
    # component: nearly the tracks of the right prediction alone (each link costs log 5 more).
    assert assignment_changes(found["wrong"][0], found["right"][0], t) > 0.1
    assert assignment_changes(found["mixed"][0], found["right"][0], t) < 0.01
    assert found["mixed"][1] < found["wrong"][1] - 100.0


def test_integer_costs_break_ties_below_resolution():
    tail = np.arange(1000, dtype=np.int32)
    head = tail + 1
    c = graph.integer_costs(np.full(1000, 1.2346), tail, head)
    steps = c // graph.TIE_BREAK_LEVELS
    assert (steps == 1235).all()
    assert np.unique(c).size > 990  # equal costs, distinct integers
    assert (graph.integer_costs(np.array([1.0]), tail[:1], head[:1]) == c[:1] - 235 * 65536).all()


def test_bad_max_skip(scene):
    _, layout, detections, _ = scene
    with pytest.raises(ValueError, match="max_skip"):
        build_graph(detections, layout, max_skip=9)


def test_searchsorted_many_equals_numpy_in_any_query_order():
    from flowtrack._arrays import searchsorted_many

    rng = np.random.default_rng(4)
    keys = np.sort(rng.integers(0, 50, 200)).astype(float)  # with ties
    low = rng.uniform(-5, 55, 1000)
    high = low + rng.uniform(0, 10, 1000)
    first, last = searchsorted_many(keys, low, high)
    np.testing.assert_array_equal(first, np.searchsorted(keys, low, side="left"))
    np.testing.assert_array_equal(last, np.searchsorted(keys, high, side="right"))


def _merged_pair(occupancy_b: float, t_on_b: float, model: LinkModel):
    """Two detections 15 m apart on one line of a one-lane road: a car at 25 m/s with an
    occupancy of 0.3 s, then a report at the second sensor (time and occupancy given)."""
    sensors = pd.DataFrame(
        {
            "sensor_id": ["a0", "a1", "b0", "b1"],
            "x_m": [0.0, 15.0, 0.0, 15.0],
            "y_m": 0.0,
            "line": [0, 0, 1, 1],
        }
    )
    layout = Layout.from_frame(sensors)
    detections = pd.DataFrame(
        {
            "det_id": ["d0", "d1"],
            "sensor_id": ["a0", "a1"],
            "t_on": [10.0, t_on_b],
            "t_off": [10.3, t_on_b + occupancy_b],
            "strength_nT": 3000.0,
            "side": [1, 1],
        }
    )
    f = detection_features(detections, layout, model.effective_length_m)
    prior = graph.DetectionPrior(f, layout, model, speed_mps=np.full(2, 25.0))
    return build_graph(detections, layout, model, predictor=prior, window=(0.0, 100.0))


def test_a_merged_report_is_linked_by_its_end():
    """A report that another vehicle's field began 0.4 s early is linked at about the price
    its end deserves, far below what its start alone would say."""
    cost = {}
    for name, model in {
        "merged": LinkModel(),
        "off": LinkModel(p_merged=0.0),
        # Below the steady speed the end is not read: a slow vehicle's occupancy wanders.
        "slow": LinkModel(merged_min_speed_mps=30.0),
    }.items():
        g = _merged_pair(0.7, 10.6 - 0.4, model)
        links, src, tgt = _link_ends(g)
        assert list(src) == [0] and list(tgt) == [1]
        cost[name] = g.cost[links][0]
    assert cost["merged"] < cost["off"] - 5.0
    assert cost["slow"] == pytest.approx(cost["off"], abs=0.05)
    # The end reading is worth less than an ordinary detection at the right time.
    plain = _merged_pair(0.3, 10.6, LinkModel())
    assert plain.cost[plain.links()][0] < cost["merged"]


def test_split_occupancy_joins_same_side_parts_at_half_weight():
    sensors = pd.DataFrame(
        {"sensor_id": ["a0", "b0"], "x_m": [0.0, 0.0], "y_m": [0.0, 3.5], "line": [0, 1]}
    )
    layout = Layout.from_frame(sensors)
    detections = pd.DataFrame(
        {
            "det_id": ["d0", "d1", "d2", "d3"],
            "sensor_id": ["a0", "a0", "b0", "b0"],
            "t_on": [10.0, 10.25, 10.0, 10.25],
            "t_off": [10.2, 10.6, 10.2, 10.6],
            "strength_nT": 3000.0,
            "side": [1, 1, 1, -1],
        }
    )
    f = detection_features(detections, layout)
    joined, log_weight = satellites.split_occupancy(LinkModel(), f)
    assert joined[0] == pytest.approx(0.6)
    assert np.log(0.25) < log_weight[0] <= np.log(0.5)
    # The parts at b0 report opposite sides: as likely two vehicles in the two lanes.
    assert np.isnan(joined[1:]).all() and np.isneginf(log_weight[1:]).all()


@settings(max_examples=300, deadline=None)
@given(
    dx=st.floats(5.0, 60.0),
    means=st.tuples(st.floats(0.3, 60.0), st.floats(0.3, 60.0)),
    sds=st.tuples(st.floats(0.01, 8.0), st.floats(0.01, 8.0)),
    weight=st.floats(0.01, 0.99),
    below_peak=st.floats(0.0, 8.0),
    twin_outlier=st.booleans(),
)
def test_the_mixture_window_holds_every_time_the_mixed_time_term_reaches(
    dx, means, sds, weight, below_peak, twin_outlier
):
    """The candidate search's window for a follower (its leader's prediction mixed with its
    own, ``travel_parts``) holds every travel time whose mixed time term reaches the level,
    the level taken from just below the mixture's peak to far down its tails, where both
    parts can be needed at once. ``twin_outlier``: a clock-outlier part as likely and as
    narrow as the Gaussian, so that four parts can carry the mixture at once."""
    model = LinkModel()
    if twin_outlier:
        model = replace(model, p_time_outlier=0.5, sigma_time_outlier_s=1e-3)
    mean, other_mean = np.array([means[0]]), np.array([means[1]])
    var, other_var = np.array([sds[0] ** 2]), np.array([sds[1] ** 2])
    other = (other_mean, other_var, np.array([np.log(weight)]))
    dt = np.unique(
        np.concatenate(
            [
                np.linspace(1e-3, 3.0 * max(means) + 10.0 * max(sds), 40001),
                *(m + s * np.linspace(-6.0, 6.0, 2001) for m, s in zip(means, sds, strict=True)),
            ]
        )
    )
    dt = dt[dt > 0]
    n = dt.size
    term = costs.time_loglik(model, dt, np.repeat(mean, n), np.repeat(var, n), 2, dx)
    parts = tuple(np.repeat(p, n) for p in other)
    term = costs._mixed_time(model, term, dt, parts, 2, np.full(n, dx))
    need = np.array([term.max() - below_peak])
    lo, hi = graph._mixture_window(model, np.array([dx]), mean, var, other, need)
    reached = dt[term >= need[0]]
    assert reached.size and lo[0] <= reached.min() and reached.max() <= hi[0]
