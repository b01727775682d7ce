"""Pictures of trajectories: the time-space diagram traffic engineers read.

matplotlib is an optional extra (``pip install flowtrack[plot]``); it is imported only when a
picture is drawn, so the rest of the package works without it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("plots need matplotlib: pip install 'flowtrack[plot]'") from exc
    return plt


def time_space(
    trajectories: pd.DataFrame,
    *,
    id_column: str | None = None,
    lanes=None,
    points: pd.DataFrame | None = None,
    max_segments: int = 400_000,
    speed_max_mps: float | None = None,
    title: str | None = None,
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
        Extra dots (e.g. detections placed on the road) with ``t``, ``x_m``, ``lane``.
    max_segments : int
        Each panel draws at most about this many line segments; longer inputs are thinned in
        time per vehicle, so an hour of traffic stays readable and quick to draw.
    speed_max_mps : float, optional
        Top of the colour scale, m/s (default: the 99th percentile of speed).
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure

    Notes
    -----
    A segment joins two consecutive samples of one vehicle in one lane; a lane change ends
    the vehicle's line in one panel and starts it in the other. Lines are rasterised so a
    PDF or SVG of an hour stays small.
    """
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    if id_column is None:
        id_column = "vehicle_id" if "vehicle_id" in trajectories.columns else "track_id"
    tr = trajectories.sort_values([id_column, "t"], kind="stable")
    ids = pd.factorize(tr[id_column])[0]
    t = tr["t"].to_numpy(dtype=float)
    x = tr["x_m"].to_numpy(dtype=float)
    lane = tr["lane"].to_numpy()
    speed = tr["speed_mps"].to_numpy(dtype=float)
    if lanes is None:
        lanes = np.unique(lane)[::-1]
    lanes = list(lanes)
    vmax = speed_max_mps or (float(np.quantile(speed, 0.99)) if speed.size else 1.0)
    norm = plt.Normalize(0.0, max(vmax, 1e-6))
    cmap = plt.get_cmap("turbo_r")

    # Thinner lines as vehicles crowd a panel, so platoons stay distinguishable.
    per_lane = max(1, np.unique(ids).size / max(len(lanes), 1))
    width = float(np.clip(12.0 / np.sqrt(per_lane), 0.15, 0.8))
    fig, axes = plt.subplots(
        len(lanes), 1, figsize=(11, 2.6 * len(lanes) + 1.0), sharex=True, squeeze=False
    )
    axes = axes[:, 0]
    for ax, ln in zip(axes, lanes, strict=True):
        pick = lane == ln
        # Segments between consecutive samples of one vehicle that stay in this lane.
        link = pick[:-1] & pick[1:] & (ids[1:] == ids[:-1])
        start = np.flatnonzero(link)
        step = max(1, int(np.ceil(start.size / max_segments)))
        if step > 1:
            # Thin per vehicle: keep every step-th sample, join kept samples.
            keep = pick & (np.arange(t.size) % step == 0)
            keep |= pick & np.r_[True, ids[1:] != ids[:-1]]
            kt, kx, ks, ki = t[keep], x[keep], speed[keep], ids[keep]
            same = ki[1:] == ki[:-1]
            # A gap longer than a few kept steps is a lane change out and back: do not bridge.
            dt_ok = np.diff(kt) <= 3.0 * step * np.median(np.diff(t)[link]) if link.any() else same
            start = np.flatnonzero(same & dt_ok)
            seg = np.stack(
                [np.c_[kt[start], kx[start]], np.c_[kt[start + 1], kx[start + 1]]], axis=1
            )
            colour = 0.5 * (ks[start] + ks[start + 1])
        else:
            seg = np.stack([np.c_[t[start], x[start]], np.c_[t[start + 1], x[start + 1]]], axis=1)
            colour = 0.5 * (speed[start] + speed[start + 1])
        lc = LineCollection(seg, cmap=cmap, norm=norm, linewidths=width, rasterized=True)
        lc.set_array(colour)
        ax.add_collection(lc)
        if points is not None and len(points):
            here = points[points["lane"] == ln]
            ax.scatter(here["t"], here["x_m"], s=1.5, c="k", lw=0, rasterized=True, alpha=0.5)
        ax.set_ylabel(f"lane {ln}\nposition x (m)")
        ax.grid(True, lw=0.3, alpha=0.5)
    if t.size:
        xpad = 0.01 * max(t.max() - t.min(), 1.0)
        ypad = 0.01 * max(x.max() - x.min(), 1.0)
        for ax in axes:
            ax.set_xlim(t.min() - xpad, t.max() + xpad)
            ax.set_ylim(x.min() - ypad, x.max() + ypad)
    axes[-1].set_xlabel("time t (s)")
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=list(axes), label="speed (m/s)", fraction=0.03, pad=0.01)
    fig.suptitle(title or "time-space diagram (one line per vehicle, colour = speed)")
    return fig


def save_time_space(path, trajectories: pd.DataFrame, *, dpi: int = 130, **kwargs) -> Path:
    """Draw :func:`time_space` and write it to ``path`` (PNG, PDF or SVG by its suffix)."""
    plt = _pyplot()
    fig = time_space(trajectories, **kwargs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")
        tmp.replace(path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path
