r"""Sliding time windows: the global tracker on recordings of any length.

One min-cost circulation over an hour of a road (a million detections) needs gigabytes and
grows superlinearly; a window of a minute is solved in tens of milliseconds. The windowed
tracker solves windows in time order, each once with :func:`flowtrack.flow.solve_passes`,
and keeps what one decides as the next one's starting point. That is a *sweep* over the
grid; the tracker makes several.

Sweeps. The passes of :class:`flowtrack.flow.FlowTracker` are sweeps here: the first
costs every window's links from the bare detections. Each further sweep costs them from
the previous sweep's tracks over *all* the data: one
:class:`flowtrack.predictors.TrackPredictor`, whose state at a detection does not depend on
where the windows fall, except through the previous sweep's labels. The last sweep ends
every window with the tail exchanges and the satellites; the others keep only the chains.
A first version ran the passes inside each window instead, each re-costed from that
window's own previous pass. There, a window's end cut the tracks every pass read, and the
passes moved the result with the grid: 0.83 % of the assignments on the 10 min ``stopgo``
case against 0.12 % with one pass. With sweeps it was 0.29 %, and a windowed run of the
10-min case 0.44 % away from one window over everything, against 0.90 % before
(``benchmarks/bench_windows.py`` then; without following).
IDF1 was unchanged within noise (``benchmarks/bench_accuracy.py``, without following): on
``stopgo``, 0.817 against 0.822 on seeds 1–3 and 0.857 against 0.854 on seeds 4–7;
``free`` and ``dense`` the same to 1e-4. The time was about the same (the hour's default
run, once each back to back: 104.9 s against 102.9 s, commands in ``benchmarks/README.md``):
no window reuses the links of an earlier pass, but no window builds two track predictors
either.

Keeping. A sweep costed from the previous sweep's tracks favours their links by
``LinkModel.keep_nats`` (0.5 nats; :func:`flowtrack.graph.successor`), except the sweep
costed from the clock sweep's, decided on the uncorrected times. Each sweep decides near-ties
anew, and where a window's edges fall decides some of them, so without it the sweeps added
the grid's noise up: on the test's small case over simulator seeds 1–10, moving the grid by
half a window changed 0.47 % of the assignments on average, four seeds over 0.5 %; with
it 0.35 %, one seed over (the keep release's runs; with the sensors measured again, below,
0.37 %, two over: ``bench_windows_shift_small10.json``). Accuracy stays within the
seeds' spread (``benchmarks/README.md``, "Keeping the previous sweep's links"). Kept from
the clock sweep too, the links gave 0.27 % there, but ``free`` lost 0.0008 IDF1 (ad hoc).

Clocks. A sensor's clock offset belongs to the sensor, not to a window: it changes only at
the sensor's NTP polls, minutes apart; estimated per window from a minute of tracks it is
noisy, and it moves with the grid. So the first sweep runs on the true times, from whose
tracks every sensor's offset is estimated over all the data, followed in time where it moves
(:func:`flowtrack.clocks.estimate_offsets`); the other sweeps run on corrected times, the
second costed from the first's tracks. The first sweep is thus both the clock sweep and
the re-weighting's first. Until commit 35ddec9 a sweep on corrected times from the bare
detections came between them; it changed 1.2 % of the hour's detections. Without it the
hour took a fifth less time in that commit's run (2.5× one sweep's time against 3.1×; a
sixth in a back-to-back run of the fit, 73.7 s against 88.6 s), with the same IDF1,
0.9947, and mean IDF1 within the seeds' spread elsewhere: ``stopgo`` 0.8449 against 0.8452
on seeds 1–3 and 0.8910 against 0.8931 on seeds 4–7, ``free`` the same, ``dense`` 0.9951
against 0.9946, NGSIM's cases within 0.0022 (``benchmarks/bench_accuracy.py``,
``bench_ngsim.py``); the grid shift on the 10-min case was 0.47 % against 0.42 %. Measured
when the clock sweep was introduced: the grid shift on the 10 min ``stopgo`` case went from
2.7 % to 0.8 % of the assignments, in about the same time (the windowed fit, 25.8 s and
25.7 s; ``benchmarks/bench_windows.py``); IDF1 on ``stopgo`` from 0.798 to 0.804, on
``dense`` from 0.986 to 0.984 (``benchmarks/bench_accuracy.py``). That sweep attaches no
satellites (only its chains feed the estimate): when it stopped, the hour took 76.3 s
against 83.6 s; of the 257 flow runs in the accuracy benchmarks' JSON files, 214 score the
same IDF1 as at commit 460b22f to the last digit, and the means move by at most 0.0009 at
the default clock faults, 0.003 with 100–200 ms of clock spread.

Measured again. The clock sweep's tracks break wherever two neighbours' clocks disagree by
much, so they measure such clocks poorly: with 200 ms of clock spread too poorly to track on.
Every sweep on corrected times but the last therefore estimates the clocks (and gains) again,
from the raw times and its own chains, and the next sweep reads times corrected by that
estimate (``recalibrate``; its predictor takes nothing over from the previous one, whose
times have moved). In the factor sweep (``benchmarks/bench_sweep.py``, 3 min, two seeds) this
took IDF1 at 200 ms of clock spread from 0.582 to 0.872 and at 100 ms from 0.986 to 0.992,
and moved no other level by more than 0.001; on the benchmark hour it cost 5–9 s of about
70 in the recalibration release's run (the calibration, and the predictor built from
nothing), and the estimate has since become twice as fast (2.0–2.3 s against 4.0–4.6 s,
``benchmarks/bench_calibration.py``).

Gains. A sensor's strength gain belongs to the sensor too: the first sweep's chains also give
every sensor's gain over all the data (:func:`flowtrack.gains.estimate_gains`), removed from
the log strengths the other sweeps read (``calibrate_gains``), and are measured again with
the clocks.

Windows
-------
Window ``k`` spans ``[s_k, s_k + window_s]`` with ``s_k = origin + k (window_s − overlap_s)``
(:func:`window_grid`); consecutive windows overlap by ``overlap_s``. Defaults: 60 s windows,
20 s overlap. The grid's first window contains the data's first detection, the last one
its last detection. Windows with no detection within a window length of them (a gap in the
data, a quiet night) have nothing to decide and are left out of the grid (the others keep
their times, numbered in order without them): a gap of any length costs nothing.

Commit. Window ``k`` commits its decisions up to the middle of its overlap with the next,
``c_k = s_k + window_s − overlap_s / 2``; the last window commits everything. What it decides
after ``c_k`` is only look-ahead: it is decided again, with more data, by the next window.
Committing fixes which track each detection with ``t_on ≤ c_k`` belongs to (as a chain
member or a satellite), or that it is false; a link to a later detection is never
committed. A track's committed chain is the prefix of its chain (in the road's
``(x, line)`` order) whose detections all have ``t_on ≤ c_k``: a zero-length hop between
two lines of one cross-section may go back in time by a few timing sigmas, and a detection
stays open until the one before it in its chain is committed. A satellite is committed
with its track's identity.

Look-ahead. Stopped vehicles leave no detections, and which of a queue's vehicles restarts
first decides the links of the whole queue: where a carried track waits in a queue (the
local speed at its head below :data:`QUEUE_SPEED_MPS`), the window ends a whole window
length after its commit time, ``c_k + window_s``, not the grid's ``c_k + overlap_s / 2``.
Elsewhere the grid's end stands.

Carry. Every committed track is carried forward by its *head*, its last committed chain
detection: the next window's graph holds the heads and the detections not committed yet,
and nothing else. A head must go on or exit (:func:`flowtrack.graph.build_graph`
``carried=``): no entry into it, no link into it, its exit at the usual cost. A head whose
track exits in one window is offered again to the next, until it is too old to reach any
open detection (the largest feasible travel time out of its sensor, ``dx / v_min``), so
that stopped traffic is never cut by the windows themselves. Carried tracks keep their
identity; new tracks get new ones.

Neighbours. What a window's scores read reaches beyond its nodes
(:class:`flowtrack.flow.Context`): where a window predicts from its own tracks (the tail
exchanges and the satellites of the last sweep), a carried track's state comes from its last
:data:`HISTORY` committed chain detections; the null densities and the satellites of a
detection involve hosts up to :func:`flowtrack.satellites.reach_s` away in time (over a
minute for a stopped truck's far-line reading), so the decided detections before the window
and the open ones after it within that reach are read too, though they are no nodes.

Entries and exits. Every detection's entry is priced against the *data's* start, not the
window's: a vehicle already on the road at a window's start is a carried track, so a cheap
start at ``s_k`` would only invite breaking carried tracks at the window edge. Exits are
priced against the window's end (the data's end for the last window).

Consequences. A window covering all the data is :class:`flowtrack.flow.FlowTracker`,
label for label (tested). The speed prior (:func:`flowtrack.features.local_speed`) is taken
once over all the data, so a detection's links are priced alike in every window and on
every grid. How much moving the grid changes is measured by
``benchmarks/bench_windows.py`` (the 10 min ``stopgo`` case) and held by
``tests/test_windows.py`` (a 5 min one): the issue's 0.5 %, with one sweep and with three,
following or not. The sweeps do not converge: on the test's case 19 % and then 15 % of
the detections change track from one sweep to the next (16 % and 10 % without following;
``sweeps_``; the command is in the README), so a fourth sweep changes the result again;
in the keep release's runs it gained a little on ``stopgo`` (IDF1 0.8634 against 0.8602,
0.9111 against 0.9056 on seeds 4–7; 0.9954 / 0.9958 against 0.9964 / 0.9953 on ``free`` /
``dense``, variant ``flow-4pass`` in ``bench_accuracy_passes.json`` and
``bench_accuracy_heldout_4pass.json``).
Predicting slow vehicles from their leaders' tracks (``LinkModel.follow_speed_mps``, on by
default) ties a queue's tracks together, so a track that differs between two grids changes
its followers' costs in the next sweep: the test's case's shift is 0.28 % with it and 0.27 %
without, the 10-min case's 0.38 % with it (``bench_windows_shift.json``; 0.31 % either way
in the keep release, ``bench_windows_shift_no_follow.json``). Small cases move more in
general: the test's 5-min case with four other simulator seeds moves 0.16–0.69 % without
following, 0.27–1.07 % with it (``bench_windows_shift.json``; seeds 1–10:
``bench_windows_shift_small10.json``); in the keep release 0.26 % and 0.29 % on the test's
case, 0.10–0.54 % and 0.25–1.04 % on the others. Before the sweeps kept the previous
sweep's links (*Keeping*) these were 0.44 % and 0.28 %
on the test's case, 0.32 % on the 10-min one, 0.43–0.99 % and 0.25–0.47 % on the five seeds;
before windows behind a queue looked a whole window ahead (:func:`_window_end`), 0.67 % and
0.32 %, 0.45 %, 0.67–2.06 % and 0.32–1.85 % (``bench_windows.json``,
``bench_windows_shift_small.json``).

Parallel windows. With ``n_jobs = 2`` a forked worker solves the second half of the grid
speculatively, starting with nothing carried, while this process solves the first half. The
second half is then solved again in order from the true state until the *open state* — the
heads, their recent chains, the detections left open, and the partition of the chain
detections decided within the satellites' reach — equals the worker's at the same commit
time; from there on every later window's input, hence its decision, is the same, and the
worker's labels are taken over with their identities mapped. This process starts that repair
while the worker still runs, and the worker's half is :data:`REPAIR_WINDOWS` windows longer,
so that both finish together (on the benchmark hour this process then solved 47–48 of the
last sweep's 90 windows, against 49 when it repaired only after the worker). Every sweep is run
so; the worker inherits the sweep's track predictor with the problem. The result is
identical to the sequential run's (tested). Where the worker fails (a fork refused, the
worker killed or raising), a ``RuntimeWarning`` says so, this process solves its half and
the later sweeps run in one process (tested). That covers a worker's failure, not everything
two processes risk: they need about twice the memory (summed peaks 1.8 GiB on the benchmark
hour against 0.94 GiB), the out-of-memory killer may end this process instead, and a worker
that hangs is waited for. ``flowtrack solve`` runs two jobs where :func:`available_jobs`
finds two CPUs and the memory for them; on the benchmark hour they take 0.6–0.7 of one job's
time (``benchmarks/README.md``).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from flowtrack import calibration, clocks, costs, satellites
from flowtrack._arrays import ragged_arange
from flowtrack.costs import LinkModel
from flowtrack.features import detection_features, local_speed
from flowtrack.flow import Context, Rows, solve_passes, track_changes
from flowtrack.graph import sensor_pairs
from flowtrack.layout import Layout
from flowtrack.predictors import TrackPredictor

WINDOW_S = 60.0
"""Default window length, s."""

OVERLAP_S = 20.0
"""Default overlap of consecutive windows, s (half of it is look-ahead after the commit;
behind a queue a window looks a whole window ahead, :func:`_window_end`)."""


TWO_JOBS_BYTES_PER_DETECTION = 2560
"""Memory (bytes per detection) that :func:`available_jobs` asks to be free for two jobs,
once the detections are read. On the benchmark hour's 792,735 detections this process held
333 MiB after reading them and peaked at 938 MiB with one job, 0.8 KiB a detection more
(``benchmarks/README.md``, "Two sweeps, two jobs", has the command); the two processes'
peaks summed to 1,789–1,873 MiB against 943–951 MiB (``bench_windows.json``), so a second
job adds 1.1–1.2 KiB a detection. 1.9–2.0 KiB in all; 2.5 KiB leaves a quarter as margin.
A GUESS beyond that hour."""


def available_jobs(n_detections: int = 0) -> int:
    """Processes :class:`WindowedFlowTracker` can usefully run here (its ``n_jobs``): 2 on
    Linux where this process may run on two CPUs or more and, for ``n_detections``
    detections, the memory available (:func:`memory_available`) holds
    :data:`TWO_JOBS_BYTES_PER_DETECTION` each; else 1.

    The CLI's default; the estimator's own stays 1, as a library call may already run
    beside other work. The result does not depend on it. Linux only: the worker is forked,
    and on macOS a forked process may crash in the system's libraries (Python's
    :mod:`multiprocessing` documentation), so there two jobs are left to an explicit
    ``n_jobs = 2``. CPU quotas (a container's ``--cpus``) are not seen: the affinity mask is.
    """
    if not sys.platform.startswith("linux") or "fork" not in mp.get_all_start_methods():
        return 1
    if len(os.sched_getaffinity(0)) < 2:
        return 1
    return 2 if memory_available() >= TWO_JOBS_BYTES_PER_DETECTION * n_detections else 1


def memory_available() -> float:
    """Bytes the system can still give without swapping: ``MemAvailable`` of
    ``/proc/meminfo``, or less if a cgroup v2 limit (a container's ``--memory``) leaves less;
    ``inf`` where neither can be read."""
    available = math.inf
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    available = float(line.split()[1]) * 1024.0
    except (OSError, ValueError, IndexError):
        pass
    try:
        with (
            open("/sys/fs/cgroup/memory.max") as limit,
            open("/sys/fs/cgroup/memory.current") as used,
        ):
            cap = limit.read().strip()
            if cap != "max":
                available = min(available, float(cap) - float(used.read()))
    except (OSError, ValueError):
        pass
    return available


def window_grid(
    t_start: float,
    t_end: float,
    window_s: float = WINDOW_S,
    overlap_s: float = OVERLAP_S,
    origin_s: float | None = None,
    times: np.ndarray | None = None,
) -> pd.DataFrame:
    """The windows covering ``[t_start, t_end]`` and their commit times.

    Parameters
    ----------
    t_start, t_end : float
        First and last detection time, s.
    window_s : float
        Window length, s (> 0).
    overlap_s : float
        Overlap of consecutive windows, s (``0 ≤ overlap_s < window_s``).
    origin_s : float, optional
        A window start of the grid, s (its phase); default ``t_start``.
    times : array of float, optional
        The detection times, s. When given, only the windows with a detection between one
        window length before their start and one after their commit time are listed: the
        others have nothing open to decide (a window's open detections lie after the
        previous commit time, less a few timing sigmas, and before its look-ahead end,
        at most one window length after its commit), so a gap of hours or years in the
        data costs nothing.

    Returns
    -------
    DataFrame
        ``start``, ``end`` and ``commit`` (s), one row per window in time order:
        ``start = origin + k (window_s − overlap_s)``, ``end = start + window_s``,
        ``commit = end − overlap_s / 2`` and ``inf`` for the last window. The first window
        is the last one starting at or before ``t_start``; the last is the first ending at
        or after ``t_end``.
    """
    window_s, overlap_s = float(window_s), float(overlap_s)
    if not window_s > 0:
        raise ValueError(f"window_s must be positive, got {window_s}")
    if not 0 <= overlap_s < window_s:
        raise ValueError(f"overlap_s must be in [0, window_s), got {overlap_s}")
    origin = float(t_start if origin_s is None else origin_s)
    stride = window_s - overlap_s
    if not abs(t_end - origin) / stride + abs(t_start - origin) / stride < 2.0**52:
        raise ValueError(
            f"times {t_start:g} to {t_end:g} s (origin {origin:g} s) are too far apart for "
            f"windows of {stride:g} s stride"
        )
    first = int(np.floor((t_start - origin) / stride))
    last = max(int(np.ceil((t_end - origin - window_s) / stride)), first)
    if times is None or np.size(times) == 0:
        k = np.arange(first, last + 1)
    else:
        # Window k is listed when a detection t has start_k − window_s ≤ t ≤ commit_k +
        # window_s. Each detection's k form an interval, in time order ordered alike:
        # the runs of overlapping or touching intervals are the listed windows.
        t = np.sort(np.asarray(times, dtype=float))
        lo = np.ceil((t - origin - 2 * window_s + 0.5 * overlap_s) / stride)
        hi = np.floor((t - origin + window_s) / stride)
        lo = np.clip(lo, first, last).astype(np.int64)
        hi = np.clip(hi, first, last).astype(np.int64)
        run = np.flatnonzero(np.r_[True, lo[1:] > hi[:-1] + 1])
        ends = hi[np.r_[run[1:] - 1, t.size - 1]]
        k = ragged_arange(lo[run], ends - lo[run] + 1)
    start = origin + stride * k
    end = start + window_s
    commit = end - 0.5 * overlap_s
    commit[-1] = np.inf
    return pd.DataFrame({"start": start, "end": end, "commit": commit})


def assignment_changes(
    labels_a: np.ndarray,
    labels_b: np.ndarray,
    t_on: np.ndarray,
    satellite_a: np.ndarray | None = None,
    satellite_b: np.ndarray | None = None,
) -> float:
    """Share of detections assigned differently by two labellings of the same detections.

    A chain detection's assignment is what precedes it in its track's chain — the previous
    chain detection of the same label in ``(t_on, row)`` order, "first of a track", or
    "false" for a negative label — so the measure ignores how the tracks are numbered and
    counts a cut or a joined track once, at the detection where it happens. A satellite's
    (:mod:`flowtrack.satellites`) assignment is the track it hangs on, named by its first
    chain detection.

    Parameters
    ----------
    labels_a, labels_b : int arrays (n,)
        Track labels, negative for false detections.
    t_on : float array (n,)
        Detection times, s.
    satellite_a, satellite_b : bool arrays (n,), optional
        Detections attached beside their track's chain; none if omitted.

    Returns
    -------
    float
        Changed share in ``[0, 1]`` (0 for no detections).
    """
    t_on = np.asarray(t_on, dtype=float)

    def assignment(labels: np.ndarray, satellite) -> np.ndarray:
        labels = np.asarray(labels, dtype=np.int64)
        satellite = np.zeros(labels.size, bool) if satellite is None else np.asarray(satellite)
        out = np.full(labels.size, -2, dtype=np.int64)  # -2: false, -1: first of a track
        rows = np.flatnonzero((labels >= 0) & ~satellite)
        rows = rows[np.lexsort((rows, t_on[rows], labels[rows]))]
        same = labels[rows][1:] == labels[rows][:-1]
        out[rows] = -1
        out[rows[1:][same]] = rows[:-1][same]
        # A track is named by its first chain detection (its first member if it has none).
        named = np.flatnonzero(labels >= 0)
        named = np.concatenate([rows[np.r_[True, ~same][: rows.size]], named])
        name = np.full(int(labels.max(initial=-1)) + 1, -1, dtype=np.int64)
        name[labels[named[::-1]]] = named[::-1]
        sat = np.flatnonzero(satellite & (labels >= 0))
        out[sat] = -3 - name[labels[sat]]
        return out

    if t_on.size == 0:
        return 0.0
    return float(np.mean(assignment(labels_a, satellite_a) != assignment(labels_b, satellite_b)))


# --------------------------------------------------------------------------- the sequence


@dataclass
class _Problem:
    """Everything the windows share: features sorted by time and the fixed link settings."""

    features: pd.DataFrame
    layout: Layout
    model: LinkModel
    solver: str | None
    max_skip: int
    predictor: TrackPredictor | None  # what the links are costed from; None: bare detections
    finish: bool  # whether the windows end with the tail exchanges and the satellites
    exchanges: bool
    speed: np.ndarray  # local speed of every detection, m/s
    t: np.ndarray  # t_on of every detection, s
    t_sorted: np.ndarray  # t_on in time order
    by_time: np.ndarray  # detection indices in time order
    rank: np.ndarray  # (x, line) rank of each detection's sensor
    reach_s: np.ndarray  # per detection: the longest feasible link out of its sensor, s
    satellite_s: np.ndarray  # per detection: how far in time its satellites may lie, s
    window_s: float
    stride_s: float  # window_s - overlap_s
    max_satellite_s: float
    span: tuple[float, float]  # first and last t_on
    grid: pd.DataFrame


@dataclass
class _State:
    """What is decided: labels of committed detections and the tracks carried forward."""

    labels: np.ndarray  # global track id per detection, −1 false or undecided
    committed: np.ndarray  # bool per detection
    satellite: np.ndarray  # bool per detection: attached beside its track's chain
    when: np.ndarray  # window that committed each detection, −1 not yet
    heads: np.ndarray  # detection indices of the heads, sorted
    recent: np.ndarray  # (track ids, HISTORY): a track's last committed chain detections
    first_open: int  # position in time order before which everything is committed
    next_id: int

    def open_state(self, p: _Problem, commit: float) -> tuple:
        """What the next windows see of the past, identity-free: the heads, their tracks'
        recent chain detections, the detections up to ``commit`` left open (behind a later
        detection of their own track), the chain detections decided shortly before
        ``commit`` with each one's first such detection of its track (the satellites' and
        the null densities' reach), and the next track id."""
        stop = int(np.searchsorted(p.t_sorted, commit, side="right"))
        rows = p.by_time[self.first_open : stop]
        left = np.sort(rows[~self.committed[rows]])
        since = commit - p.stride_s - p.max_satellite_s
        near = p.by_time[int(np.searchsorted(p.t_sorted, since, side="left")) : stop]
        near = np.sort(near[self.committed[near] & (self.chain_labels()[near] >= 0)])
        _, first, inverse = np.unique(self.labels[near], return_index=True, return_inverse=True)
        heads = self.heads.copy()
        return (
            heads,
            self.recent[self.labels[heads]],
            left,
            near,
            near[first][inverse],
            self.next_id,
        )

    def chain_labels(self) -> np.ndarray:
        """``labels`` with the satellites left out (what track states are made from)."""
        return np.where(self.satellite, -1, self.labels)


QUEUE_SPEED_MPS = 5.0
"""Local speed (m/s) below which a carried track's head is in a queue, and its window looks a
whole window length past its commit time (:func:`_window_end`)."""

HISTORY = 8
"""Committed chain detections of a carried track from which a window predicts its state: enough
for the Kalman speed to forget its prior, the occupancy mean, the last strength on each line
and the lane filter (:class:`flowtrack.predictors.TrackPredictor`)."""


def _problem(features, layout, model, solver, max_skip, window_s, overlap_s, origin_s, exchanges):
    t = features["t_on"].to_numpy(dtype=float)
    by_time = np.argsort(t, kind="stable")
    sensor = features["sensor"].to_numpy()
    pairs = sensor_pairs(layout, max_skip)
    a = pairs["a"].to_numpy()
    dx = layout.x_m[pairs["b"].to_numpy()] - layout.x_m[a]
    reach = np.full(layout.n_sensors, -np.inf)
    np.maximum.at(reach, a, costs.travel_time_bounds(model, dx)[1])
    order = np.lexsort((layout.line, layout.x_m))
    sensor_rank = np.empty(layout.n_sensors, dtype=np.int64)
    sensor_rank[order] = np.arange(layout.n_sensors)
    speed = local_speed(features, v_min_mps=model.v_min_mps, v_max_mps=model.v_max_mps)
    satellite = satellites.reach_s(model, features, layout, speed)
    span = (float(t.min()), float(t.max())) if t.size else (0.0, 0.0)
    return _Problem(
        features=features,
        layout=layout,
        model=model,
        solver=solver,
        max_skip=max_skip,
        predictor=None,
        finish=True,
        exchanges=exchanges,
        speed=speed,
        t=t,
        t_sorted=t[by_time],
        by_time=by_time,
        rank=sensor_rank[sensor],
        reach_s=reach[sensor],
        satellite_s=satellite,
        window_s=float(window_s),
        stride_s=float(window_s) - float(overlap_s),
        max_satellite_s=float(satellite.max(initial=0.0)),
        span=span,
        grid=window_grid(*span, window_s, overlap_s, origin_s, times=t),
    )


def _initial_state(p: _Problem, k: int) -> _State:
    """The state window ``k`` would start from if the data began at its free part.

    Everything before the previous window's commit time counts as decided (and is
    undecided in ``labels``): that is how a run that starts mid-way begins.
    """
    n = len(p.features)
    committed = np.zeros(n, dtype=bool)
    first_open = 0
    if k > 0:
        first_open = int(np.searchsorted(p.t_sorted, p.grid["commit"].iloc[k - 1], side="right"))
        committed[p.by_time[:first_open]] = True
    return _State(
        labels=np.full(n, -1, dtype=np.int64),
        committed=committed,
        satellite=np.zeros(n, dtype=bool),
        when=np.full(n, -1, dtype=np.int32),
        heads=np.zeros(0, dtype=np.int64),
        recent=np.full((0, HISTORY), -1, dtype=np.int64),
        first_open=first_open,
        next_id=0,
    )


def _solve_window(p: _Problem, state: _State, k: int) -> dict:
    """Solve window ``k`` from ``state`` and commit its decisions into ``state``.

    Returns the window's record (sizes and timings).
    """
    w = p.grid.iloc[k]
    last = k == len(p.grid) - 1
    end = p.span[1] if last else _window_end(p, state, float(w["end"]), float(w["commit"]))
    hi = int(np.searchsorted(p.t_sorted, end, side="right")) if not last else p.t.size
    span_rows = p.by_time[state.first_open : hi]
    open_ = ~state.committed[span_rows]
    free = np.sort(span_rows[open_])
    state.first_open += int(np.argmax(open_)) if free.size else span_rows.size
    record = {
        "window": k,
        "start": w["start"],
        "end": w["end"],
        "commit": w["commit"],
        "process": 0,
    }
    if free.size:
        # A head that can no longer reach any open detection is closed for good.
        heads = state.heads
        state.heads = heads[p.t[heads] + p.reach_s[heads] >= p.t[free].min()]
    record.update(free=int(free.size), carried=int(state.heads.size))
    if free.size == 0:
        record.update(neighbours=0, edges=0, tracks=0, passes=0, build_s=0.0, solve_s=0.0)
        return record

    rows = np.concatenate([state.heads, free])
    order = np.argsort(rows, kind="stable")
    rows = rows[order]
    carried = np.flatnonzero(order < state.heads.size)
    around = np.unique(np.concatenate([_neighbours(p, state, rows, free, hi), rows]))
    nodes = np.searchsorted(around, rows)
    context = Context(
        features=p.features.iloc[around].reset_index(drop=True),
        nodes=nodes,
        labels=state.chain_labels()[around],
        carried_labels=state.labels[rows[carried]],
        next_id=state.next_id,
        speed_mps=p.speed[around],
    )
    end = min(end, p.span[1])
    found = solve_passes(
        context.features.iloc[nodes].reset_index(drop=True),
        p.layout,
        p.model,
        solver=p.solver,
        max_skip=p.max_skip,
        window=(p.span[0], end),
        n_passes=1,
        carried=carried,
        context=context,
        exchanges=p.exchanges,
        predictor=None if p.predictor is None else Rows(p.predictor, around),
        finish=p.finish,
    )
    _commit(p, state, rows, found, float(w["commit"]), k)
    record.update(
        neighbours=int(around.size - rows.size),
        edges=found.graph.n_edges,
        tracks=found.solution.n_tracks,
        passes=len(found.passes),
        build_s=float(found.passes["build_s"].sum()),
        solve_s=float(found.passes["solve_s"].sum()),
    )
    return record


def _window_end(p: _Problem, state: _State, end: float, commit: float) -> float:
    """The window's end: the grid's ``end``, or ``commit + window_s`` where a carried track
    that can still go on was last seen in a queue (:data:`QUEUE_SPEED_MPS`).

    Stopped vehicles leave no detections, and which of a queue's vehicles restarts first
    decides the links of the whole queue, so a decision there needs the queue's future.
    In the gains release the look-ahead covered the 99th percentile of how long such tracks
    (below 10 m/s) had been silent, up to ``window_s``; the whole window moves the result
    less with the grid (``benchmarks/bench_windows.py``, ``shift`` and ``shift-small``),
    at about the same IDF1. Not below 10 m/s: on the benchmark hour 64 of the first sweep's
    89 windows carry one to five heads a little under it (9.8 m/s in the median, most silent
    for under a second), and looking a window ahead for them took the hour 127 s against 65–93 s
    (ad hoc runs, one job); none is below 5 m/s."""
    heads = state.heads
    since = commit - p.stride_s
    live = p.t[heads] + p.reach_s[heads] >= since
    queued = live & (p.speed[heads] < QUEUE_SPEED_MPS)
    return commit + p.window_s if queued.any() else end


def _neighbours(p: _Problem, state: _State, rows, free, hi: int) -> np.ndarray:
    """The detections a window's scores read besides its own: the carried tracks' recent
    chain detections (their state), and the decided detections before it and the open ones
    after it that a detection of the window could be a satellite of (the null densities and
    the satellites reach that far)."""
    history = state.recent[state.labels[state.heads]].ravel()
    t_first, t_last = p.t[free].min(), p.t[rows].max()
    lo = int(np.searchsorted(p.t_sorted, t_first - p.max_satellite_s, side="left"))
    before = p.by_time[lo : state.first_open]
    before = before[state.committed[before] & (p.t[before] + p.satellite_s[before] >= t_first)]
    stop = int(np.searchsorted(p.t_sorted, t_last + p.max_satellite_s, side="right"))
    after = p.by_time[hi:stop]
    after = after[p.t[after] - p.satellite_s[after] <= t_last]
    return np.concatenate([history[history >= 0], before, after])


def _commit(p: _Problem, state: _State, rows, found, commit: float, k: int) -> None:
    """Fix what the window decided up to ``commit``."""
    labels = found.labels.astype(np.int64)
    t = p.t[rows]
    # The chains (satellites aside) in (x, line) order; a chain is committed up to its
    # first late detection.
    tracked = np.flatnonzero((labels >= 0) & ~found.satellite)
    link = tracked[np.lexsort((p.rank[rows[tracked]], labels[tracked]))]
    is_late = t[link] > commit
    late = np.cumsum(is_late)
    group_start = np.r_[True, labels[link][1:] != labels[link][:-1]][: link.size]
    late_before_group = np.maximum.accumulate(np.where(group_start, late - is_late, 0))
    done = link[late == late_before_group]
    # A satellite is committed with its track once the track has a committed identity.
    sat = np.flatnonzero(found.satellite & (t <= commit) & (labels >= 0))
    sat = sat[(labels[sat] < state.next_id) | np.isin(labels[sat], labels[done])]
    false = np.flatnonzero((labels < 0) & (t <= commit))
    assigned = np.concatenate([done, sat])
    state.labels[rows[assigned]] = labels[assigned]
    state.satellite[rows[sat]] = True
    decided = np.concatenate([rows[assigned], rows[false]])
    decided = decided[~state.committed[decided]]  # the heads were decided before
    state.committed[decided] = True
    state.when[decided] = k
    state.next_id += found.n_new
    # The head of a track is its last committed chain detection; keep its recent ones.
    is_last = np.r_[labels[done][1:] != labels[done][:-1], True][: done.size]
    state.heads = np.sort(rows[done[is_last]])
    _remember(state, rows[done], labels[done])


def _remember(state: _State, rows: np.ndarray, ids: np.ndarray) -> None:
    """Add newly committed chain detections (``rows``, in chain order within each track id
    ``ids``) to their tracks' ``recent``, keeping the last :data:`HISTORY` of each."""
    if state.recent.shape[0] < state.next_id:
        grown = np.full((max(state.next_id, 2 * state.recent.shape[0]), HISTORY), -1, np.int64)
        grown[: state.recent.shape[0]] = state.recent
        state.recent = grown
    touched = np.unique(ids)
    old = state.recent[touched].ravel()
    old_ids = np.repeat(touched, HISTORY)
    keep = (old >= 0) & ~np.isin(old, rows)  # a carried head comes back among the new rows
    # Old entries first, then the new ones: a stable sort by id keeps the chain order.
    members = np.concatenate([old[keep], rows])
    owner = np.concatenate([old_ids[keep], ids])
    order = np.argsort(owner, kind="stable")
    members, owner = members[order], owner[order]
    from_end = np.searchsorted(owner, owner, side="right") - np.arange(owner.size)
    take = from_end <= HISTORY
    state.recent[touched] = -1
    state.recent[owner[take], HISTORY - from_end[take]] = members[take]


def _run_windows(p: _Problem, state: _State, ks, progress=None, snapshots=None) -> list[dict]:
    """Solve the windows ``ks`` in order from ``state``; optionally record each open state."""
    records = []
    for k in ks:
        records.append(_solve_window(p, state, k))
        if snapshots is not None:
            snapshots.append(state.open_state(p, float(p.grid["commit"].iloc[k])))
        if progress is not None:
            progress(k + 1, len(p.grid))
    return records


REPAIR_WINDOWS = 2
"""Windows the repair of a worker's half usually takes before the two processes' states
meet (two in each sweep of the benchmark hour): the worker is given that many more, so
that both finish together."""

_SHARED: dict = {}
"""The problem, inherited by a forked worker instead of being pickled to it."""


def _speculate(first: int):
    """Worker: the windows from ``first`` on, starting with nothing carried."""
    p = _SHARED["problem"]
    state = _initial_state(p, first)
    snapshots: list = []
    records = _run_windows(p, state, range(first, len(p.grid)), snapshots=snapshots)
    for record in records:
        record["process"] = 1
    return state.labels, state.satellite, state.when, state.next_id, snapshots, records


def _run(p: _Problem, n_jobs: int, progress) -> tuple[_State, list[dict], int]:
    """Decide every window of the grid; returns the final state, the window records and the
    jobs the next sweep should use (1 once a worker has failed).

    With two jobs a forked worker solves the second half of the grid speculatively while
    this process solves the first; the second half is then repaired in order until its open
    state meets the worker's (see the module docstring). The repair starts while the worker
    still runs, so the worker takes :data:`REPAIR_WINDOWS` more windows than this process.
    """
    if n_jobs not in (1, 2):
        raise ValueError(f"n_jobs must be 1 or 2, got {n_jobs}")
    total = len(p.grid)
    state = _initial_state(p, 0)
    if n_jobs == 1 or total < 4 or "fork" not in mp.get_all_start_methods():
        return state, _run_windows(p, state, range(total), progress), n_jobs
    half = max((total - REPAIR_WINDOWS) // 2, 1)
    _SHARED["problem"] = p
    speculated = failure = None
    try:
        with ProcessPoolExecutor(1, mp_context=mp.get_context("fork")) as pool:
            # The worker's half is only a guess of what this process decides next: whatever
            # stops it (a fork refused, a worker killed for memory), this process solves
            # that half itself. An error of the windows themselves then comes from here.
            try:
                future = pool.submit(_speculate, half)
            except Exception as exc:
                future, failure = None, exc
            records = _run_windows(p, state, range(half), progress)
            done = half
            # The repair solves the next windows in order anyway: it starts while it waits.
            while future is not None and not future.done() and done < total:
                records += _run_windows(p, state, [done], progress)
                done += 1
            if future is not None:
                try:
                    speculated = future.result()
                except Exception as exc:
                    failure = exc
    finally:
        _SHARED.clear()
    if speculated is None:
        warnings.warn(
            f"the second process solving windows failed ({failure!r}); this one solves its "
            "windows, and the next sweeps run in one process",
            RuntimeWarning,
            stacklevel=2,
        )
        records += _run_windows(p, state, range(done, total), progress)
        return state, records, 1
    labels, satellite, when, next_id, snapshots, spec = speculated
    # Where the states meet once, they meet at every later window: the first comparison
    # is at the last window solved while waiting.
    for k in range(max(done - 1, half), total):
        if k >= done:
            records += _run_windows(p, state, [k], progress)
        ours, theirs = state.open_state(p, float(p.grid["commit"].iloc[k])), snapshots[k - half]
        same = all(np.array_equal(a, b) for a, b in zip(ours[:5], theirs[:5], strict=True))
        # From here on the worker saw what this process would see: take its decisions.
        if same and _splice(state, ours, labels, satellite, when, k, theirs[5], next_id):
            records.extend(spec[k + 1 - half :])
            break
    if progress is not None:
        progress(total, total)
    return state, records, n_jobs


def _splice(state: _State, ours, labels, satellite, when, k: int, their_next, their_end) -> bool:
    """Take over what the worker committed after window ``k``; False if it cannot be.

    A worker track that goes on from a track decided by window ``k`` (through a head, or a
    satellite of a detection decided shortly before) takes that track's identity here. The
    worker numbered the tracks it started after ``k`` from ``their_next`` in the order this
    process would have (same windows, same decisions), so they are shifted to start at this
    process's next id.
    """
    later = np.flatnonzero(when > k)
    out = labels[later].copy()
    old, new = (out >= 0) & (out < their_next), out >= their_next
    known = np.concatenate([ours[0], ours[3]])  # heads, chain detections decided shortly before
    keys = labels[known]
    order = np.argsort(keys, kind="stable")
    if old.any():
        if keys.size == 0:
            return False
        pos = np.minimum(np.searchsorted(keys[order], out[old]), keys.size - 1)
        if np.any(keys[order][pos] != out[old]):
            return False
        out[old] = state.labels[known[order[pos]]]
    shift = state.next_id - their_next
    out[new] += shift
    state.labels[later] = out
    state.satellite[later] = satellite[later]
    state.committed[later] = True
    state.when[later] = when[later]
    state.next_id = their_end + shift
    return True


# --------------------------------------------------------------------------- the estimator


class WindowedFlowTracker:
    """The global min-cost-flow tracker over sliding time windows (see the module docstring).

    Parameters
    ----------
    model : LinkModel, optional
        The shared link likelihood's parameters; ``LinkModel()`` if omitted.
    solver : str, optional
        A :data:`flowtrack.solvers.SOLVERS` name (``ortools``, ``networkx``, ``highs``,
        ``clarabel``); the first installed one if omitted.
    window_s : float
        Window length, s. Default 60.
    overlap_s : float
        Overlap of consecutive windows, s; the commit time is in its middle. Default 20.
    max_skip : int
        Most sensors of a lane's sequence a link may skip (missed detections). Default 3.
    n_passes : int
        Sweeps over the windows (the iterative re-weighting of
        :class:`flowtrack.flow.FlowTracker`): the first costed from the bare detections,
        each further one from the previous sweep's tracks. Default 3; 1 turns
        re-weighting off.
    exchanges : bool
        In the last sweep, after each window's solve, the tail exchanges of
        :class:`flowtrack.flow.FlowTracker` (only when ``n_passes > 1``). Default True.
    calibrate_clocks : bool
        Run the first sweep on the true times, estimate every sensor's clock offset from
        all its tracks' chains (no satellites are attached in that sweep;
        :mod:`flowtrack.clocks`) and remove it from the detection times of the other sweeps
        and of the result; the second sweep is costed from the first's tracks. With
        ``n_passes = 1``, one sweep on the corrected times from the bare detections follows.
        Default True.
    calibrate_gains : bool
        With ``calibrate_clocks``, also estimate every sensor's strength gain from the same
        first sweep's chains (:mod:`flowtrack.gains`) and remove it from the log strengths
        the other sweeps read. Default True.
    recalibrate : bool
        With ``calibrate_clocks``, estimate the clocks (and gains) again from every sweep on
        corrected times but the last, from all its tracks' chains, and correct the next
        sweep's times by that estimate (see the module's *Clocks*). Default True.
    clock_memory : int or None
        Vehicles at a sensor over which a clock offset that moves (NTP resets) is followed
        (:func:`flowtrack.clocks.estimate_offsets` ``memory``); None: one offset per
        sensor. Default :data:`flowtrack.clocks.MEMORY` (21).
    origin_s : float, optional
        Phase of the window grid: a window starts here (s). Default the first ``t_on``.
    n_jobs : int
        Processes solving windows at once (1 or 2, see the module docstring); the result does
        not depend on it. Default 1.
    progress : callable, optional
        Called as ``progress(done, total)`` as the windows are decided, counting each
        window once per sweep: ``total`` is the windows of the sweeps done and the current
        grid's for each sweep left (sweeps × windows unless the clock correction moved the
        grid's ends); ``done`` never decreases.

    Attributes
    ----------
    labels_ : int64 array (n_detections,)
        Track of each detection in input row order, −1 for a detection judged false. Track
        numbers are identities (a carried track keeps its number), not in any order.
    satellite_ : bool array (n_detections,)
        Detections attached beside their track's chain (:mod:`flowtrack.satellites`).
    n_tracks_ : int
    features_ : DataFrame
        :func:`flowtrack.features.detection_features` of the detections, times corrected by
        ``clock_offsets_``, log strengths by ``sensor_gains_``.
    clock_offsets_ : float array (n_sensors,)
        Each sensor's clock offset estimated from all the tracks, s (0 if not estimated;
        with ``clock_memory``, the median over the sensor's detections).
    sensor_gains_ : float array (n_sensors,)
        Each sensor's log strength gain estimated from all the tracks (dimensionless; 0 if
        not estimated, :func:`flowtrack.gains.estimate_gains`).
    detection_offsets_ : float array (n_detections,)
        The clock offset removed from each detection's times, s.
    windows_ : DataFrame
        One row per window of the grid (those in long gaps of the data left out, see the
        module's *Windows*), from the last sweep: ``window``, ``start``, ``end``, ``commit``
        (s), ``free`` (detections not committed before it), ``carried`` (heads it
        received), ``neighbours`` (detections read around its nodes), ``edges``,
        ``tracks``, ``process`` (0 this one, 1 the worker whose decisions were taken over
        when ``n_jobs = 2``); ``passes`` (sweeps that solved it), ``build_s`` and
        ``solve_s`` (wall time, s) over the sweeps on corrected times.
    sweeps_ : DataFrame
        One row per sweep: ``sweep``, ``kind`` (``clocks``: on the true times, costed from
        the detections; ``detections``: on corrected times, likewise; ``tracks``: costed
        from the previous sweep's tracks), ``changed`` (detections whose chain track differs
        from the previous sweep's, satellites counted as in no track, so the last sweep's
        satellites and tail exchanges count too; all of them for the first),
        ``predictor_s`` (building the track predictor the sweep is costed from, and the
        calibration it reads when that was estimated again, s; 0 for the others),
        ``build_s`` and ``solve_s`` (summed over windows, s) and ``wall_s`` (the sweep's
        windows, s).
    result_ : Result
        :func:`flowtrack.tracks.build_result` of the labels.
    timings_ : dict
        Wall time (s): ``features``, ``build`` (the windows' graphs, summed over windows and
        sweeps, and the sweeps' track predictors), ``solve`` (summed likewise), ``windows``
        (the sweeps' wall time, less than build + solve when ``n_jobs = 2``), ``result``,
        ``total``.
    """

    def __init__(
        self,
        model: LinkModel | None = None,
        solver: str | None = None,
        window_s: float = WINDOW_S,
        overlap_s: float = OVERLAP_S,
        max_skip: int = 3,
        n_passes: int = 3,
        calibrate_clocks: bool = True,
        clock_memory: int | None = clocks.MEMORY,
        origin_s: float | None = None,
        exchanges: bool = True,
        n_jobs: int = 1,
        progress=None,
        calibrate_gains: bool = True,
        recalibrate: bool = True,
    ):
        self.model = model
        self.solver = solver
        self.window_s = window_s
        self.recalibrate = recalibrate
        self.overlap_s = overlap_s
        self.max_skip = max_skip
        self.n_passes = n_passes
        self.calibrate_clocks = calibrate_clocks
        self.calibrate_gains = calibrate_gains
        self.clock_memory = clock_memory
        self.origin_s = origin_s
        self.exchanges = exchanges
        self.n_jobs = n_jobs
        self.progress = progress

    def fit(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> WindowedFlowTracker:
        """Track the detections window by window.

        Parameters
        ----------
        detections : DataFrame
            The contract's detections (:func:`flowtrack.io.read_detections`).
        layout : Layout or DataFrame
            The sensor geometry, or the sensors table it is built from.

        Returns
        -------
        self
        """
        from flowtrack.tracks import build_result

        if not isinstance(layout, Layout):
            layout = Layout.from_frame(layout)
        begin = time.perf_counter()
        model = self.model or LinkModel()
        raw = detection_features(detections, layout, model.effective_length_m)
        raw = raw.reset_index(drop=True)
        settings = (model, self.solver, int(self.max_skip))
        self._jobs = int(self.n_jobs)  # down to 1 for the later sweeps once a worker fails
        grid = (self.window_s, self.overlap_s, self.origin_s)
        featured = time.perf_counter()
        chain = None
        calibrate = bool(self.calibrate_clocks and len(raw))
        n_passes = max(int(self.n_passes), 1)
        # The clock sweep is the re-weighting's first; one pass still needs a sweep on the
        # corrected times.
        n_sweeps = max(n_passes, 1 + calibrate)
        sweeps, summary = [], []
        if calibrate:
            # Only the chains feed the estimate: satellites would be attached for nothing.
            first = replace(_problem(raw, layout, *settings, *grid, False), finish=False)
            state = self._sweep(first, "clocks", sweeps, summary, n_sweeps, None)
            chain = state.chain_labels()

        def calibrated(chain):
            cal = calibration.calibrate(
                raw, chain, layout.n_sensors, self.clock_memory, self.calibrate_gains
            )
            self.detection_offsets_, self.clock_offsets_, self.sensor_gains_, self.features_ = cal
            return _problem(self.features_, layout, *settings, *grid, bool(self.exchanges))

        base = calibrated(chain)

        def predictor_from(chain, previous, keep=True):
            start = time.perf_counter()
            made = TrackPredictor(
                self.features_,
                layout,
                model,
                chain,
                speed_mps=base.speed,
                previous=previous,
                keep=keep,
            )
            return made, time.perf_counter() - start

        predictor, predictor_s = None, 0.0
        if calibrate and n_passes > 1:
            # The clock sweep decided on the uncorrected times: its links are not kept.
            predictor, predictor_s = predictor_from(chain, None, keep=False)
        while len(sweeps) < n_sweeps:
            last = len(sweeps) == n_sweeps - 1
            p = replace(base, predictor=predictor, finish=last)
            kind = "detections" if predictor is None else "tracks"
            state = self._sweep(p, kind, sweeps, summary, n_sweeps, chain, predictor_s)
            chain = state.chain_labels()
            if not last:
                start, previous = time.perf_counter(), predictor
                if calibrate and self.recalibrate:
                    # The predictions read the new times: nothing is taken over.
                    base, previous = calibrated(chain), None
                calibration_s = time.perf_counter() - start
                predictor, predictor_s = predictor_from(chain, previous)
                predictor_s += calibration_s
        decided = time.perf_counter()
        self.labels_, self.satellite_ = state.labels, state.satellite
        self.n_tracks_ = int(np.unique(state.labels[state.labels >= 0]).size)
        self.sweeps_ = pd.DataFrame(summary)
        # A window's row: its last sweep's, with the times of every re-weighting sweep.
        every = pd.DataFrame([r for records in sweeps[calibrate:] for r in records])
        self.windows_ = pd.DataFrame(sweeps[-1])
        if len(every):
            per_window = every.groupby("window")
            for column in ("build_s", "solve_s", "passes"):
                total = per_window[column].sum()
                self.windows_[column] = self.windows_["window"].map(total).to_numpy()
        self.result_ = build_result(
            detections, self.features_, state.labels, layout.n_lanes, satellite=state.satellite
        )
        done = time.perf_counter()
        self.timings_ = {
            "features": featured - begin,
            "build": float(self.sweeps_["build_s"].sum() + self.sweeps_["predictor_s"].sum()),
            "solve": float(self.sweeps_["solve_s"].sum()),
            "windows": decided - featured,
            "result": done - decided,
            "total": done - begin,
        }
        return self

    def _sweep(self, p, kind, sweeps, summary, n_sweeps, previous, predictor_s=0.0):
        """Decide every window of ``p`` once; record its windows and the sweep's row
        (``predictor_s``: the time taken to build ``p``'s predictor, s)."""
        start = time.perf_counter()
        progress = _share(self.progress, sum(map(len, sweeps)), n_sweeps - len(sweeps))
        state, records, self._jobs = _run(p, self._jobs, progress)
        sweeps.append(records)
        solved = pd.DataFrame(records)
        summary.append(
            {
                "sweep": len(summary),
                "kind": kind,
                "changed": track_changes(previous, state.chain_labels()),
                "predictor_s": predictor_s,
                "build_s": float(solved["build_s"].sum()) if len(solved) else 0.0,
                "solve_s": float(solved["solve_s"].sum()) if len(solved) else 0.0,
                "wall_s": time.perf_counter() - start,
            }
        )
        return state

    def fit_predict(self, detections: pd.DataFrame, layout: Layout | pd.DataFrame) -> np.ndarray:
        """:meth:`fit`, then return ``labels_``."""
        return self.fit(detections, layout).labels_


def _share(progress, done_before: int, sweeps_left: int):
    """``progress`` for a sweep that follows ``done_before`` windows of earlier sweeps, its
    total counting this grid's windows for each of the ``sweeps_left`` sweeps (this one
    included). The clock correction may move the data's first or last detection across a
    window edge, so the grid of a later sweep may differ by a window: the total may then
    change, but what is done never steps back."""
    if progress is None:
        return None
    return lambda done, total: progress(done_before + done, done_before + sweeps_left * total)
