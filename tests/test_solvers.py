"""Every backend returns the same optimal integral circulation, on random and tracking graphs."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_scene

from flowtrack import solvers
from flowtrack.graph import build_graph, integer_costs, track_labels
from flowtrack.layout import Layout
from flowtrack.solvers import SOLVERS, Network, SolverError, check_flow, solve_flow

BACKENDS = solvers.installed_solvers()


def random_network(seed: int, n: int = 30, density: float = 0.15, tie_break: bool = True):
    """A random DAG on nodes 2.. with source 0, sink 1, a return arc and mixed-sign costs."""
    rng = np.random.default_rng(seed)
    i, j = np.triu_indices(n, k=1)
    keep = rng.random(i.size) < density
    tail = np.concatenate([i[keep] + 2, np.zeros(n, int), np.arange(n) + 2, [1]])
    head = np.concatenate([j[keep] + 2, np.arange(n) + 2, np.ones(n, int), [0]])
    capacity = np.concatenate([rng.integers(1, 4, tail.size - 1), [3 * n]])
    cost = np.concatenate([rng.normal(-1.0, 2.0, keep.sum()), rng.normal(2, 1, 2 * n), [0.0]])
    cost_int = (
        integer_costs(cost, tail, head) if tie_break else np.rint(cost).astype(np.int64) * 65536
    )
    if not tie_break:
        cost = np.rint(cost)
    return Network(n + 2, tail, head, capacity, cost, cost_int)


def _scene_graph(seed, **kw):
    sensors, detections, _ = make_scene(seed, **kw)
    return build_graph(detections, Layout.from_frame(sensors), max_skip=2)


def _assert_same(results):
    reference = results[0]
    for sol in results[1:]:
        assert sol.objective_int == reference.objective_int, sol.solver
        assert sol.objective == pytest.approx(reference.objective, rel=1e-6, abs=1e-9)
        assert np.array_equal(sol.flow, reference.flow), sol.solver


def test_all_backends_are_installed_here():
    # The environment the project is tested in has every backend; the registry keeps order.
    assert BACKENDS == list(SOLVERS) == ["ortools", "networkx", "highs", "clarabel"]


@pytest.mark.parametrize("seed", range(6))
def test_random_networks_same_optimum(seed):
    network = random_network(seed)
    results = [solve_flow(network, name) for name in BACKENDS]
    for sol in results:
        check_flow(network, sol.flow)
    assert results[0].objective < 0  # negative cycles exist: the empty flow is not optimal
    _assert_same(results)


@pytest.mark.parametrize(
    "kw",
    [
        {"seed": 0},
        {"seed": 1, "stagger_m": 7.5},
        {"seed": 2, "headway_s": 3.0, "speed_mps": 4.0, "speed_spread": 0.02},
    ],
)
def test_tracking_graphs_same_tracks(kw):
    g = _scene_graph(n_vehicles=30, **kw)
    results = [solve_flow(g, name) for name in BACKENDS]
    _assert_same(results)
    labels = [track_labels(g, sol.flow) for sol in results]
    assert all(np.array_equal(lab, labels[0]) for lab in labels)
    assert results[0].n_tracks == labels[0].max() + 1 > 0


def test_flows_are_valid_tracks():
    g = _scene_graph(4, n_vehicles=30)
    flow = solve_flow(g).flow
    n = g.n_detections
    assert set(np.unique(flow[:-1])) <= {0, 1}
    # Into and out of each detection exactly what crosses its unit arc.
    into = np.bincount(g.head, weights=flow, minlength=g.n_nodes)
    assert np.array_equal(into[2::2], flow[:n])
    assert flow[-1] == flow[n : 2 * n].sum() == flow[2 * n : 3 * n].sum()


def test_clarabel_fractional_point_is_repaired():
    # Integer costs with no tie-break: many equal optima, where an interior point is fractional.
    network = random_network(7, n=24, density=0.3, tie_break=False)
    exact = solve_flow(network, "ortools")
    sol = solve_flow(network, "clarabel")
    check_flow(network, sol.flow)
    assert sol.objective_int == exact.objective_int
    assert sol.n_fractional > 0 and sol.repaired
    assert sol.lp_objective == pytest.approx(exact.objective, rel=1e-6)


@pytest.mark.parametrize("name", BACKENDS)
def test_empty_networks(name):
    empty = Network(2, *(np.zeros(0, dtype=np.int64) for _ in range(3)), np.zeros(0), np.zeros(0))
    assert solve_flow(empty, name).flow.size == 0
    sensors, detections, _ = make_scene(0)
    g = build_graph(detections.iloc[:0], Layout.from_frame(sensors))
    sol = solve_flow(g, name)
    assert sol.n_tracks == 0 and sol.objective == 0.0


def test_check_flow_rejects_broken_flows():
    network = random_network(1)
    flow = solve_flow(network).flow
    check_flow(network, flow)
    used = int(np.flatnonzero(flow[:-1])[0])
    broken = flow.copy()
    broken[used] -= 1
    with pytest.raises(SolverError, match="conserved"):
        check_flow(network, broken)
    over = flow.copy()
    over[-1] = network.capacity[-1] + 1
    with pytest.raises(SolverError, match="outside"):
        check_flow(network, over)
    with pytest.raises(SolverError, match="integral"):
        check_flow(network, flow + 0.5)


def test_registry_lookup_and_missing_backend(monkeypatch):
    assert isinstance(solvers.get_solver(), solvers.OrToolsSolver)
    with pytest.raises(ValueError, match="unknown solver"):
        solvers.get_solver("cplex")
    monkeypatch.setattr(solvers.OrToolsSolver, "MODULE", "no_such_module_here")
    assert "ortools" not in solvers.installed_solvers()
    assert isinstance(solvers.get_solver(), solvers.NetworkxSolver)
    with pytest.raises(SolverError, match="needs"):
        solvers.get_solver("ortools")


def test_overflowing_costs_are_refused():
    network = random_network(0)
    huge = Network(
        network.n_nodes,
        network.tail,
        network.head,
        network.capacity,
        network.cost,
        network.cost_int * 10**9,
    )
    with pytest.raises(SolverError, match="too large"):
        solve_flow(huge)
