"""The data contract: every bad input of issue 2 is rejected with file, row and column."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pandas as pd
import pytest

from flowtrack import io

SENSORS = pd.DataFrame(
    {"sensor_id": ["a", "b", "c", "d"], "x_m": [0, 15, 0, 15], "y_m": [0, 0, 3.5, 3.5]}
)
DETECTIONS = pd.DataFrame(
    {
        "det_id": ["d1", "d2", "d3"],
        "sensor_id": ["a", "b", "c"],
        "t_on": [1.0, 2.0, 3.0],
        "t_off": [1.3, 2.4, 3.2],
        "strength_nT": [120.0, 80.0, 95.0],
        "side": [1, 1, -1],
    }
)


def write(tmp_path, name: str, frame: pd.DataFrame, fmt: str):
    """Write ``frame`` as ``name.csv`` or as ``name.parquet`` (every column as text)."""
    path = tmp_path / f"{name}.{fmt}"
    if fmt == "csv":
        frame.to_csv(path, index=False)
    else:
        frame.astype("string").to_parquet(path, index=False)
    return path


def edited(frame: pd.DataFrame, row: int, column: str, value) -> pd.DataFrame:
    """``frame`` with the 1-based data ``row`` of ``column`` set to ``value``."""
    out = frame.astype(object).copy()
    out.loc[row - 1, column] = value
    return out


def expect(exc: pytest.ExceptionInfo, file: str, row: int | None, column: str | None, words):
    err = exc.value
    assert os.path.basename(err.file) == file
    assert (err.row, err.column) == (row, column)
    text = str(err)
    assert text.startswith(file)
    if row is not None:
        assert f"row {row}" in text
    if column is not None:
        assert f"column {column}" in text
    assert words in text


FORMATS = ["csv", "parquet"]


# --------------------------------------------------------------------------- sensors


@pytest.mark.parametrize("fmt", FORMATS)
def test_sensors_valid(tmp_path, fmt):
    sensors = io.read_sensors(write(tmp_path, "sensors", SENSORS, fmt))
    assert sensors["sensor_id"].tolist() == ["a", "b", "c", "d"]
    assert sensors["line"].tolist() == [0, 0, 1, 1]
    assert sensors["x_m"].dtype == float


def test_contract_error_survives_pickling():
    """A worker process (a pool of cases, ``n_jobs``) hands its error to the parent pickled."""
    error = io.ContractError("detections.csv", "not a number: 'x'", row=7, column="t_on")
    back = pickle.loads(pickle.dumps(error))
    assert (back.file, back.message, back.row, back.column) == (
        "detections.csv",
        "not a number: 'x'",
        7,
        "t_on",
    )
    assert str(back) == str(error)


@pytest.mark.parametrize("fmt", FORMATS)
def test_sensors_missing_column(tmp_path, fmt):
    with pytest.raises(io.ContractError) as exc:
        io.read_sensors(write(tmp_path, "sensors", SENSORS.drop(columns="y_m"), fmt))
    expect(exc, f"sensors.{fmt}", None, "y_m", "missing column")


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    ("row", "column", "value", "words"),
    [
        (2, "x_m", "fifteen", "not a number: 'fifteen'"),
        (3, "y_m", np.nan, "missing value"),
        (3, "y_m", "NaN", "missing value"),
        (1, "x_m", "", "missing value"),
        (4, "sensor_id", "b", "duplicate sensor_id 'b' (first at row 2)"),
        (2, "sensor_id", " ", "empty id"),
    ],
)
def test_sensors_bad_value(tmp_path, fmt, row, column, value, words):
    with pytest.raises(io.ContractError) as exc:
        io.read_sensors(write(tmp_path, "sensors", edited(SENSORS, row, column, value), fmt))
    expect(exc, f"sensors.{fmt}", row, column, words)


@pytest.mark.parametrize("fmt", FORMATS)
def test_layout_with_a_thin_line(tmp_path, fmt):
    thin = pd.concat(
        [SENSORS, pd.DataFrame({"sensor_id": ["e"], "x_m": [0.0], "y_m": [7.0]})],
        ignore_index=True,
    )
    with pytest.raises(io.ContractError) as exc:
        io.read_sensors(write(tmp_path, "sensors", thin, fmt))
    expect(exc, f"sensors.{fmt}", 5, "y_m", "lane line 2 has 1 sensor; at least 2")


@pytest.mark.parametrize("fmt", FORMATS)
def test_layout_with_one_line(tmp_path, fmt):
    with pytest.raises(io.ContractError) as exc:
        io.read_sensors(write(tmp_path, "sensors", SENSORS.assign(y_m=0.0), fmt))
    expect(exc, f"sensors.{fmt}", None, "y_m", "only one lane line")


def test_sensors_empty_files(tmp_path):
    path = tmp_path / "sensors.csv"
    path.write_text("")
    with pytest.raises(io.ContractError) as exc:
        io.read_sensors(path)
    expect(exc, "sensors.csv", None, None, "empty file")
    path.write_text("\n\n  \n")
    with pytest.raises(io.ContractError, match="empty file"):
        io.read_sensors(path)
    path.write_text("sensor_id,x_m,y_m\n")
    with pytest.raises(io.ContractError, match="no sensors"):
        io.read_sensors(path)
    with pytest.raises(io.ContractError, match="no sensors"):
        io.read_sensors(write(tmp_path, "sensors", SENSORS.iloc[:0], "parquet"))


def test_missing_file(tmp_path):
    with pytest.raises(io.ContractError) as exc:
        io.read_sensors(tmp_path / "nowhere.csv")
    expect(exc, "nowhere.csv", None, None, "file not found")


# --------------------------------------------------------------------------- detections


@pytest.fixture
def sensors():
    return SENSORS.assign(line=[0, 0, 1, 1])


@pytest.mark.parametrize("fmt", FORMATS)
def test_detections_valid(tmp_path, fmt, sensors):
    d = io.read_detections(write(tmp_path, "detections", DETECTIONS, fmt), sensors)
    assert d["t_on"].tolist() == [1.0, 2.0, 3.0]
    assert d["side"].tolist() == [1, 1, -1]
    assert d["det_id"].tolist() == ["d1", "d2", "d3"]


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(
    ("row", "column", "value", "words"),
    [
        (2, "strength_nT", "strong", "not a number: 'strong'"),
        (3, "t_on", "yesterday", "not a time (seconds or ISO-8601): 'yesterday'"),
        (1, "t_off", "NaN", "missing value"),
        (2, "t_on", "", "missing value"),
        (2, "side", "", "missing value"),
        (3, "det_id", "d1", "duplicate det_id 'd1' (first at row 1)"),
        (2, "sensor_id", "zz", "sensor 'zz' is not in the layout"),
        (2, "t_off", "1.5", "t_off (1.5) is earlier than t_on (2.0)"),
        (3, "side", "2", "side 2 not in -1, 0, 1"),
        (1, "side", "0.5", "not an integer: 0.5"),
        (2, "strength_nT", "-3", "negative strength -3.0"),
        (1, "strength_nT", "inf", "not finite"),
        (3, "sensor_id", "", "empty id"),
    ],
)
def test_detections_bad_value(tmp_path, fmt, sensors, row, column, value, words):
    path = write(tmp_path, "detections", edited(DETECTIONS, row, column, value), fmt)
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    expect(exc, f"detections.{fmt}", row, column, words)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("column", ["det_id", "sensor_id", "t_on", "t_off", "strength_nT", "side"])
def test_detections_missing_column(tmp_path, fmt, sensors, column):
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(write(tmp_path, "detections", DETECTIONS.drop(columns=column), fmt))
    expect(exc, f"detections.{fmt}", None, column, "missing column")


def test_detections_native_parquet_types(tmp_path, sensors):
    """Typed Parquet columns (floats with NaN, ints) go through the same checks."""
    bad = DETECTIONS.copy()
    bad.loc[1, "strength_nT"] = np.nan
    path = tmp_path / "detections.parquet"
    bad.to_parquet(path, index=False)
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    expect(exc, "detections.parquet", 2, "strength_nT", "missing value")
    bad = DETECTIONS.assign(t_off=[1.3, 1.9, 3.2])
    bad.to_parquet(path, index=False)
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    expect(exc, "detections.parquet", 2, "t_off", "earlier than t_on")


def test_detections_empty(tmp_path, sensors):
    path = tmp_path / "detections.csv"
    path.write_text("")
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    expect(exc, "detections.csv", None, None, "empty file")
    # A header and no rows is a valid table: a period without traffic.
    path.write_text(",".join(DETECTIONS.columns) + "\n")
    assert len(io.read_detections(path, sensors)) == 0


def test_iso_times_csv(tmp_path, sensors):
    iso = DETECTIONS.assign(
        t_on=["2024-01-01T00:00:00Z", "2024-01-01T01:00:00.250+01:00", "2024-01-01T00:00:03"],
        t_off=["2024-01-01T00:00:00.5Z", "2024-01-01T00:00:00.5Z", "2024-01-01T00:00:03.2Z"],
    )
    d = io.read_detections(write(tmp_path, "detections", iso, "csv"), sensors)
    base = pd.Timestamp("2024-01-01T00:00:00Z").timestamp()
    np.testing.assert_allclose(d["t_on"] - base, [0.0, 0.25, 3.0])
    np.testing.assert_allclose(d["t_off"] - base, [0.5, 0.5, 3.2])


def test_iso_times_parquet_timestamps(tmp_path, sensors):
    stamps = pd.to_datetime(["2024-01-01T00:00:00", "2024-01-01T00:00:01", "2024-01-01T00:00:02"])
    frame = DETECTIONS.assign(t_on=stamps, t_off=stamps.tz_localize("UTC") + pd.Timedelta("300ms"))
    path = tmp_path / "detections.parquet"
    frame.to_parquet(path, index=False)
    d = io.read_detections(path, sensors)
    base = pd.Timestamp("2024-01-01T00:00:00Z").timestamp()
    np.testing.assert_allclose(d["t_on"] - base, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(d["t_off"] - d["t_on"], 0.3, atol=1e-6)  # float seconds near 1.7e9


def test_parquet_index_durations_and_booleans(tmp_path, sensors):
    """A named index is a column, durations are seconds, a boolean is not a number."""
    path = tmp_path / "detections.parquet"
    DETECTIONS.set_index("det_id").to_parquet(path)
    assert io.read_detections(path, sensors)["det_id"].tolist() == ["d1", "d2", "d3"]
    DETECTIONS.set_index("det_id", drop=False).to_parquet(path)  # the index is a copy
    assert io.read_detections(path, sensors)["det_id"].tolist() == ["d1", "d2", "d3"]
    seconds = pd.to_timedelta(DETECTIONS["t_on"], unit="s")
    DETECTIONS.assign(t_on=seconds, t_off=seconds + pd.Timedelta("250ms")).to_parquet(path)
    d = io.read_detections(path, sensors)
    np.testing.assert_allclose(d["t_on"], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(d["t_off"], [1.25, 2.25, 3.25])
    DETECTIONS.assign(side=[True, False, True]).to_parquet(path, index=False)
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    expect(exc, "detections.parquet", 1, "side", "not a number")


@pytest.mark.parametrize("fmt", FORMATS)
def test_times_beyond_the_range_are_refused(tmp_path, fmt, sensors):
    """Milliseconds since the epoch are not seconds: a time beyond 1e11 s is named."""
    ms = edited(DETECTIONS, 2, "t_on", 1.7e12)
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(write(tmp_path, "detections", ms.assign(t_off=2e12), fmt), sensors)
    expect(exc, f"detections.{fmt}", 2, "t_on", "milliseconds?")


def test_an_iso_time_among_seconds(tmp_path, sensors):
    mixed = edited(DETECTIONS, 3, "t_on", "2024-01-01T00:00:00Z")
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(write(tmp_path, "detections", mixed, "csv"), sensors)
    expect(exc, "detections.csv", 3, "t_on", "one format per column")


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_line_column_must_agree_with_y(tmp_path, fmt):
    wrong = SENSORS.assign(line=[0, 1, 1, 1])
    with pytest.raises(io.ContractError) as exc:
        io.read_sensors(write(tmp_path, "sensors", wrong, fmt))
    expect(exc, f"sensors.{fmt}", 2, "line", "puts the sensor on line 0")
    reversed_ = SENSORS.assign(line=[1, 1, 0, 0])  # counted from the left
    with pytest.raises(io.ContractError) as exc:
        io.read_sensors(write(tmp_path, "sensors", reversed_, fmt))
    expect(exc, f"sensors.{fmt}", 1, "line", "counted from the right")
    # Without lateral positions to tell the lines apart, the column stands alone.
    flat = io.read_sensors(
        write(tmp_path, "sensors", SENSORS.assign(y_m=0.0, line=[0, 1, 0, 1]), fmt)
    )
    assert flat["line"].tolist() == [0, 1, 0, 1]


def test_bad_iso_time(tmp_path, sensors):
    iso = DETECTIONS.assign(
        t_on=["2024-01-01T00:00:00Z", "2024-01-01T00:00:01Z", "2024-13-01T00:00:02Z"],
        t_off=["2024-01-01T00:00:00.5Z", "2024-01-01T00:00:01.5Z", "2024-01-01T00:00:03Z"],
    )
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(write(tmp_path, "detections", iso, "csv"), sensors)
    expect(exc, "detections.csv", 3, "t_on", "not an ISO-8601 time: '2024-13-01T00:00:02Z'")


def test_rows_count_blank_lines_and_ignore_trailing_ones(tmp_path, sensors):
    path = tmp_path / "detections.csv"
    header = ",".join(DETECTIONS.columns)
    path.write_text(f"{header}\nd1,a,1,1.3,10,1\n\nd3,b,2,1,10,1\n\n\n")
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    expect(exc, "detections.csv", 2, None, "blank line")
    path.write_text(f"{header}\nd1,a,1,1.3,10,1\nd2,b,2,1,10,1\n\n\n")
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    expect(exc, "detections.csv", 2, "t_off", "earlier than t_on")
    path.write_text(f"{header}\nd1,a,1,1.3,10,1\nd2,b,2,2.1,10,1\n\n")
    assert len(io.read_detections(path, sensors)) == 2


def test_malformed_csv_row(tmp_path, sensors):
    path = tmp_path / "detections.csv"
    path.write_text(",".join(DETECTIONS.columns) + "\nd1,a,1,1.3,10,1\nd2,b,2,2.3,10,1,7\n")
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    assert exc.value.row == 2 and "malformed CSV" in str(exc.value)


def test_extra_columns_are_kept(tmp_path, sensors):
    d = io.read_detections(write(tmp_path, "det", DETECTIONS.assign(note="x"), "csv"), sensors)
    assert d["note"].tolist() == ["x", "x", "x"]


# --------------------------------------------------------------------------- truth and result


def test_truth_detections_rules(tmp_path):
    good = pd.DataFrame(
        {
            "det_id": ["d1", "d2", "d3"],
            "vehicle_id": ["v1", "", "v1"],
            "kind": ["vehicle", "false", "split"],
        }
    )
    assert io.read_truth_detections(write(tmp_path, "t", good, "csv"))["vehicle_id"].tolist() == [
        "v1",
        "",
        "v1",
    ]
    with pytest.raises(io.ContractError) as exc:
        io.read_truth_detections(write(tmp_path, "t", edited(good, 2, "kind", "ghost"), "csv"))
    expect(exc, "t.csv", 2, "kind", "kind 'ghost' not one of")
    with pytest.raises(io.ContractError) as exc:
        io.read_truth_detections(write(tmp_path, "t", edited(good, 2, "vehicle_id", "v2"), "csv"))
    expect(exc, "t.csv", 2, "vehicle_id", "false detection must have an empty vehicle_id")
    with pytest.raises(io.ContractError) as exc:
        io.read_truth_detections(write(tmp_path, "t", edited(good, 3, "vehicle_id", ""), "csv"))
    expect(exc, "t.csv", 3, "vehicle_id", "needs a vehicle_id")
    with pytest.raises(io.ContractError) as exc:
        io.read_truth_detections(write(tmp_path, "t", good, "csv"), np.array(["d1", "d2"]))
    expect(exc, "t.csv", 3, "det_id", "detection 'd3' is not in the input")
    with pytest.raises(io.ContractError, match=r"1 input detections have no row, e\.g\. 'd4'"):
        io.read_truth_detections(
            write(tmp_path, "t", good, "csv"), np.array(["d1", "d2", "d3", "d4"])
        )


def test_truth_vehicles_must_hold_every_vehicle(tmp_path):
    detections = pd.DataFrame(
        {"det_id": ["d1", "d2"], "vehicle_id": ["v1", "v2"], "kind": ["vehicle", "vehicle"]}
    )
    vehicles = pd.DataFrame(
        {"vehicle_id": ["v1"], "vtype": ["car"], "length_m": [4.5], "n_det": [1]}
    )
    write(tmp_path, "truth_detections", detections, "csv")
    write(tmp_path, "truth_vehicles", vehicles, "csv")
    with pytest.raises(io.ContractError) as exc:
        io.read_truth(tmp_path)
    expect(exc, "truth_detections.csv", 2, "vehicle_id", "'v2' is not in truth_vehicles.csv")


def test_a_header_name_with_spaces_is_shown_so(tmp_path, sensors):
    path = tmp_path / "detections.csv"
    DETECTIONS.rename(columns={"t_on": "t_on "}).to_csv(path, index=False)
    with pytest.raises(io.ContractError) as exc:
        io.read_detections(path, sensors)
    expect(exc, "detections.csv", None, "t_on", "the header has 't_on ', with white space")


def _result_tables():
    assignments = pd.DataFrame({"det_id": ["d1", "d2", "d3"], "track_id": ["k1", "", "k1"]})
    tracks = pd.DataFrame(
        {
            "track_id": ["k1"],
            "t_start": [1.0],
            "t_end": [3.0],
            "x_start_m": [0.0],
            "x_end_m": [15.0],
            "n_detections": [2],
            "mean_speed_mps": [7.5],
            "lane_changes": [0],
        }
    )
    trajectories = pd.DataFrame(
        {
            "track_id": ["k1", "k1"],
            "t": [1.0, 3.0],
            "x_m": [0.0, 15.0],
            "lane": [0, 0],
            "speed_mps": [7.5, 7.5],
        }
    )
    return io.Result(assignments, tracks, trajectories)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_result_round_trip(tmp_path, suffix):
    written = io.write_result(tmp_path / "out", _result_tables(), suffix=suffix)
    assert [p.name for p in written] == [f"{n}{suffix}" for n in io.RESULT_COLUMNS]
    back = io.read_result(tmp_path / "out", np.array(["d1", "d2", "d3"]))
    assert back.assignments["track_id"].tolist() == ["k1", "", "k1"]
    assert back.tracks["n_detections"].tolist() == [2]
    assert back.trajectories["x_m"].tolist() == [0.0, 15.0]


def test_result_with_unknown_track(tmp_path):
    result = _result_tables()
    bad = io.Result(
        edited(result.assignments, 3, "track_id", "k9"), result.tracks, result.trajectories
    )
    io.write_result(tmp_path, bad)
    with pytest.raises(io.ContractError) as exc:
        io.read_result(tmp_path)
    expect(exc, "assignments.csv", 3, "track_id", "track 'k9' is not in tracks")


def test_result_missing_a_detection(tmp_path):
    io.write_result(tmp_path, _result_tables())
    with pytest.raises(io.ContractError) as exc:
        io.read_result(tmp_path, np.array(["d1", "d2", "d3", "d4"]))
    expect(exc, "assignments.csv", None, "det_id", "1 input detections have no row")


# --------------------------------------------------------------------------- atomic writes


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture
def earlier(tmp_path):
    """A folder with a good earlier result (a.csv, b.csv)."""
    io.write_tables(
        {tmp_path / "a.csv": pd.DataFrame({"v": [1]}), tmp_path / "b.csv": pd.DataFrame({"v": [2]})}
    )
    return tmp_path


NEW = {
    "a.csv": pd.DataFrame({"v": [10]}),
    "b.csv": pd.DataFrame({"v": [20]}),
    "c.csv": pd.DataFrame({"v": [30]}),
}


def test_writer_failing_midway_keeps_the_earlier_files(earlier, monkeypatch):
    before = _snapshot(earlier)
    calls = {"n": 0}
    original = io._write_csv

    def failing(frame, path):
        calls["n"] += 1
        if calls["n"] == 2:
            original(frame.iloc[:0], path)  # half a table, then the crash
            raise OSError("disk full")
        return original(frame, path)

    monkeypatch.setattr(io, "_write_csv", failing)
    with pytest.raises(OSError, match="disk full"):
        io.write_tables({earlier / k: v for k, v in NEW.items()})
    assert _snapshot(earlier) == before  # no temporary file, nothing replaced, no c.csv


def test_csv_is_plain_where_it_can_be_and_quoted_where_it_must(tmp_path):
    frame = pd.DataFrame({"id": ["a", "", "b"], "x": [1.5, np.nan, 2.0], "n": [1, 2, 3]})
    io.write_table(frame, tmp_path / "plain.csv")
    text = (tmp_path / "plain.csv").read_text()
    assert text.splitlines()[:2] == ["id,x,n", "a,1.5,1"]
    tricky = frame.assign(id=["a,b", 'say "hi"', "c\nd"])
    io.write_table(tricky, tmp_path / "tricky.csv")
    back = pd.read_csv(tmp_path / "tricky.csv", keep_default_na=False, na_values=[""])
    assert back["id"].tolist() == tricky["id"].tolist()
    assert np.allclose(back["x"], frame["x"], equal_nan=True)


def test_parquet_writer_failing_keeps_the_earlier_files(earlier, monkeypatch):
    before = _snapshot(earlier)

    def failing(self, path, *args, **kwargs):
        open(path, "wb").write(b"PAR1 broken")
        raise RuntimeError("writer crashed")

    monkeypatch.setattr(pd.DataFrame, "to_parquet", failing)
    with pytest.raises(RuntimeError):
        io.write_tables({earlier / "a.csv": NEW["a.csv"], earlier / "x.parquet": NEW["b.csv"]})
    assert _snapshot(earlier) == before


def test_rename_failing_midway_restores_every_file(earlier, monkeypatch):
    before = _snapshot(earlier)
    original = os.replace
    calls = {"n": 0}

    def failing(src, dst):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("rename failed")
        return original(src, dst)

    monkeypatch.setattr(os, "replace", failing)
    with pytest.raises(OSError, match="rename failed"):
        io.write_tables({earlier / k: v for k, v in NEW.items()})
    monkeypatch.setattr(os, "replace", original)
    assert _snapshot(earlier) == before


def test_successful_write_replaces_all(earlier):
    io.write_tables({earlier / k: v for k, v in NEW.items()})
    assert sorted(p.name for p in earlier.iterdir()) == ["a.csv", "b.csv", "c.csv"]
    assert pd.read_csv(earlier / "b.csv")["v"].tolist() == [20]
