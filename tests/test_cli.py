"""The command line: ``evaluate`` and ``validate``, exit codes 0 / 1 / 2, one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from flowtrack import cli, io, metrics

SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture
def case(tmp_path):
    """A one-lane case (4 sensors) with two vehicles and one false detection, and a result.

    Vehicle A passes x = 0 m at 1 s and x = 15 m at 2 s, B at 5 s and 6 s (15 m/s); a false
    detection at b (3 s). Track k1 holds A and the false detection, k2 holds B.
    """
    folder = tmp_path / "case"
    sensors = pd.DataFrame(
        {"sensor_id": ["a", "b", "c", "d"], "x_m": [0.0, 15, 0, 15], "y_m": [0.0, 0, 3.5, 3.5]}
    )
    rows = [
        ("A1", "a", 1.0, 1),
        ("A2", "c", 1.0, -1),
        ("A3", "b", 2.0, 1),
        ("A4", "d", 2.0, -1),
        ("F1", "b", 3.0, 1),
        ("B1", "a", 5.0, 1),
        ("B2", "c", 5.0, -1),
        ("B3", "b", 6.0, 1),
        ("B4", "d", 6.0, -1),
    ]
    detections = pd.DataFrame(rows, columns=["det_id", "sensor_id", "t_on", "side"])
    detections["t_off"] = detections["t_on"] + 0.4
    detections["strength_nT"] = 80.0
    det_ids = detections["det_id"]
    truth_detections = pd.DataFrame(
        {
            "det_id": det_ids,
            "vehicle_id": [d[0] if d[0] != "F" else "" for d in det_ids],
            "kind": ["false" if d[0] == "F" else "vehicle" for d in det_ids],
        }
    )
    vehicles = pd.DataFrame(
        {"vehicle_id": ["A", "B"], "vtype": "car", "length_m": 4.5, "n_det": [4, 4]}
    )
    t = [0.0, 1, 2, 3, 4, 5, 6, 7]
    trajectories = pd.DataFrame(
        {
            "vehicle_id": ["A"] * 4 + ["B"] * 4,
            "t": t,
            "x_m": [15.0 * (ti - 1) for ti in t[:4]] + [15.0 * (ti - 5) for ti in t[4:]],
            "y_m": 1.75,
            "lane": 0,
            "speed_mps": 15.0,
        }
    )
    io.write_tables(
        {
            folder / "sensors.csv": sensors,
            folder / "detections.csv": detections,
            folder / "truth_detections.csv": truth_detections,
            folder / "truth_vehicles.csv": vehicles,
            folder / "truth_trajectories.csv": trajectories,
        }
    )
    track = {"A": "k1", "F": "k1", "B": "k2"}
    assignments = pd.DataFrame({"det_id": det_ids, "track_id": [track[d[0]] for d in det_ids]})
    tracks = pd.DataFrame(
        {
            "track_id": ["k1", "k2"],
            "t_start": [1.0, 5.0],
            "t_end": [3.0, 6.0],
            "x_start_m": [0.0, 0.0],
            "x_end_m": [15.0, 15.0],
            "n_detections": [5, 4],
            "mean_speed_mps": [15.0, 15.0],
            "lane_changes": [0, 0],
        }
    )
    result_traj = pd.DataFrame(
        {
            "track_id": ["k1", "k1", "k1", "k2", "k2"],
            "t": [1.0, 2.0, 3.0, 5.0, 6.0],
            "x_m": [0.0, 15.0, 15.0, 0.0, 15.0],
            "lane": 0,
            "speed_mps": [15.0, 15.0, 0.0, 15.0, 15.0],
        }
    )
    result = tmp_path / "result"
    io.write_result(result, io.Result(assignments, tracks, result_traj))
    return folder, result


def run(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(err: str, *words):
    assert err.count("\n") == 1 and "Traceback" not in err
    for w in words:
        assert w in err


def test_evaluate_json_numbers(case, capsys):
    folder, result = case
    code, out, err = run(["evaluate", result, "--truth", folder, "--json"], capsys)
    assert code == 0 and err == ""
    d = json.loads(out)
    assert (d["idtp"], d["idfp"], d["idfn"]) == (8, 1, 0)
    assert d["idf1"] == pytest.approx(16 / 17)
    assert d["track_accuracy"] == 0.5  # k1 is 4/5 = 80 % A
    assert d["false_tracks"] == 0 and d["count_error"] == 0
    # 1 Hz inside the sensors' 0–15 m: truth at 1, 2, 5, 6 s; k1 also at 3 s (x 15 m).
    assert (d["n_truth_samples"], d["n_track_samples"]) == (4, 5)
    assert d["mota"] == pytest.approx((4 - 1) / 4)
    assert d["pos_idf1"] == pytest.approx(8 / 9)
    # Five trajectory rows; k1 at 3 s says 0 m/s while A still moves at 15 m/s.
    assert d["speed_mae_mps"] == pytest.approx(15.0 / 5)


def test_evaluate_text(case, capsys):
    folder, result = case
    code, out, _ = run(["evaluate", result, "--truth", folder], capsys)
    assert code == 0
    assert "idf1" in out and f"{16 / 17:.4f}" in out and "gate 5 m" in out


def test_evaluate_gate_and_layout_options(case, capsys, tmp_path):
    folder, result = case
    wide = tmp_path / "wide.csv"
    pd.DataFrame(
        {
            "sensor_id": ["a", "b", "c", "d"],
            "x_m": [-100.0, 100, -100, 100],
            "y_m": [0, 0, 3.5, 3.5],
        }
    ).to_csv(wide, index=False)
    code, out, _ = run(
        ["evaluate", result, "--truth", folder, "--layout", wide, "--gate", "2.5", "--json"],
        capsys,
    )
    d = json.loads(out)
    assert code == 0 and d["gate_m"] == 2.5
    assert d["n_truth_samples"] == 8  # the whole truth lies inside −100…100 m


def test_evaluate_bad_result_exits_2(case, capsys):
    folder, result = case
    a = pd.read_csv(result / "assignments.csv").iloc[:-1]
    a.to_csv(result / "assignments.csv", index=False)
    code, out, err = run(["evaluate", result, "--truth", folder], capsys)
    assert code == 2 and out == ""
    one_line_error(err, "flowtrack evaluate: error:", "assignments.csv", "column det_id")


def test_evaluate_truth_not_matching_detections_exits_2(case, capsys):
    folder, result = case
    t = pd.read_csv(folder / "truth_detections.csv", keep_default_na=False)
    t.loc[4, "det_id"] = "ZZ"
    t.to_csv(folder / "truth_detections.csv", index=False)
    code, _, err = run(["evaluate", result, "--truth", folder], capsys)
    assert code == 2
    one_line_error(err, "truth_detections.csv", "row 5", "column det_id", "'ZZ'")


@pytest.mark.parametrize("gate", ["0", "-1", "nan", "inf"])
def test_evaluate_bad_gate_exits_2(case, capsys, gate):
    folder, result = case
    code, _, err = run(["evaluate", result, "--truth", folder, f"--gate={gate}"], capsys)
    assert code == 2
    one_line_error(err, "--gate")


def test_evaluate_missing_truth_exits_2(case, capsys, tmp_path):
    _, result = case
    code, _, err = run(["evaluate", result, "--truth", tmp_path / "nowhere"], capsys)
    assert code == 2
    one_line_error(err, "truth_detections.csv", "file not found")


def test_internal_error_exits_1(case, capsys, monkeypatch):
    folder, result = case

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(metrics, "evaluate", broken)
    monkeypatch.delenv("FLOWTRACK_DEBUG", raising=False)
    code, _, err = run(["evaluate", result, "--truth", folder], capsys)
    assert code == 1
    one_line_error(err, "internal error: RuntimeError: boom")


def test_validate(case, capsys):
    folder, _ = case
    code, out, err = run(
        ["validate", folder / "detections.csv", "--layout", folder / "sensors.csv"], capsys
    )
    assert code == 0 and err == ""
    assert "4 sensors on 2 lane lines (1 lane), 9 detections" in out
    code, out, _ = run(
        ["validate", folder / "detections.csv", "--layout", folder / "sensors.csv", "--json"],
        capsys,
    )
    d = json.loads(out)
    assert code == 0 and d["detections_per_sensor"] == {"a": 2, "b": 3, "c": 2, "d": 2}
    assert d["span_s"] == pytest.approx(6.4 - 1.0)


def test_validate_bad_detections_exits_2(case, capsys):
    folder, _ = case
    d = pd.read_csv(folder / "detections.csv")
    d.loc[2, "t_off"] = 0.5
    d.to_csv(folder / "detections.csv", index=False)
    code, _, err = run(
        ["validate", folder / "detections.csv", "--layout", folder / "sensors.csv"], capsys
    )
    assert code == 2
    one_line_error(err, "flowtrack validate: error:", "detections.csv", "row 3", "column t_off")


def _python_m(*args):
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    return subprocess.run(
        [sys.executable, "-m", "flowtrack", *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )


def test_python_m_flowtrack(case):
    folder, result = case
    done = _python_m("evaluate", result, "--truth", folder, "--json")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["idf1"] == pytest.approx(16 / 17)
    help_text = _python_m("--help").stdout
    assert "evaluate" in help_text and "validate" in help_text
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    cli_module = [sys.executable, "-m", "flowtrack.cli", "--help"]
    done = subprocess.run(cli_module, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0 and done.stdout == help_text
    (folder / "sensors.csv").write_text("sensor_id,x_m,y_m\na,0,0\n")
    bad = _python_m("validate", folder / "detections.csv", "--layout", folder / "sensors.csv")
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr


def test_reader_leaving_stdout_is_quiet(case):
    """``flowtrack validate ... | head -0``: no traceback, no "internal error", exit 1."""
    folder, _ = case
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    args = ["validate", folder / "detections.csv", "--layout", folder / "sensors.csv"]
    child = subprocess.Popen(
        [sys.executable, "-m", "flowtrack", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    child.stdout.close()  # before the child has imported anything: its first write fails
    err = child.stderr.read().decode()
    assert child.wait(timeout=120) == 1
    assert err == ""
