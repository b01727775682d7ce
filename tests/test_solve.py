"""The solve entry point: library call, method registry, and the ``flowtrack solve`` command."""

import json

import pandas as pd
import pytest
from roadcase import make_case

from flowtrack import io, solve
from flowtrack.cli import EXIT_BAD_INPUT, EXIT_OK, main
from flowtrack.km import KMTracker


@pytest.fixture()
def case_files(tmp_path):
    case = make_case(n_lanes=2, vehicles_per_lane=15, p_miss=0.03, sigma_time_s=0.02, seed=11)
    sensors, detections = tmp_path / "sensors.csv", tmp_path / "detections.csv"
    case.sensors.to_csv(sensors, index=False)
    case.detections.to_csv(detections, index=False)
    return case, sensors, detections


def test_solve_returns_the_trackers_result(case_files):
    case, _, _ = case_files
    result = solve.solve(case.detections, case.sensors, method="km", motion="ca")
    direct = KMTracker(motion="ca").fit(case.detections, case.sensors).result_
    pd.testing.assert_frame_equal(result.assignments, direct.assignments)
    pd.testing.assert_frame_equal(result.tracks, direct.tracks)


def test_registry_refuses_unknown_methods_and_options():
    assert "km" in solve.METHODS
    assert solve.METHODS["km"].load() is KMTracker
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        solve.tracker("nope")
    with pytest.raises(ValueError, match="km"):
        solve.tracker("km", window=60)


def test_cli_solve_writes_the_contract_tables(case_files, tmp_path, capsys):
    case, sensors, detections = case_files
    out = tmp_path / "out"
    code = main(["solve", str(detections), "--layout", str(sensors), "-o", str(out), "--json"])
    assert code == EXIT_OK
    summary = json.loads(capsys.readouterr().out)
    assert summary["vehicles"] == 30
    assert summary["vehicles_per_lane"] == {"0": 15, "1": 15}
    assert summary["seconds"] > 0
    result = io.read_result(out, case.detections["det_id"].to_numpy())
    assert result.tracks["track_id"].nunique() == len(result.tracks)
    assigned = result.assignments.set_index("det_id").loc[case.detections["det_id"], "track_id"]
    by_vehicle = pd.Series(assigned.to_numpy()).groupby(case.vehicle).nunique()
    assert (by_vehicle == 1).all()

    code = main(["solve", str(detections), "--layout", str(sensors), "-o", str(out)])
    text = capsys.readouterr().out
    assert code == EXIT_OK
    assert "30 vehicles" in text and "lane 0: 15" in text and "m/s" in text


def test_cli_solve_plot_writes_the_time_space_picture(case_files, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    _, sensors, detections = case_files
    out = tmp_path / "out"
    argv = ["solve", str(detections), "--layout", str(sensors), "-o", str(out), "--json"]
    assert main([*argv, "--method", "km", "--plot"]) == EXIT_OK
    written = json.loads(capsys.readouterr().out)["written"]
    picture = out / "time_space.png"
    assert str(picture) in written
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    names = {"assignments.csv", "tracks.csv", "trajectories.csv", "time_space.png"}
    assert {p.name for p in out.iterdir()} == names  # no temporary file left
    # Without --plot no picture is drawn.
    other = tmp_path / "other"
    assert main(["solve", str(detections), "--layout", str(sensors), "-o", str(other)]) == EXIT_OK
    assert not (other / "time_space.png").exists()
    # Solved again without --plot, another run's picture (it may be the truth's of
    # `simulate --plot`) is left as it is, with a note that it does not show this result.
    capsys.readouterr()
    before = picture.read_bytes()
    assert main(["solve", str(detections), "--layout", str(sensors), "-o", str(out)]) == EXIT_OK
    assert picture.read_bytes() == before
    assert "time_space.png was not redrawn" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["solve", "simulate"])
def test_cli_refuses_an_output_it_cannot_write_before_the_work(
    case_files, tmp_path, capsys, monkeypatch, command
):
    _, sensors, detections = case_files
    taken = tmp_path / "taken"
    taken.write_text("not a folder")
    monkeypatch.setattr(solve, "tracker", lambda *a, **k: pytest.fail("solved anyway"))
    monkeypatch.setattr("flowtrack.simulate.simulate", lambda *a, **k: pytest.fail("simulated"))
    args = {
        "solve": ["solve", str(detections), "--layout", str(sensors)],
        "simulate": ["simulate", "--duration", "10s"],
    }[command]
    for out, words in ((taken, "is not a directory"), (taken / "sub", "cannot write there")):
        assert main([*args, "-o", str(out)]) == EXIT_BAD_INPUT
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(out) in err and words in err
    assert taken.read_text() == "not a folder"


def test_cli_solve_of_no_detections_writes_empty_tables(case_files, tmp_path):
    _, sensors, detections = case_files
    empty = tmp_path / "empty.csv"
    pd.read_csv(detections).iloc[:0].to_csv(empty, index=False)
    out = tmp_path / "out"
    assert main(["solve", str(empty), "--layout", str(sensors), "-o", str(out)]) == EXIT_OK
    assert io.read_result(out).tracks.empty


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        ("sensor_id", "nowhere", "row 4, column sensor_id: sensor 'nowhere' is not in the layout"),
        ("t_off", -1.0, "row 4, column t_off: t_off (-1.0) is earlier than t_on"),
        ("side", 2, "row 4, column side: side 2 not in -1, 0, 1"),
    ],
)
def test_cli_solve_bad_input_exits_2_and_keeps_the_old_result(
    case_files, tmp_path, capsys, column, value, message
):
    _, sensors, detections = case_files
    out = tmp_path / "out"
    assert main(["solve", str(detections), "--layout", str(sensors), "-o", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    bad = pd.read_csv(detections, dtype={"sensor_id": str})
    bad[column] = bad[column].astype(object)
    bad.loc[3, column] = value
    bad_file = tmp_path / "bad.csv"
    bad.to_csv(bad_file, index=False)
    capsys.readouterr()
    code = main(["solve", str(bad_file), "--layout", str(sensors), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT
    assert err.count("\n") == 1 and "bad.csv" in err and message in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_cli_solve_bad_layout_exits_2(case_files, tmp_path, capsys):
    _, _, detections = case_files
    layout = tmp_path / "one_line.csv"
    pd.DataFrame({"sensor_id": ["a", "b"], "x_m": [0.0, 15.0], "y_m": [0.0, 0.0]}).to_csv(
        layout, index=False
    )
    code = main(["solve", str(detections), "--layout", str(layout), "-o", str(tmp_path / "o")])
    assert code == EXIT_BAD_INPUT
    assert "one_line.csv" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("method", list(solve.METHODS))
def test_every_method_reports_build_solve_and_total_seconds(case_files, method):
    case, _, _ = case_files
    t = solve.tracker(method).fit(case.detections, case.sensors).timings_
    assert {"build", "solve", "total"} <= set(t)
    assert min(t["build"], t["solve"]) > 0
    assert t["build"] + t["solve"] <= t["total"]
