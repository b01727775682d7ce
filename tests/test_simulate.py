import tomllib

import numpy as np
import pandas as pd
import pytest

from flowtrack import io
from flowtrack.cli import main
from flowtrack.simulate import ConfigError, build_config, config_text, load_config, simulate

SMALL = {"duration_s": 60.0, "road": {"length_m": 300.0}, "traffic": {"warmup_s": 30.0}}


@pytest.fixture(scope="module")
def small_case():
    return simulate(**SMALL, seed=7)


def test_same_seed_gives_byte_identical_files(tmp_path, small_case):
    small_case.write(tmp_path / "a")
    simulate(**SMALL, seed=7).write(tmp_path / "b")
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert "detections.csv" in names and "truth_trajectories.csv" in names
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    simulate(**SMALL, seed=8).write(tmp_path / "c")
    assert (tmp_path / "a/detections.csv").read_bytes() != (
        tmp_path / "c/detections.csv"
    ).read_bytes()


def test_written_case_reads_back_as_the_contract(tmp_path, small_case):
    small_case.write(tmp_path)
    case = io.read_case(tmp_path)
    assert len(case.detections) == len(small_case.detections)
    pd.testing.assert_frame_equal(
        case.truth.vehicles.reset_index(drop=True),
        small_case.truth.vehicles.reset_index(drop=True),
        check_dtype=False,
    )
    det = case.detections
    assert det["t_on"].is_monotonic_increasing
    assert (det["t_on"] >= 0).all() and (det["t_off"] <= 60.0).all()
    # Ids follow time, not vehicles.
    assert list(det["det_id"]) == sorted(det["det_id"])
    n_det = case.truth.detections.query("vehicle_id != ''")["vehicle_id"].value_counts()
    v = case.truth.vehicles.set_index("vehicle_id")["n_det"]
    assert (v.reindex(n_det.index) == n_det).all()
    traj = case.truth.trajectories
    assert np.allclose(np.diff(np.sort(traj["t"].unique())), 1.0)


def test_scenarios_and_overrides():
    cfg = build_config({"scenario": "stopgo", "road": {"length_m": 800.0}})
    assert cfg.traffic.closure is not None and cfg.traffic.closure.x_start_m == 600.0
    assert build_config({"scenario": "dense"}).traffic.demand_veh_h_lane == 1900.0
    assert (
        build_config({"traffic": {"classes": {"car": {"share": 0.5}}}})
        .traffic.classes["car"]
        .length_m
        == 4.5
    )
    with pytest.raises(ConfigError, match=r"unknown setting sensing\.mis_rate"):
        build_config({"sensing": {"mis_rate": 0.1}})
    with pytest.raises(ConfigError, match="scenario"):
        build_config({"scenario": "jam"})


def test_printed_config_reads_back(tmp_path):
    text = config_text(build_config({"scenario": "stopgo"}))
    assert "GUESS" in text and "sensing.md" in text
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert load_config(path) == build_config({"scenario": "stopgo"})
    assert tomllib.loads(text)["sensing"]["miss_rate"] == 0.01
    yaml_path = tmp_path / "c.yaml"
    yaml_path.write_text("scenario: dense\nsensing:\n  miss_rate: 0.05\n")
    cfg = load_config(yaml_path)
    assert cfg.sensing.miss_rate == 0.05 and cfg.traffic.demand_veh_h_lane == 1900.0


def test_cli_simulate(tmp_path, capsys):
    out = tmp_path / "case"
    code = main(
        [
            "simulate",
            "-o",
            str(out),
            "--duration",
            "30s",
            "--length",
            "200m",
            "--spacing",
            "10m",
            "--seed",
            "2",
            "--plot",
        ]
    )
    assert code == 0
    assert (out / "time_space.png").stat().st_size > 10_000
    sensors = io.read_sensors(out / "sensors.csv")
    assert np.allclose(np.diff(sensors[sensors["line"] == 0]["x_m"]), 10.0, atol=1.5)
    assert '"detections"' in capsys.readouterr().out
    assert main(["simulate", "-o", str(out), "--duration", "soon"]) == 2
    assert main(["simulate", "-o", str(out), "--lanes", "0"]) == 2
    assert main(["simulate", "--print-config"]) == 0
    assert main(["simulate", "-o", str(out), "--config", str(tmp_path / "none.toml")]) == 2
