from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from flowtrack.external import lateral_positions, read_ngsim, read_sumo_fcd, read_trajectories
from flowtrack.io import ContractError
from flowtrack.simulate import ConfigError, simulate

NGSIM = Path(__file__).resolve().parents[2] / "shared/data/ngsim-i80-coifman-li-2017"
NGSIM_FILE = NGSIM / "trajectories.csv.gz"
if not NGSIM_FILE.exists():  # the worktree layout: /work/<tree>/tests and /work/shared
    NGSIM_FILE = Path("/work/shared/data/ngsim-i80-coifman-li-2017/trajectories.csv.gz")


def ngsim_table(tmp_path):
    """Two vehicles at 10 Hz: one keeps lane 2, one changes 2 → 1 at t = 2.05 s; a ramp car."""
    t = np.arange(0, 4.01, 0.1)
    rows = [
        pd.DataFrame({"Vehicle_ID": 5, "t_s": t, "y_m": 10 + 10 * t, "Lane_ID": 2}),
        pd.DataFrame(
            {"Vehicle_ID": 7, "t_s": t, "y_m": 5 + 8 * t, "Lane_ID": np.where(t < 2.05, 2, 1)}
        ),
        pd.DataFrame({"Vehicle_ID": 9, "t_s": t, "y_m": 8 * t, "Lane_ID": 9}),
    ]
    path = tmp_path / "ng.csv"
    pd.concat(rows).to_csv(path, index=False)
    return path


def test_ngsim_reader_maps_lanes_bumpers_and_lane_changes(tmp_path):
    tr, veh = read_ngsim(ngsim_table(tmp_path), lane_width_m=3.5, lc_duration_s=2.0, seed=1)
    assert set(tr["vehicle_id"]) == {5, 7}  # the ramp vehicle is dropped
    # Lane 1 is the leftmost: with lanes 1–2, Lane_ID 2 is our lane 0.
    assert set(tr.loc[tr["vehicle_id"] == 5, "lane"]) == {0}
    length = veh.set_index("vehicle_id")["length_m"]
    five = tr[tr["vehicle_id"] == 5]
    assert np.allclose(five["x_m"], 10 + 10 * five["t"] + length[5])  # front = rear + length
    assert np.allclose(five["speed_mps"], 10.0)
    seven = tr[tr["vehicle_id"] == 7].set_index("t")["y_m"]
    assert seven.iloc[0] == pytest.approx(1.75) and seven.iloc[-1] == pytest.approx(5.25)
    middle = seven[(seven.index > 0.5) & (seven.index < 3.5)]
    assert (np.diff(middle.to_numpy()) >= 0).all() and middle.between(1.75, 5.25).all()
    assert read_ngsim(ngsim_table(tmp_path), lc_duration_s=2.0, seed=1)[1].equals(veh)


def test_lateral_positions_without_changes_are_lane_centres():
    y = lateral_positions(np.zeros(5), np.arange(5.0), np.array([1] * 5), 3.5, 5.0)
    assert np.allclose(y, 5.25)


def test_missing_column_is_a_contract_error(tmp_path):
    path = tmp_path / "bad.csv"
    pd.DataFrame({"Vehicle_ID": [1], "t_s": [0.0], "Lane_ID": [1]}).to_csv(path, index=False)
    with pytest.raises(ContractError, match="y_m"):
        read_ngsim(path)


FCD = """<?xml version="1.0" encoding="UTF-8"?>
<fcd-export>
  <timestep time="0.00">
    <vehicle id="a" x="10.00" type="DEFAULT_VEHTYPE" speed="20.00" pos="10.00" lane="e0_0"/>
  </timestep>
  <timestep time="1.00">
    <vehicle id="a" x="30.00" type="DEFAULT_VEHTYPE" speed="20.00" pos="30.00" lane="e0_0"/>
    <vehicle id="t1" x="5.00" type="truck" speed="15.00" pos="5.00" lane="e0_1"/>
  </timestep>
  <timestep time="2.00">
    <vehicle id="a" x="50.00" type="DEFAULT_VEHTYPE" speed="20.00" pos="50.00" lane="e0_0"/>
    <vehicle id="t1" x="20.00" type="truck" speed="15.00" pos="20.00" lane="e0_1"/>
  </timestep>
</fcd-export>
"""


def test_sumo_fcd_xml_and_csv_agree(tmp_path):
    xml = tmp_path / "fcd.xml"
    xml.write_text(FCD)
    tr, veh = read_sumo_fcd(xml)
    assert list(veh["vtype"]) == ["car", "truck"]
    assert tr.loc[tr["vehicle_id"] == "t1", "lane"].eq(1).all()
    assert np.allclose(tr.loc[tr["vehicle_id"] == "a", "x_m"], [10, 30, 50])
    header = "timestep_time;vehicle_id;vehicle_x;vehicle_type;vehicle_speed;vehicle_lane\n"
    body = "".join(
        f"{r.t};{r.vehicle_id};{r.x_m};{'truck' if r.vehicle_id == 't1' else 'DEFAULT_VEHTYPE'};"
        f"{r.speed_mps};e0_{r.lane}\n"
        for r in tr.itertuples()
    )
    csv = tmp_path / "fcd.csv"
    csv.write_text(header + body)
    tr2, veh2 = read_trajectories(csv, lane_width_m=3.2)
    pd.testing.assert_frame_equal(tr, tr2, check_dtype=False)
    assert list(veh2["vtype"]) == ["car", "truck"]


def test_sumo_fcd_rows_without_poslat_ride_the_lane_centre(tmp_path):
    # posLat appears only from the second vehicle on: earlier rows get none, not a shifted one.
    xml = tmp_path / "fcd.xml"
    xml.write_text(
        '<fcd-export><timestep time="0.0">'
        '<vehicle id="a" x="10" type="car" speed="20" lane="e0_0"/>'
        '<vehicle id="b" x="5" type="car" speed="20" lane="e0_1" posLat="0.4"/>'
        '</timestep><timestep time="1.0">'
        '<vehicle id="a" x="30" type="car" speed="20" lane="e0_0" posLat="-0.2"/>'
        "</timestep></fcd-export>"
    )
    tr, _ = read_sumo_fcd(xml, lane_width_m=3.0)
    y = tr.set_index(["vehicle_id", "t"])["y_m"]
    assert y["a", 0.0] == pytest.approx(0.5 * 3.0)
    assert y["b", 0.0] == pytest.approx(1.5 * 3.0 + 0.4)
    assert y["a", 1.0] == pytest.approx(0.5 * 3.0 - 0.2)


def test_sumo_fcd_drives_the_sensor_model(tmp_path):
    # String vehicle ids (SUMO's) go through the truth tables as well as NGSIM's integers.
    t = np.arange(0.0, 12.01, 0.1)
    steps = "".join(
        f'<timestep time="{s:.1f}"><vehicle id="car.{i}" x="{20 * s - 40 * i:.2f}" type="car"'
        f' speed="20" lane="e0_{i % 2}"/></timestep>'
        for s in t
        for i in range(3)
    )
    xml = tmp_path / "fcd.xml"
    xml.write_text(f"<fcd-export>{steps}</fcd-export>")
    sim = simulate(trajectories=str(xml), layout={"spacing_m": 15.0})
    assert set(sim.truth.vehicles["vehicle_id"]) == {"car.0", "car.1", "car.2"}
    seen = sim.truth.detections.loc[sim.truth.detections["kind"] == "vehicle", "vehicle_id"]
    assert set(seen) == {"car.0", "car.1", "car.2"}


def _fcd(tmp_path, cars, end_s):
    """An FCD file of cars ``(id, start s, start m, end m)`` at 20 m/s in lane 0, 0.5 s steps."""
    steps = []
    for s in np.arange(0.0, end_s + 0.01, 0.5):
        rows = "".join(
            f'<vehicle id="{c}" x="{x0 + 20 * (s - t0):.1f}" type="car" speed="20" lane="e0_0"/>'
            for c, t0, x0, x1 in cars
            if s >= t0 and x0 + 20 * (s - t0) <= x1
        )
        steps.append(f'<timestep time="{s:.1f}">{rows}</timestep>')
    path = tmp_path / "fcd.xml"
    path.write_text(f"<fcd-export>{''.join(steps)}</fcd-export>")
    return str(path)


def test_sensors_span_the_stretch_most_vehicles_are_recorded_on(tmp_path):
    # Ten cars recorded whole from 0 m: eight to 200 m, one to 250 m, one to 300 m. A car on
    # the road when the recording starts and one still on it at its end do not count.
    cars = [("early", 0.0, 100.0, 400.0), ("late", 45.0, 0.0, 400.0)]
    cars += [(f"c{i}", 3.0 + 2 * i, 0.0, 200.0) for i in range(8)]
    cars += [("c8", 19.0, 0.0, 250.0), ("c9", 21.0, 0.0, 300.0)]
    fcd = _fcd(tmp_path, cars, end_s=50.0)

    def span(coverage):
        x = simulate(trajectories=fcd, trajectories_coverage=coverage).sensors["x_m"]
        return x.min(), x.max()

    low, high = span(0.9)  # the default
    assert low >= -0.5 and high <= 200.5
    assert 245.0 < span(0.05)[1] <= 277.5  # the 0.95 quantile of the last positions
    assert span(0.0)[1] > 380.0  # every recorded position, the two cut cars' too
    with pytest.raises(ConfigError, match="trajectories_coverage"):
        simulate(trajectories=fcd, trajectories_coverage=1.0)


def test_sensor_span_falls_back_or_fails_clearly(tmp_path):
    # Every car cut by the recording's time: nothing says where its extent cuts them.
    cut = _fcd(tmp_path, [("a", 0.0, 0.0, 400.0), ("b", 0.0, 100.0, 400.0)], end_s=10.0)
    assert simulate(trajectories=cut).sensors["x_m"].max() > 280.0
    # Two whole cars on stretches that do not meet: no stretch is covered by nine in ten.
    apart = _fcd(
        tmp_path, [("x", 0.0, 0.0, 10.0), ("a", 3.0, 0.0, 50.0), ("b", 6.0, 150.0, 200.0),
                   ("y", 19.0, 0.0, 10.0)], end_s=20.0,
    )  # fmt: skip
    with pytest.raises(ConfigError, match="no stretch is covered"):
        simulate(trajectories=apart)


@pytest.mark.skipif(not NGSIM_FILE.exists(), reason="shared NGSIM data not present")
def test_real_ngsim_drives_the_sensor_model():
    sim = simulate(trajectories=str(NGSIM_FILE), duration_s=120.0, layout={"spacing_m": 12.0})
    assert sorted(sim.sensors["line"].unique()) == list(range(7))  # 6 lanes
    assert len(sim.detections) > 1000
    kinds = sim.truth.detections["kind"].value_counts()
    assert kinds["vehicle"] > 0.9 * len(sim.detections)
    assert (sim.truth.trajectories["speed_mps"] < 5).mean() > 0.05
