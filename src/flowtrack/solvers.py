"""Min-cost circulation solvers behind one registry, all returning the same optimum.

Each backend is a small class in the style of cvxpy's solver layer: a ``NAME``, capability
flags, an ``is_installed()`` probe that imports nothing, and ``solve(network)``. The optional
solver libraries are imported only inside ``solve``, so a missing one never breaks
``import flowtrack``. :data:`SOLVERS` lists the backends in preference order.

A *network* is any object with the attributes of :class:`Network` (``n_nodes`` and per-edge
``tail``, ``head``, ``capacity``, ``cost`` in nats, ``cost_int`` minimised), e.g.
:class:`flowtrack.graph.FlowGraph`. Every node's supply is
zero: the problem is a min-cost *circulation*, so the number of tracks is part of the
optimum. Every backend minimises the same ``cost_int``, so wherever the integer optimum is
unique (which the tie-breaking hash of :func:`flowtrack.graph.integer_costs` makes almost
certain) they return the same flow, not only the same cost. :func:`objective` prices a flow.

Notes
-----
- networkx ``network_simplex`` can cycle forever on float weights (networkx #2076, #3480,
  #4641), hence integer costs, passed as Python ints so that its sums cannot overflow (#5281).
- OR-Tools' cost scaling multiplies costs by about the number of nodes; :func:`solve_flow`
  refuses a network where that could overflow int64.
- The LP backends minimise ``cost_int / 2¹⁶`` (milli-nats, the tie-break a fraction of a
  unit, well above the solvers' 1e-7 tolerances). The single-commodity problem is totally
  unimodular, so a simplex vertex (HiGHS) is integral. An interior-point solution
  (Clarabel) lies inside the optimal face when optima tie and is fractional there: the
  backend then keeps the edges with flow > 1e-4 and solves the exact integer problem on that
  support, which contains an integral optimum, and reports it (``repaired``).
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import scipy.sparse as sp

INTEGRALITY_TOL = 1e-6
"""An LP flow within this of an integer is that integer."""

SUPPORT_TOL = 1e-4
"""Edges an interior-point solution uses more than this are kept for the integral repair."""

LP_COST_UNIT = 1 << 16
"""The LP backends minimise ``cost_int / LP_COST_UNIT``."""


class SolverError(RuntimeError):
    """A solver failed, or returned a flow that breaks the circulation's constraints."""


@dataclass(frozen=True)
class FlowSolution:
    """An integral circulation and how it was found.

    Attributes
    ----------
    flow : int32 array (n_edges,)
        Units on each edge.
    objective : float
        ``Σ flow · cost``, nats (the negated log-likelihood ratio of the tracks).
    objective_int : int
        ``Σ flow · cost_int``, what the solver minimised.
    solver : str
        Backend name.
    solve_time_s : float
        Wall time inside the backend (building its model included), s.
    lp_objective : float or None
        LP backends: the relaxation's optimum, nats.
    n_fractional : int
        LP backends: edges whose LP flow was not integral.
    repaired : bool
        Whether the integral flow came from the repair on the LP's support.
    """

    flow: np.ndarray
    objective: float
    objective_int: int
    solver: str
    solve_time_s: float
    lp_objective: float | None = None
    n_fractional: int = 0
    repaired: bool = False

    @property
    def n_tracks(self) -> int:
        """Units on the return arc (the last edge): the number of tracks."""
        return int(self.flow[-1]) if self.flow.size else 0


def check_flow(network, flow: np.ndarray) -> None:
    """Raise :class:`SolverError` unless ``flow`` is an integral feasible circulation.

    Checks integrality, ``0 ≤ flow ≤ capacity`` and conservation at every node.
    """
    flow = np.asarray(flow)
    if flow.shape != np.shape(network.tail):
        raise SolverError(f"flow has shape {flow.shape}, network has {np.size(network.tail)}")
    if not np.all(flow == np.round(flow)):
        raise SolverError("flow is not integral")
    if np.any(flow < 0) or np.any(flow > network.capacity):
        bad = int(np.flatnonzero((flow < 0) | (flow > network.capacity))[0])
        raise SolverError(f"edge {bad} carries {flow[bad]} outside [0, {network.capacity[bad]}]")
    n = network.n_nodes
    balance = np.bincount(network.head, weights=flow, minlength=n) - np.bincount(
        network.tail, weights=flow, minlength=n
    )
    if np.any(balance != 0):
        raise SolverError(f"flow is not conserved at node {int(np.flatnonzero(balance)[0])}")


def objective(network, flow: np.ndarray) -> tuple[float, int]:
    """Total cost of an integral ``flow`` on ``network`` (anything with ``cost`` and
    ``cost_int`` per edge, e.g. a :class:`flowtrack.graph.FlowGraph`).

    Returns
    -------
    float
        In the costs' units (nats for the flow graph).
    int
        In integer units (``cost_int``), exactly.

    Notes
    -----
    The float total is a NumPy sum of products, not ``np.dot``: a BLAS dot product over a
    window's edges with flow (10,000 and more) wakes OpenBLAS's threads, which then spin on
    the other core. With ``np.dot`` here a single-job run of
    ``benchmarks/bench_windows.py``'s hour used 1.46–1.49× its wall time in CPU
    (``bench_windows_repeat_5da680a.json``), 1.00× without, CPU time taken from a second
    job. The LP backends keep ``np.dot`` over all edges: their solves take seconds.
    """
    used = np.flatnonzero(flow)
    cost, units = network.cost_int[used].astype(np.int64), flow[used].astype(np.int64)
    bound = int(np.abs(cost).max(initial=0)) * int(np.abs(units).max(initial=0)) * used.size
    if bound < 2**62:
        cost_int = int(np.dot(cost, units))  # cannot overflow
    else:
        cost_int = sum(int(c) * int(f) for c, f in zip(cost, units, strict=True))
    return float(np.sum(flow[used] * network.cost[used])), cost_int


@dataclass(frozen=True)
class Network:
    """A min-cost circulation problem as plain arrays (what every backend accepts).

    ``n_nodes``; per edge ``tail``, ``head`` (node ids), ``capacity`` (integers ≥ 0),
    ``cost`` (nats) and ``cost_int`` (int64, minimised).
    """

    n_nodes: int
    tail: np.ndarray
    head: np.ndarray
    capacity: np.ndarray
    cost: np.ndarray
    cost_int: np.ndarray

    @classmethod
    def subset(cls, network, keep: np.ndarray) -> Network:
        """The edges ``keep`` of any network, on the same nodes."""
        return cls(
            network.n_nodes,
            network.tail[keep],
            network.head[keep],
            network.capacity[keep],
            network.cost[keep],
            network.cost_int[keep],
        )


class Solver:
    """A min-cost circulation backend.

    Class attributes: ``NAME``; ``MODULE`` (the import that must be available);
    ``INTEGRAL`` (returns an integral flow by construction); ``LP`` (solves the LP
    relaxation). Subclasses implement :meth:`_flow`.
    """

    NAME: ClassVar[str]
    MODULE: ClassVar[str]
    INTEGRAL: ClassVar[bool] = True
    LP: ClassVar[bool] = False

    @classmethod
    def is_installed(cls) -> bool:
        """Whether the backend's library can be imported (without importing it)."""
        return importlib.util.find_spec(cls.MODULE) is not None

    def solve(self, network) -> FlowSolution:
        """Solve the min-cost circulation on ``network``; the flow is checked before return."""
        start = time.perf_counter()
        flow, extra = self._flow(network)
        flow = np.asarray(flow, dtype=np.int32)
        check_flow(network, flow)
        total, total_int = objective(network, flow)
        return FlowSolution(
            flow=flow,
            objective=total,
            objective_int=total_int,
            solver=self.NAME,
            solve_time_s=time.perf_counter() - start,
            **extra,
        )

    def _flow(self, network) -> tuple[np.ndarray, dict]:
        raise NotImplementedError


class OrToolsSolver(Solver):
    """OR-Tools ``SimpleMinCostFlow`` (cost-scaling push-relabel): the fast default."""

    NAME = "ortools"
    MODULE = "ortools"

    def _flow(self, network):
        from ortools.graph.python import min_cost_flow

        if np.size(network.tail) == 0:
            return np.zeros(0, dtype=np.int64), {}
        mcf = min_cost_flow.SimpleMinCostFlow()
        arcs = mcf.add_arcs_with_capacity_and_unit_cost(
            np.asarray(network.tail, dtype=np.int32),
            np.asarray(network.head, dtype=np.int32),
            np.asarray(network.capacity, dtype=np.int64),
            np.asarray(network.cost_int, dtype=np.int64),
        )
        status = mcf.solve()
        if status != mcf.OPTIMAL:
            raise SolverError(f"OR-Tools min-cost flow: status {status}")
        return mcf.flows(arcs), {}


class NetworkxSolver(Solver):
    """networkx ``network_simplex``: the readable pure-Python reference (slow)."""

    NAME = "networkx"
    MODULE = "networkx"

    def _flow(self, network):
        import networkx as nx

        graph = nx.MultiDiGraph()
        graph.add_nodes_from(range(network.n_nodes))
        graph.add_edges_from(
            (int(u), int(v), e, {"capacity": int(c), "weight": int(w)})
            for e, (u, v, c, w) in enumerate(
                zip(network.tail, network.head, network.capacity, network.cost_int, strict=True)
            )
        )
        _, flow_dict = nx.network_simplex(graph)
        flow = np.zeros(np.size(network.tail), dtype=np.int64)
        for targets in flow_dict.values():
            for keyed in targets.values():
                for e, f in keyed.items():
                    flow[e] = f
        return flow, {}


class _CvxpySolver(Solver):
    """The LP relaxation through cvxpy; ``CVXPY_NAME`` picks cvxpy's solver."""

    MODULE = "cvxpy"
    LP = True
    CVXPY_NAME: ClassVar[str]
    OPTIONS: ClassVar[dict] = {}

    @classmethod
    def is_installed(cls) -> bool:
        if not super().is_installed():
            return False
        import cvxpy

        return cls.CVXPY_NAME in cvxpy.installed_solvers()

    def _flow(self, network):
        import cvxpy as cp

        n_edges = np.size(network.tail)
        if n_edges == 0:
            return np.zeros(0, dtype=np.int64), {"lp_objective": 0.0}
        edges = np.arange(n_edges)
        incidence = sp.csr_matrix(
            (
                np.concatenate([np.ones(n_edges), -np.ones(n_edges)]),
                (np.concatenate([network.head, network.tail]), np.concatenate([edges, edges])),
            ),
            shape=(network.n_nodes, n_edges),
        )
        c = np.asarray(network.cost_int, dtype=float) / LP_COST_UNIT
        x = cp.Variable(n_edges)
        problem = cp.Problem(
            cp.Minimize(c @ x),
            [incidence @ x == 0, x >= 0, x <= np.asarray(network.capacity, dtype=float)],
        )
        problem.solve(solver=self.CVXPY_NAME, **self.OPTIONS)
        if problem.status != cp.OPTIMAL:
            raise SolverError(f"cvxpy {self.CVXPY_NAME}: status {problem.status}")
        value = np.asarray(x.value, dtype=float)
        lp_objective = float(np.dot(value, network.cost))
        rounded = np.round(value)
        fractional = np.abs(value - rounded) > INTEGRALITY_TOL
        extra = {"lp_objective": lp_objective, "n_fractional": int(fractional.sum())}
        if not fractional.any():
            return rounded, extra
        keep = np.flatnonzero(value > SUPPORT_TOL)
        exact = next(s for s in SOLVERS.values() if not s.LP and s.is_installed())()
        flow = np.zeros(n_edges, dtype=np.int64)
        flow[keep] = exact._flow(Network.subset(network, keep))[0]
        return flow, {**extra, "repaired": True}


class HighsSolver(_CvxpySolver):
    """The LP through cvxpy and HiGHS (dual simplex: a vertex, hence integral)."""

    NAME = "highs"
    CVXPY_NAME = "HIGHS"
    OPTIONS: ClassVar[dict] = {"highs_options": {"solver": "simplex", "output_flag": False}}


class ClarabelSolver(_CvxpySolver):
    """The LP through cvxpy and Clarabel (interior point; repaired when fractional)."""

    NAME = "clarabel"
    CVXPY_NAME = "CLARABEL"


SOLVERS: dict[str, type[Solver]] = {
    s.NAME: s for s in (OrToolsSolver, NetworkxSolver, HighsSolver, ClarabelSolver)
}
"""Every backend, in preference order."""


def installed_solvers() -> list[str]:
    """Names of the backends whose library is importable, in preference order."""
    return [name for name, cls in SOLVERS.items() if cls.is_installed()]


def get_solver(name: str | None = None) -> Solver:
    """The backend ``name``, or the first installed one when ``name`` is ``None``."""
    if name is None:
        # The first one that is there; probing stops there (the LP backends' probe imports
        # cvxpy, which takes seconds).
        name = next((n for n, backend in SOLVERS.items() if backend.is_installed()), None)
        if name is None:
            raise SolverError("no min-cost flow solver is installed")
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; choose from {', '.join(SOLVERS)}")
    if not SOLVERS[name].is_installed():
        raise SolverError(f"solver {name!r} needs the {SOLVERS[name].MODULE!r} package")
    return SOLVERS[name]()


def solve_flow(network, solver: str | None = None) -> FlowSolution:
    """Min-cost circulation of ``network`` with the backend ``solver`` (default: preferred).

    Raises
    ------
    SolverError
        When integer costs times the node count could overflow int64, when the backend
        fails, or when its flow breaks a constraint.
    """
    cost_int = np.asarray(network.cost_int)
    if cost_int.size and int(np.abs(cost_int).max()) * (network.n_nodes + 1) >= 2**62:
        raise SolverError("integer costs too large for int64 cost scaling; lower the scale")
    return get_solver(solver).solve(network)
