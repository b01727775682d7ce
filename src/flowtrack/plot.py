"""Pictures of trajectories: the time-space diagram traffic engineers read.

:func:`time_space` draws trajectories (truth or a result), one panel per lane;
:func:`result_time_space` draws a result over its detections; :func:`error_view` puts methods
side by side over the truth, with the detections where each one goes wrong about identity
(:func:`flowtrack.metrics.identity_events`); :func:`save_figure` writes any of them atomically.

matplotlib is an optional extra (``pip install flowtrack[plot]``); it is imported only when a
picture is drawn, so the rest of the package works without it.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from io import BytesIO
from pathlib import Path

import numpy as np
import pandas as pd

from flowtrack.io import Result, Truth
from flowtrack.layout import Layout

SPEED_LEVELS = 13
"""Colour steps of the speed scale of :func:`time_space`."""

EVENT_STYLE = {
    "break": dict(marker="o", facecolors="none", edgecolors="#1f4fd6", linewidths=1.0),
    "switch": dict(marker="x", c="#d62728", linewidths=1.2),
    "false": dict(marker="s", c="#ff8c00", edgecolors="k", linewidths=0.4),
}
"""Markers of the :data:`flowtrack.metrics.EVENTS` kinds in :func:`error_view`: a switch and a
break at the same detection (two vehicles swapping tracks) read as a cross in a circle."""

EVENT_AREA = {"break": 2.5, "switch": 1.0, "false": 1.2}
"""Marker area of each kind relative to a switch's."""

EVENT_LABEL = {
    "switch": "identity switch (track jumps to another vehicle)",
    "break": "track break (vehicle continues in another track)",
    "false": "false detection absorbed into a track",
}
"""Legend text of each event kind in :func:`error_view`."""


def _pyplot():
    try:
        import matplotlib

        # Headless by default (the CLI writes files), but a backend already chosen, by
        # MPLBACKEND (which Jupyter kernels set to their inline backend) or by setting pyplot
        # up first, is kept: switching it would stop a notebook from showing its figures.
        if not os.environ.get("MPLBACKEND") and "matplotlib.pyplot" not in sys.modules:
            matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("plots need matplotlib: pip install 'flowtrack[plot]'") from exc
    return plt


def _lane_segments(t, x, ids, value, pick, max_segments: int):
    """Line segments joining consecutive samples of one id that both lie in ``pick``.

    Returns the segments (n, 2, 2) in (t, x) and the mean ``value`` of each. Longer inputs
    than ``max_segments`` are thinned in time per id: every step-th sample is kept and kept
    samples are joined, except across gaps (a lane change out and back) longer than a few
    steps.
    """
    link = pick[:-1] & pick[1:] & (ids[1:] == ids[:-1])
    start = np.flatnonzero(link)
    step = max(1, int(np.ceil(start.size / max_segments)))
    if step > 1:
        keep = pick & (np.arange(t.size) % step == 0)
        keep |= pick & np.r_[True, ids[1:] != ids[:-1]]
        median_dt = np.median(np.diff(t)[link])
        t, x, value, ids = t[keep], x[keep], value[keep], ids[keep]
        start = np.flatnonzero((ids[1:] == ids[:-1]) & (np.diff(t) <= 3.0 * step * median_dt))
    seg = np.stack([np.c_[t[start], x[start]], np.c_[t[start + 1], x[start + 1]]], axis=1)
    return seg, 0.5 * (value[start] + value[start + 1])


def _sorted_samples(trajectories: pd.DataFrame, id_column: str):
    tr = trajectories.sort_values([id_column, "t"], kind="stable")
    return (
        tr["t"].to_numpy(dtype=float),
        tr["x_m"].to_numpy(dtype=float),
        pd.factorize(tr[id_column])[0],
        tr["lane"].to_numpy(),
        tr["speed_mps"].to_numpy(dtype=float),
    )


def _line_width(n_ids: int, n_lanes: int) -> float:
    # Thinner lines as vehicles crowd a panel, so platoons stay distinguishable.
    per_lane = max(1.0, n_ids / max(n_lanes, 1))
    return float(np.clip(12.0 / np.sqrt(per_lane), 0.15, 0.8))


def _thin(frame: pd.DataFrame, max_rows: int) -> pd.DataFrame:
    """Every k-th row, so that at most about ``max_rows`` remain (deterministic)."""
    step = max(1, int(np.ceil(len(frame) / max(max_rows, 1))))
    return frame.iloc[::step] if step > 1 else frame


def _limits(axes, t, x, t_range_s, x_range_m) -> None:
    if t_range_s is None and t.size:
        pad = 0.01 * max(t.max() - t.min(), 1.0)
        t_range_s = (t.min() - pad, t.max() + pad)
    if x_range_m is None and x.size:
        pad = 0.01 * max(x.max() - x.min(), 1.0)
        x_range_m = (x.min() - pad, x.max() + pad)
    for ax in np.ravel(axes):
        if t_range_s is not None:
            ax.set_xlim(*t_range_s)
        if x_range_m is not None:
            ax.set_ylim(*x_range_m)


def _inside(frame: pd.DataFrame, t_range_s, x_range_m) -> np.ndarray:
    keep = np.ones(len(frame), dtype=bool)
    if t_range_s is not None:
        keep &= frame["t"].between(*t_range_s).to_numpy()
    if x_range_m is not None:
        keep &= frame["x_m"].between(*x_range_m).to_numpy()
    return keep


def _in_ranges(frame: pd.DataFrame, t_range_s, x_range_m, id_column: str | None = None):
    """Rows inside the time span (s) and stretch of road (m); with ``id_column``, also each
    inside row's neighbours in time of the same id, so lines run on to the panel's edges."""
    if id_column is None:
        return frame[_inside(frame, t_range_s, x_range_m)]
    frame = frame.sort_values([id_column, "t"], kind="stable")
    inside = _inside(frame, t_range_s, x_range_m)
    ids = frame[id_column].to_numpy()
    same = ids[1:] == ids[:-1]
    near = inside.copy()
    near[:-1] |= inside[1:] & same
    near[1:] |= inside[:-1] & same
    return frame[near]


def time_space(
    trajectories: pd.DataFrame,
    *,
    id_column: str | None = None,
    lanes=None,
    points: pd.DataFrame | None = None,
    max_segments: int = 400_000,
    max_points: int = 200_000,
    speed_max_mps: float | None = None,
    title: str | None = None,
    t_range_s: tuple[float, float] | None = None,
    x_range_m: tuple[float, float] | None = None,
):
    """Time-space diagram per lane: time (s) on x, position (m) on y, colour = speed (m/s).

    Parameters
    ----------
    trajectories : DataFrame
        ``t`` (s), ``x_m`` (m), ``lane``, ``speed_mps`` (m/s) and an id column
        (``vehicle_id`` or ``track_id``), sorted or not.
    id_column : str, optional
        The id column; by default ``vehicle_id`` if present, else ``track_id``.
    lanes : sequence of int, optional
        Lanes to draw, one panel each (default: all, leftmost lane on top).
    points : DataFrame, optional
        Extra dots (e.g. detections placed on the road, :func:`detection_points`) with
        ``t`` (s), ``x_m`` (m), ``lane``, drawn under the lines: where lines cover them they
        were tracked, dots left in the open were not.
    max_segments : int
        Each panel draws at most about this many line segments; longer inputs are thinned in
        time per vehicle, so an hour of traffic stays readable and quick to draw.
    max_points : int
        At most about this many ``points`` per panel (every k-th is drawn beyond).
    speed_max_mps : float, optional
        Top of the colour scale, m/s (default: the 99th percentile of speed).
    title : str, optional
        Figure title.
    t_range_s, x_range_m : (float, float), optional
        Draw only this time span (s) and stretch of road (m): at an hour of a busy road the
        lines merge into a speed field, a few minutes show every vehicle.

    Returns
    -------
    matplotlib.figure.Figure

    Notes
    -----
    A segment joins two consecutive samples of one vehicle in one lane; a lane change ends
    the vehicle's line in one panel and starts it in the other. Lines and dots are rasterised
    so a PDF or SVG of an hour stays small.
    """
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    if id_column is None:
        id_column = "vehicle_id" if "vehicle_id" in trajectories.columns else "track_id"
    trajectories = _in_ranges(trajectories, t_range_s, x_range_m, id_column)
    if points is not None:
        points = _in_ranges(points, t_range_s, x_range_m)
    t, x, ids, lane, speed = _sorted_samples(trajectories, id_column)
    if lanes is None:
        lanes = np.unique(lane)[::-1]
    lanes = list(lanes)
    vmax = speed_max_mps or (float(np.quantile(speed, 0.99)) if speed.size else 1.0)
    norm = plt.Normalize(0.0, max(vmax, 1e-6))
    # Discrete steps (about 2 m/s on a motorway) read better than a continuous ramp and
    # survive the palette PNG of save_figure unchanged.
    cmap = plt.get_cmap("turbo_r", SPEED_LEVELS)
    width = _line_width(np.unique(ids).size, len(lanes))
    fig, axes = plt.subplots(
        len(lanes), 1, figsize=(11, 2.6 * len(lanes) + 1.0), sharex=True, squeeze=False
    )
    axes = axes[:, 0]
    for ax, ln in zip(axes, lanes, strict=True):
        seg, colour = _lane_segments(t, x, ids, speed, lane == ln, max_segments)
        lc = LineCollection(seg, cmap=cmap, norm=norm, linewidths=width, rasterized=True)
        lc.set_array(colour)
        ax.add_collection(lc)
        if points is not None and len(points):
            here = _thin(points[points["lane"] == ln], max_points)
            # Lighter as dots crowd, so an hour of detections does not blacken the panel.
            alpha = float(np.clip(0.6 * np.sqrt(20_000 / max(len(here), 1)), 0.1, 0.6))
            ax.scatter(
                here["t"], here["x_m"], s=1.0, c="k", lw=0, rasterized=True, alpha=alpha, zorder=0.5
            )
        ax.set_ylabel(f"lane {ln}\nposition x (m)")
        ax.grid(True, lw=0.3, alpha=0.5)
    _limits(axes, t, x, t_range_s, x_range_m)
    axes[-1].set_xlabel("time t (s)")
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=list(axes), label="speed (m/s)", fraction=0.03, pad=0.01)
    fig.suptitle(title or "time-space diagram (one line per vehicle, colour = speed)")
    return fig


def detection_points(detections: pd.DataFrame, sensors: pd.DataFrame | Layout) -> pd.DataFrame:
    """Detections placed on the road for :func:`time_space`'s ``points``.

    Returns ``det_id``, ``t`` (``t_on``, s), ``x_m`` (the sensor's position, m) and ``lane``
    (the lane the detection's line and side point to,
    :meth:`flowtrack.layout.Layout.apparent_lane`).
    """
    layout = sensors if isinstance(sensors, Layout) else Layout.from_frame(sensors)
    sensor = layout.index_of(detections["sensor_id"].to_numpy())
    return pd.DataFrame(
        {
            "det_id": detections["det_id"].to_numpy(),
            "t": detections["t_on"].to_numpy(dtype=float),
            "x_m": layout.x_m[sensor].astype(float),
            "lane": layout.apparent_lane(sensor, detections["side"].to_numpy()),
        }
    )


def result_time_space(
    result: Result,
    detections: pd.DataFrame,
    sensors: pd.DataFrame | Layout,
    *,
    title: str | None = None,
    **kwargs,
):
    """:func:`time_space` of a result's tracks over its detections (small black dots).

    ``kwargs`` go to :func:`time_space` (``max_segments``, ...); ``lanes`` defaults to every
    lane of the layout. Dots outside any line are detections the result left out (judged
    false) or that sit in another lane's panel than their track (a wrong side reading).
    """
    layout = sensors if isinstance(sensors, Layout) else Layout.from_frame(sensors)
    kwargs.setdefault("lanes", range(layout.n_lanes - 1, -1, -1))
    n_false = int((result.assignments["track_id"] == "").sum())
    return time_space(
        result.trajectories,
        id_column="track_id",
        points=detection_points(detections, layout),
        title=title
        or (
            f"result: {len(result.tracks)} tracks from {len(detections)} detections (dots), "
            f"{n_false} judged false; colour = speed"
        ),
        **kwargs,
    )


def error_view(
    results: Mapping[str, Result],
    truth: Truth,
    detections: pd.DataFrame,
    sensors: pd.DataFrame | Layout,
    *,
    lanes=None,
    t_range_s: tuple[float, float] | None = None,
    x_range_m: tuple[float, float] | None = None,
    max_segments: int = 200_000,
):
    """Where each method goes wrong about identity, side by side over the truth.

    One column per method (in ``results``' order), one row per lane (leftmost on top): the
    truth trajectories in light grey (time s on x, position m on y) and, marked, the
    detections of :func:`flowtrack.metrics.identity_events` — identity switches, track
    breaks, false detections absorbed into a track. Each column's title counts them.

    Parameters
    ----------
    results : mapping of str to flowtrack.io.Result
        Method name → its result on ``detections``, e.g. ``{"flow": ..., "km": ...}``.
    truth : flowtrack.io.Truth
        The case's truth; it needs ``trajectories`` for the grey lines.
    detections, sensors : DataFrame
        The case's detections and layout.
    lanes : sequence of int, optional
        Lanes to draw (default: all).
    t_range_s, x_range_m : (float, float), optional
        Draw only this time span (s) and stretch of road (m); counts in the titles are over
        the whole case.
    max_segments : int
        Most grey line segments per panel (see :func:`time_space`).

    Returns
    -------
    matplotlib.figure.Figure
    """
    from flowtrack.metrics import EVENTS, identity_events

    plt = _pyplot()
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    layout = sensors if isinstance(sensors, Layout) else Layout.from_frame(sensors)
    if truth.trajectories is None:
        raise ValueError("error_view needs truth trajectories")
    truth_traj = _in_ranges(truth.trajectories, t_range_s, x_range_m, "vehicle_id")
    t, x, ids, lane, speed = _sorted_samples(truth_traj, "vehicle_id")
    if lanes is None:
        lanes = range(layout.n_lanes)
    lanes = sorted(lanes, reverse=True)
    width = max(_line_width(np.unique(ids).size, len(lanes)), 0.3)
    methods = list(results)
    fig, axes = plt.subplots(
        len(lanes),
        len(methods),
        figsize=(6.0 * len(methods) + 1.0, 2.4 * len(lanes) + 1.4),
        sharex=True,
        sharey=True,
        squeeze=False,
    )
    segments = {ln: _lane_segments(t, x, ids, speed, lane == ln, max_segments)[0] for ln in lanes}
    events = {m: identity_events(results[m], truth, detections, layout) for m in methods}
    shown = {m: _in_ranges(e, t_range_s, x_range_m) for m, e in events.items()}
    # Smaller markers as a panel fills up (one size for all, so panels compare).
    most = max([(e["lane"] == ln).sum() for e in shown.values() for ln in lanes], default=0)
    size = float(np.clip(22.0 * np.sqrt(150.0 / max(most, 1)), 3.0, 22.0))
    for j, method in enumerate(methods):
        counts = events[method]["event"].value_counts()
        for i, ln in enumerate(lanes):
            ax = axes[i, j]
            ax.add_collection(
                LineCollection(segments[ln], colors="0.78", linewidths=width, rasterized=True)
            )
            here = shown[method][shown[method]["lane"] == ln]
            for kind, style in EVENT_STYLE.items():
                pick = here[here["event"] == kind]
                area = size * EVENT_AREA[kind]
                ax.scatter(pick["t"], pick["x_m"], s=area, alpha=0.9, zorder=3, **style)
            ax.grid(True, lw=0.3, alpha=0.5)
            if j == 0:
                ax.set_ylabel(f"lane {ln}\nposition x (m)")
        axes[0, j].set_title(
            f"{method}: "
            + ", ".join(f"{int(counts.get(k, 0))} {k}" for k in EVENTS)
            + " (whole case)",
            fontsize=10,
        )
        axes[-1, j].set_xlabel("time t (s)")
    _limits(axes, t, x, t_range_s, x_range_m)
    handles = [Line2D([], [], color="0.78", lw=2, label="truth trajectory")] + [
        Line2D(
            [],
            [],
            ls="",
            marker=EVENT_STYLE[k]["marker"],
            markerfacecolor=EVENT_STYLE[k].get("facecolors", EVENT_STYLE[k].get("c")),
            markeredgecolor=EVENT_STYLE[k].get("edgecolors", EVENT_STYLE[k].get("c")),
            markeredgewidth=EVENT_STYLE[k]["linewidths"],
            markersize=6 * np.sqrt(EVENT_AREA[k]),
            label=EVENT_LABEL[k],
        )
        for k in EVENTS
    ]
    ncol = len(handles) if len(methods) > 1 else 2  # one column of panels is narrow
    fig.legend(handles=handles, loc="lower center", ncol=ncol, frameon=False)
    fig.suptitle("identity errors per method over the truth (grey)")
    legend_in = 0.32 * -(-len(handles) // ncol)  # its rows, inches
    fig.tight_layout(rect=(0, legend_in / fig.get_figheight(), 1, 0.97))
    return fig


def save_figure(path, fig, *, dpi: int = 130) -> Path:
    """Write ``fig`` to ``path`` (PNG, PDF or SVG by its suffix) atomically, then close it.

    The picture goes to a temporary file beside ``path`` and is renamed into place, so a
    reader never sees half a file. A PNG is stored with a 256-colour palette (Pillow's fast
    octree, Pillow being a matplotlib dependency): on the time-space diagrams a fifth to a
    third of the full-colour size, with no difference visible.
    """
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        if path.suffix.lower() == ".png":
            from PIL import Image

            buffer = BytesIO()
            fig.savefig(buffer, dpi=dpi, bbox_inches="tight", format="png")
            picture = Image.open(buffer).convert("RGB")
            picture.quantize(256, method=Image.Quantize.FASTOCTREE).save(
                tmp, format="png", optimize=True
            )
        else:
            fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
        tmp.replace(path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path


def save_time_space(path, trajectories: pd.DataFrame, *, dpi: int = 130, **kwargs) -> Path:
    """Draw :func:`time_space` and write it to ``path`` (:func:`save_figure`)."""
    return save_figure(path, time_space(trajectories, **kwargs), dpi=dpi)
