"""What a user needs to know about a dataset before solving: :func:`survey`.

:func:`survey` summarises validated detections against their layout: sensors, lane lines
and lanes, detections per sensor and the sensors with none, the time span, the detection
rate of each lane line, and the sensors that look wrong:

Counts out of line with the neighbours
    Each sensor's count is compared with the median count of its ``neighbours`` nearest
    sensors on each side along the same lane line (a robust reference: one bad neighbour
    does not move it). A sensor is ``silent`` when it has no detection while that median is
    at least ``min_expected``, ``low`` or ``high`` when its count is below ``low`` or above
    ``high`` times the median (and the median is at least ``min_expected``).
Strengths out of line with the neighbours
    Each sensor's median field strength (over its detections with a positive, finite
    ``strength_nT``) is compared with the median of the same ``neighbours``' medians: a
    sensor is ``weak`` when its median is below ``1 / strength_ratio`` times
    that reference, ``strong`` above ``strength_ratio`` times it (judged, and counted in
    its neighbours' references, where the sensor has at least ``min_expected`` such
    detections). Every vehicle of a lane passes the
    sensors of a line alike, so their medians differ by the sensors' gains (about 10 % in
    the simulator, ``sensing.sensor_gain_sigma``): a sensor off by half or double is
    damaged, buried deeper, or configured with another gain. The trackers calibrate gains
    of that small size themselves (:mod:`flowtrack.gains`); this flag is for the faults.
Clocks apparently offset
    Two kinds of evidence on the offsets ``o`` (seconds) of the sensors' clocks:

    - co-located sensors on the two lines bounding one lane (``|Δx| <`` ``colocated_m``):
      the median time difference ``t_b − t_a`` of their mutually nearest detections of that
      lane's vehicles (``side`` +1 on the right line, −1 on the left) estimates ``o_b − o_a``;
    - three consecutive sensors ``a, b, c`` on one line: with travel-time lags
      ``lag_ab = p Δx_ab + o_b − o_a`` and ``lag_bc = p Δx_bc + o_c − o_b`` at a common local
      pace ``p`` (s/m), ``(Δx_bc lag_ab − Δx_ab lag_bc) / (Δx_ab + Δx_bc)`` estimates
      ``o_b − (Δx_bc o_a + Δx_ab o_c) / (Δx_ab + Δx_bc)`` whatever the pace. An offset ``o``
      shows as ``lag_in + o`` and ``lag_out − o``. Lags are medians over detection pairs
      matched as mutually nearest plausible successors (speeds ``v_min_mps`` to
      ``v_max_mps``).

    The offsets are the least-absolute-deviation fit of all this evidence with an L1 pull
    of every offset towards zero (a linear programme, HiGHS through
    :func:`scipy.optimize.linprog`): the sparsest set of offsets that explains the
    evidence, so the neighbours of an offset sensor are not blamed for it. A sensor is
    flagged when ``|o| > clock_tolerance_s``.

Notes
-----
Offsets are only identifiable up to what the evidence sees: a common offset of every sensor
is invisible, and on a line without co-located partners a block of equally offset sensors
looks like a change of speed at its ends. Matching nearest events assumes vehicles keep
apart in time: in heavy congestion (travel time between consecutive sensors longer than
the headway) pairs mix vehicles, and a sensor that both chatters and is offset gives a
weaker estimate (about 130 ms for 150 ms in the tests). Sensor pairs with fewer than
``min_pairs`` matched detections give no evidence; L1 shrinkage pulls small offsets
(tens of ms, NTP-level) towards zero, so the fit is for finding faults, not for
calibrating clocks. On the benchmark's synthetic hour (330 sensors, 1.7 M detections)
:func:`survey` takes about 1.6 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import sparse
from scipy.optimize import linprog

from flowtrack.layout import Layout


@dataclass(frozen=True)
class Survey:
    """A dataset summary (see :mod:`flowtrack.diagnostics`).

    Attributes: ``n_sensors``, ``n_lines``, ``n_lanes``, ``n_detections``; ``t_first``,
    ``t_last`` (s) and ``span_s``; ``lines``, one row per lane line: ``line, y_m`` (m),
    ``n_sensors, n_detections, per_h`` (detections per hour on the line) and
    ``per_sensor_per_h``; ``sensors``, one row per sensor: ``sensor_id, line, x_m`` (m),
    ``n_detections, per_h, neighbour_median, count_flag`` (``""``, ``"silent"``, ``"low"``,
    ``"high"``), ``strength_nT`` (the sensor's median, nT; NaN without a positive, finite
    one),
    ``strength_ratio`` (it over its neighbours' median), ``strength_flag`` (``""``,
    ``"weak"``, ``"strong"``), ``clock_offset_s`` (s, NaN without evidence) and
    ``clock_flag`` (bool).
    """

    n_sensors: int
    n_lines: int
    n_lanes: int
    n_detections: int
    t_first: float
    t_last: float
    span_s: float
    lines: pd.DataFrame = field(repr=False)
    sensors: pd.DataFrame = field(repr=False)

    @property
    def silent(self) -> list[str]:
        """Sensors with no detection at all."""
        return self.sensors.loc[self.sensors["n_detections"] == 0, "sensor_id"].tolist()

    @property
    def suspicious(self) -> pd.DataFrame:
        """Sensors with a count, strength or clock flag, with the reason."""
        s = self.sensors
        bad = s[(s["count_flag"] != "") | (s["strength_flag"] != "") | s["clock_flag"]].copy()
        count = np.where(bad["count_flag"] != "", bad["count_flag"] + " count", "")
        strength = np.where(bad["strength_flag"] != "", bad["strength_flag"] + " strength", "")
        clock = np.where(bad["clock_flag"], "clock offset", "")
        bad["reason"] = [
            ", ".join(p for p in parts if p) for parts in zip(count, strength, clock, strict=True)
        ]
        return bad[
            [
                "sensor_id",
                "line",
                "x_m",
                "n_detections",
                "neighbour_median",
                "strength_ratio",
                "clock_offset_s",
                "reason",
            ]
        ].reset_index(drop=True)

    def to_dict(self) -> dict:
        """JSON-safe summary: numbers, lists and ``None`` where undefined."""
        return {
            "n_sensors": self.n_sensors,
            "n_lines": self.n_lines,
            "n_lanes": self.n_lanes,
            "n_detections": self.n_detections,
            "t_first": _json(self.t_first),
            "t_last": _json(self.t_last),
            "span_s": _json(self.span_s),
            "lines": _records(self.lines),
            "detections_per_sensor": dict(
                zip(self.sensors["sensor_id"], map(int, self.sensors["n_detections"]), strict=True)
            ),
            "sensors_without_detections": self.silent,
            "suspicious": _records(self.suspicious),
            "strength_ratios": self._by_sensor("strength_ratio"),
            "clock_offsets_s": self._by_sensor("clock_offset_s"),
        }

    def _by_sensor(self, column: str) -> dict:
        return {
            k: _json(v)
            for k, v in zip(self.sensors["sensor_id"], self.sensors[column].tolist(), strict=True)
        }

    def to_text(self) -> str:
        """A readable report."""
        counts = self.sensors["n_detections"]
        lines = [
            f"{self.n_sensors} sensors on {self.n_lines} lane lines "
            f"({self.n_lanes} lane{'' if self.n_lanes == 1 else 's'}), "
            f"{self.n_detections} detections",
            f"time span {_num(self.t_first)} s to {_num(self.t_last)} s ({_num(self.span_s)} s)",
            "detections per sensor: "
            + (
                f"min {counts.min()}, median {counts.median():g}, max {counts.max()}"
                if len(counts)
                else "-"
            ),
            "",
            "line   y_m  sensors  detections   per hour  per sensor per hour",
        ]
        for r in self.lines.itertuples():
            lines.append(
                f"{r.line:>4} {r.y_m:>5.2f} {r.n_sensors:>8} {r.n_detections:>11} "
                f"{_num(r.per_h):>10} {_num(r.per_sensor_per_h):>20}"
            )
        silent = self.silent
        lines += ["", f"sensors without detections: {', '.join(silent) if silent else 'none'}"]
        bad = self.suspicious
        if bad.empty:
            lines.append("suspicious sensors: none")
        else:
            lines.append("suspicious sensors:")
            for r in bad.itertuples():
                lines.append(
                    f"  {r.sensor_id} (line {r.line}, x {r.x_m:g} m): {r.reason}; "
                    f"{r.n_detections} detections vs neighbours' median "
                    f"{_num(r.neighbour_median)}, "
                    f"strength {_num(r.strength_ratio)} x neighbours', "
                    f"clock offset {_num(r.clock_offset_s * 1000)} ms"
                )
        return "\n".join(lines)


def _json(value):
    return (
        None if value is None or (isinstance(value, float) and not math.isfinite(value)) else value
    )


def _num(value) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value + 0.0:.4g}"


def _records(frame: pd.DataFrame) -> list[dict]:
    out = []
    for row in frame.to_dict(orient="records"):
        out.append({k: _json(v.item() if isinstance(v, np.generic) else v) for k, v in row.items()})
    return out


# --------------------------------------------------------------------------- survey


def survey(
    detections: pd.DataFrame,
    sensors: pd.DataFrame,
    *,
    neighbours: int = 2,
    low: float = 0.5,
    high: float = 2.0,
    min_expected: float = 20.0,
    strength_ratio: float = 1.5,
    clock_tolerance_s: float = 0.05,
    colocated_m: float = 1.0,
    v_min_mps: float = 0.5,
    v_max_mps: float = 70.0,
    min_pairs: int = 10,
) -> Survey:
    """Summarise ``detections`` against ``sensors`` and point out suspicious sensors.

    Parameters
    ----------
    detections : DataFrame
        Validated detections (:func:`flowtrack.io.read_detections`): ``sensor_id``, ``t_on``,
        ``t_off`` (s), ``strength_nT`` (nT), ``side``.
    sensors : DataFrame
        Validated layout (:func:`flowtrack.io.read_sensors`): ``sensor_id, x_m, y_m, line``.
    neighbours : int
        Sensors on each side along a line whose median count is a sensor's reference.
    low, high : float
        Count flags below ``low`` × or above ``high`` × the neighbours' median.
    min_expected : float
        Smallest neighbours' median (detections) for which a count is judged at all, and
        fewest detections with a strength for which a sensor's strength is judged.
    strength_ratio : float
        Strength flags below ``1 / strength_ratio`` × or above ``strength_ratio`` × the
        neighbours' median of the sensors' median strengths (> 1).
    clock_tolerance_s : float
        Clock offsets beyond this (seconds) are flagged.
    colocated_m : float
        Sensors on the two lines of a lane closer than this along the road (metres) are
        co-located.
    v_min_mps, v_max_mps : float
        Plausible speeds (m/s) bounding the travel-time lag between consecutive sensors.
    min_pairs : int
        Fewest matched detection pairs for a sensor pair to count as evidence.

    Returns
    -------
    Survey
    """
    if not strength_ratio > 1:
        raise ValueError(f"strength_ratio must be above 1, got {strength_ratio}")
    layout = Layout.from_frame(sensors)
    sensor = layout.index_of(detections["sensor_id"].to_numpy(dtype=object))
    t_on = detections["t_on"].to_numpy(dtype=float)
    t_off = detections["t_off"].to_numpy(dtype=float)
    side = detections["side"].to_numpy(dtype=np.int64)
    n_det = t_on.size
    t_first = float(t_on.min()) if n_det else math.nan
    t_last = float(t_off.max()) if n_det else math.nan
    span_s = t_last - t_first if n_det else math.nan
    hours = span_s / 3600.0 if n_det and span_s > 0 else math.nan

    count = np.bincount(sensor, minlength=layout.n_sensors)
    reference = _neighbour_median(layout, count, neighbours)
    judged = reference >= min_expected
    flag = np.full(layout.n_sensors, "", dtype=object)
    flag[judged & (count < low * reference)] = "low"
    flag[judged & (count == 0)] = "silent"
    flag[judged & (count > high * reference)] = "high"

    median_nT, n_strength = _median_strength(layout, sensor, detections["strength_nT"])
    strength_judged = n_strength >= min_expected
    # Only judged sensors make the reference: a median of a few readings is noise.
    reference_nT = _neighbour_median(
        layout, np.where(strength_judged, median_nT, np.nan), neighbours
    )
    ratio = median_nT / reference_nT
    strength_flag = np.full(layout.n_sensors, "", dtype=object)
    strength_judged &= np.isfinite(ratio)
    strength_flag[strength_judged & (ratio < 1.0 / strength_ratio)] = "weak"
    strength_flag[strength_judged & (ratio > strength_ratio)] = "strong"

    offset = _clock_offsets(
        layout, sensor, t_on, side, colocated_m, v_min_mps, v_max_mps, min_pairs
    )
    table = pd.DataFrame(
        {
            "sensor_id": layout.sensor_id,
            "line": layout.line,
            "x_m": layout.x_m,
            "n_detections": count,
            "per_h": count / hours,
            "neighbour_median": reference,
            "count_flag": flag,
            "strength_nT": median_nT,
            "strength_ratio": ratio,
            "strength_flag": strength_flag,
            "clock_offset_s": offset,
            "clock_flag": np.abs(np.nan_to_num(offset)) > clock_tolerance_s,
        }
    )
    per_line = np.bincount(layout.line, weights=count, minlength=layout.n_lines).astype(np.int64)
    n_on_line = np.bincount(layout.line, minlength=layout.n_lines)
    lines = pd.DataFrame(
        {
            "line": np.arange(layout.n_lines),
            "y_m": layout.line_y_m,
            "n_sensors": n_on_line,
            "n_detections": per_line,
            "per_h": per_line / hours,
            "per_sensor_per_h": per_line / hours / n_on_line,
        }
    )
    return Survey(
        n_sensors=layout.n_sensors,
        n_lines=layout.n_lines,
        n_lanes=layout.n_lanes,
        n_detections=int(n_det),
        t_first=t_first,
        t_last=t_last,
        span_s=span_s,
        lines=lines,
        sensors=table,
    )


def _line_order(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Sensors sorted by (line, x) and each one's rank along its line."""
    order = np.lexsort((layout.x_m, layout.line))
    line = layout.line[order]
    first = np.searchsorted(line, line)
    return order, np.arange(order.size) - first


def _neighbour_median(layout: Layout, value: np.ndarray, k: int) -> np.ndarray:
    """Median ``value`` of the ``k`` nearest sensors on each side along the same line (NaN
    values left out; NaN where none is left)."""
    order, _ = _line_order(layout)
    line = layout.line[order]
    steps = np.concatenate([np.arange(-k, 0), np.arange(1, k + 1)])
    at = np.arange(order.size)[:, None] + steps[None, :]
    inside = (at >= 0) & (at < order.size)
    at = np.clip(at, 0, order.size - 1)
    same = inside & (line[at] == line[:, None])
    values = np.where(same, value[order][at].astype(float), np.nan)
    reference = np.full(order.size, np.nan)
    has = np.isfinite(values).any(axis=1)
    reference[has] = np.nanmedian(values[has], axis=1)
    out = np.empty_like(reference)
    out[order] = reference
    return out


def _median_strength(layout: Layout, sensor: np.ndarray, strength_nT) -> tuple:
    """Each sensor's median strength (nT; NaN without any) over its detections with a
    positive, finite one, and how many those are."""
    strength = np.asarray(strength_nT, dtype=float)
    ok = np.isfinite(strength) & (strength > 0)
    n = np.bincount(sensor[ok], minlength=layout.n_sensors)
    median = np.full(layout.n_sensors, np.nan)
    if ok.any():
        by_sensor = pd.Series(strength[ok]).groupby(sensor[ok]).median()
        median[by_sensor.index.to_numpy()] = by_sensor.to_numpy()
    return median, n


# --------------------------------------------------------------------------- clocks


def _clock_offsets(layout, sensor, t_on, side, colocated_m, v_min, v_max, min_pairs):
    """Per-sensor clock offset (s) from the evidence described in the module notes."""
    n = layout.n_sensors
    rows, cols, coef, target = [], [], [], []

    def equation(members, coefficients, value):
        rows.extend([len(target)] * len(members))
        cols.extend(members)
        coef.extend(coefficients)
        target.append(value)

    # Co-located pairs on the two lines of each lane: o_b − o_a = median(t_b − t_a).
    for lane in range(layout.n_lanes):
        a, b = _colocated(layout, lane, colocated_m)
        right = (layout.line[sensor] == lane) & (side >= 0)  # this lane's vehicles only
        left = (layout.line[sensor] == lane + 1) & (side <= 0)
        pair_a, pair_b = np.full(n, -1), np.full(n, -1)
        pair_a[a], pair_b[b] = np.arange(a.size), np.arange(b.size)
        ga, gb = pair_a[sensor[right]], pair_b[sensor[left]]
        window = np.ones(a.size)
        p, dt = _mutual_nearest(
            ga[ga >= 0], t_on[right][ga >= 0], gb[gb >= 0], t_on[left][gb >= 0], -window, window
        )
        median, count = _group_median(p, dt, a.size)
        for i in np.flatnonzero(count >= min_pairs):
            equation([int(b[i]), int(a[i])], [1.0, -1.0], float(median[i]))

    # Consecutive triples along each line: pace-free second differences of travel lags.
    order, _ = _line_order(layout)
    line = layout.line[order]
    succ = np.full(n, -1)
    same_line = line[1:] == line[:-1]
    succ[order[:-1][same_line]] = order[1:][same_line]
    gap = np.where(succ >= 0, layout.x_m[np.maximum(succ, 0)] - layout.x_m, np.nan)
    usable = (succ >= 0) & (gap > colocated_m)
    pred = np.full(n, -1)
    pred[succ[usable]] = np.flatnonzero(usable)
    # Pair (s → succ[s]) is group s: upstream events at s, downstream events at succ[s].
    up, down = usable[sensor], pred[sensor] >= 0
    p, lag = _mutual_nearest(
        sensor[up],
        t_on[up],
        pred[sensor[down]],
        t_on[down],
        np.where(usable, gap / v_max, 0.0),
        np.where(usable, gap / v_min, 0.0),
        forward=True,
    )
    lag_median, count = _group_median(p, lag, n)
    has_lag = usable & (count >= min_pairs)
    b = np.flatnonzero(has_lag & (pred >= 0))
    b = b[has_lag[pred[b]]]
    a, c = pred[b], succ[b]
    dab, dbc = gap[a], gap[b]
    y = (dbc * lag_median[a] - dab * lag_median[b]) / (dab + dbc)
    for i in range(b.size):
        w = dab[i] + dbc[i]
        equation([int(b[i]), int(a[i]), int(c[i])], [1.0, -dbc[i] / w, -dab[i] / w], float(y[i]))
    return _sparse_l1_fit(rows, cols, coef, target, n)


def _nearest(sorted_keys: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index of the key nearest to each query (keys sorted, at least one)."""
    j = np.searchsorted(sorted_keys, queries)
    left = np.clip(j - 1, 0, sorted_keys.size - 1)
    right = np.clip(j, 0, sorted_keys.size - 1)
    closer_left = np.abs(sorted_keys[left] - queries) <= np.abs(sorted_keys[right] - queries)
    return np.where(closer_left, left, right)


def _colocated(layout: Layout, lane: int, tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Sensors of line ``lane`` paired with their nearest sensor of line ``lane + 1``."""
    a = np.flatnonzero(layout.line == lane)
    b = np.flatnonzero(layout.line == lane + 1)
    b = b[np.argsort(layout.x_m[b], kind="stable")]
    if not a.size or not b.size:
        return a[:0], b[:0]
    j = _nearest(layout.x_m[b], layout.x_m[a])
    close = np.abs(layout.x_m[b][j] - layout.x_m[a]) < tolerance_m
    return a[close], b[j[close]]


def _mutual_nearest(ga, ta, gb, tb, lo, hi, *, forward: bool = False):
    """Pairs of events of streams a and b of one group that are each other's nearest.

    Groups are integers indexing ``lo`` and ``hi`` (seconds). With ``forward`` the b event
    must follow: it is the first b at least ``lo`` after the a event, and the a event the
    last one at least ``lo`` before it. Otherwise the two events are each other's nearest
    in time. Pairs whose ``t_b − t_a`` falls outside ``[lo, hi]`` are dropped. Returns the
    group and ``t_b − t_a`` of each pair.
    """
    if not ta.size or not tb.size:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    # One sorted key per group with the time inside it: groups lie further apart than any lag.
    t0 = min(ta.min(), tb.min())
    span = max(ta.max(), tb.max()) - t0 + 2.0 * float(np.max(np.abs([lo, hi]))) + 1.0
    ka, kb = ga * span + (ta - t0), gb * span + (tb - t0)
    oa, ob = np.argsort(ka, kind="stable"), np.argsort(kb, kind="stable")
    ka, kb, ga, gb = ka[oa], kb[ob], ga[oa], gb[ob]
    if forward:
        j = np.minimum(np.searchsorted(kb, ka + lo[ga]), kb.size - 1)
        back = np.searchsorted(ka, kb[j] - lo[gb[j]], side="right") - 1
    else:
        j = _nearest(kb, ka)
        back = _nearest(ka, kb[j])
    dt = kb[j] - ka
    ok = (gb[j] == ga) & (back == np.arange(ka.size)) & (dt >= lo[ga]) & (dt <= hi[ga])
    return ga[ok], dt[ok]


def _group_median(group: np.ndarray, values: np.ndarray, n_groups: int):
    """Median of ``values`` per group (NaN where empty) and the group sizes."""
    count = np.bincount(group, minlength=n_groups)
    median = np.full(n_groups, np.nan)
    if group.size:
        med = pd.Series(values).groupby(group).median()
        median[med.index.to_numpy()] = med.to_numpy()
    return median, count


def _sparse_l1_fit(rows, cols, coef, target, n: int, prior: float = 0.5) -> np.ndarray:
    """Offsets minimising Σ|A o − y| + prior·Σ|o| (NaN for sensors without evidence)."""
    offset = np.full(n, np.nan)
    m = len(target)
    if not m:
        return offset
    seen, local = np.unique(np.asarray(cols), return_inverse=True)
    k = seen.size
    A = sparse.csr_array((coef, (rows, local)), shape=(m, k))
    y = np.asarray(target)
    eye_m, eye_k = sparse.eye_array(m), sparse.eye_array(k)
    none_mk, none_km = sparse.csr_array((m, k)), sparse.csr_array((k, m))
    # Variables [o (free), u ≥ |A o − y|, v ≥ |o|].
    A_ub = sparse.vstack(
        [
            sparse.hstack([A, -eye_m, none_mk]),
            sparse.hstack([-A, -eye_m, none_mk]),
            sparse.hstack([eye_k, none_km, -eye_k]),
            sparse.hstack([-eye_k, none_km, -eye_k]),
        ]
    ).tocsc()
    b_ub = np.concatenate([y, -y, np.zeros(2 * k)])
    c = np.concatenate([np.zeros(k), np.ones(m), np.full(k, prior)])
    bounds = [(None, None)] * k + [(0, None)] * (m + k)
    fit = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
    if fit.status != 0:
        raise RuntimeError(f"clock-offset fit failed: {fit.message}")
    offset[seen] = fit.x[:k]
    return offset
