"""Pictures: figure structure (panels, legend, what is drawn where), thinning, atomic writes."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import make_event_case, make_result

pytest.importorskip("matplotlib")
import matplotlib.pyplot as plt
from matplotlib.collections import LineCollection, PathCollection

from flowtrack import plot

START = {"A": 1.0, "B": 1.5, "C": 10.0, "D": 20.0, "E": 30.0}


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _truth_trajectories() -> pd.DataFrame:
    """Each vehicle of :func:`make_event_case` at 15 m/s in lane 0, 1 Hz, x = 0 at its start."""
    frames = []
    for v, t0 in START.items():
        t = t0 + np.arange(-1.0, 6.0)
        frames.append(
            pd.DataFrame(
                {"vehicle_id": v, "t": t, "x_m": 15.0 * (t - t0), "y_m": 1.75, "lane": 0}
            ).assign(speed_mps=15.0)
        )
    return pd.concat(frames, ignore_index=True)


def _offsets(ax) -> np.ndarray:
    """(t, x) of every dot drawn on ``ax``."""
    found = [c.get_offsets() for c in ax.collections if isinstance(c, PathCollection)]
    return np.concatenate(found) if found else np.zeros((0, 2))


def _n_segments(ax) -> int:
    return sum(len(c.get_segments()) for c in ax.collections if isinstance(c, LineCollection))


def test_time_space_one_panel_per_lane_with_a_speed_colour_bar():
    traj = _truth_trajectories()
    traj.loc[traj["vehicle_id"] == "E", "lane"] = 1
    fig = plot.time_space(traj)
    panels, bar = fig.axes[:2], fig.axes[2]
    assert len(fig.axes) == 3
    assert [ax.get_ylabel() for ax in panels] == [
        "lane 1\nposition x (m)",
        "lane 0\nposition x (m)",
    ]
    assert panels[-1].get_xlabel() == "time t (s)" and bar.get_ylabel() == "speed (m/s)"
    # Six segments per vehicle of seven samples: E alone in lane 1, the other four in lane 0.
    assert [_n_segments(ax) for ax in panels] == [6, 24]


def test_time_space_zoom_draws_only_inside():
    traj = _truth_trajectories()
    fig = plot.time_space(traj, t_range_s=(0.0, 8.0), x_range_m=(0.0, 50.0))
    # A and B only: their samples at 0-45 m and the neighbours at -15 m and 60 m, so the
    # lines run on to the panel's edges (five segments each); C starts at 9 s.
    assert _n_segments(fig.axes[0]) == 10
    assert fig.axes[0].get_xlim() == (0.0, 8.0) and fig.axes[0].get_ylim() == (0.0, 50.0)


def test_time_space_thins_long_inputs():
    t = np.arange(0.0, 3600.0, 0.5)
    traj = pd.DataFrame({"track_id": "T1", "t": t, "x_m": 10.0 * t, "lane": 0, "speed_mps": 10.0})
    fig = plot.time_space(traj, max_segments=500)
    n = _n_segments(fig.axes[0])
    assert 250 <= n <= 500


def test_result_time_space_draws_every_detection_as_a_dot():
    result, truth, detections, sensors = make_event_case()
    result = make_result(truth, {"X": ["a1", "a2"]}, trajectories=_truth_trajectories()[:3])
    result.trajectories["track_id"] = "X"
    fig = plot.result_time_space(result, detections, sensors)
    dots = _offsets(fig.axes[0])
    # Every detection reads lane 0 (line 0, side +1); two lanes drawn: lane 0 is the lower one.
    assert len(fig.axes) == 2 + 1
    assert _offsets(fig.axes[1]).shape == (len(detections), 2)
    assert dots.shape == (0, 2)
    points = plot.detection_points(detections, sensors).set_index("det_id")
    assert points.loc["c3", ["t", "x_m", "lane"]].tolist() == [12.0, 30.0, 0]


def test_error_view_side_by_side_with_the_events_marked():
    result, truth, detections, sensors = make_event_case(_truth_trajectories())
    perfect = make_result(
        truth,
        {v: truth.detections.loc[truth.detections["vehicle_id"] == v, "det_id"].tolist()
         for v in START},
    )  # fmt: skip
    fig = plot.error_view({"flow": perfect, "km": result}, truth, detections, sensors)
    axes = np.array(fig.axes).reshape(2, 2)  # rows lanes 1, 0; columns flow, km
    assert [ax.get_title() for ax in axes[0]] == [
        "flow: 0 switch, 0 break, 0 false (whole case)",
        "km: 3 switch, 3 break, 1 false (whole case)",
    ]
    assert [ax.get_xlabel() for ax in axes[1]] == ["time t (s)"] * 2
    assert axes[1, 0].get_ylabel() == "lane 0\nposition x (m)"
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels[0] == "truth trajectory" and len(labels) == 4
    assert {lab.split(" ")[0] for lab in labels[1:]} == {"identity", "track", "false"}
    # Grey truth in every panel of lane 0; km's markers at a3, b3 (twice each), e1, c3, f1.
    assert _n_segments(axes[1, 0]) == _n_segments(axes[1, 1]) == 5 * 6
    assert _offsets(axes[1, 0]).size == 0 and _offsets(axes[0, 1]).size == 0
    marked = sorted(map(tuple, _offsets(axes[1, 1]).tolist()))
    a3, b3, c3, e1, f1 = (3.0, 30.0), (3.5, 30.0), (12.0, 30.0), (30.0, 0.0), (3.2, 30.0)
    assert marked == sorted([a3, a3, b3, b3, c3, e1, f1])


def test_error_view_zoom_keeps_only_what_is_inside():
    result, truth, detections, sensors = make_event_case(_truth_trajectories())
    fig = plot.error_view(
        {"km": result}, truth, detections, sensors, lanes=[0], t_range_s=(0.0, 5.0)
    )
    (ax,) = fig.axes
    assert ax.get_xlim() == (0.0, 5.0)
    assert len(_offsets(ax)) == 5  # a3, b3 twice each and f1; c3 and e1 are later


def test_error_view_needs_truth_trajectories():
    result, truth, detections, sensors = make_event_case()
    with pytest.raises(ValueError, match="truth trajectories"):
        plot.error_view({"km": result}, truth, detections, sensors)


def test_save_figure_writes_atomically(tmp_path):
    path = plot.save_time_space(tmp_path / "pics" / "ts.png", _truth_trajectories())
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in path.parent.iterdir()] == ["ts.png"]
    from PIL import Image

    with Image.open(path) as picture:
        assert picture.mode == "P"  # a 256-colour palette
    pdf = plot.save_figure(tmp_path / "ts.pdf", plot.time_space(_truth_trajectories()))
    assert pdf.read_bytes()[:5] == b"%PDF-"
