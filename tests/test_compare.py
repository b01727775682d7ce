"""``compare``: every method on one simulated case, scored, timed, measured and written."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from flowtrack import compare, io, metrics
from flowtrack.cli import EXIT_BAD_INPUT, EXIT_OK, main
from flowtrack.simulate import simulate

SMALL = {"duration_s": 60.0, "road": {"length_m": 300.0}, "traffic": {"warmup_s": 30.0}}


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("case")
    simulate(**SMALL, seed=5).write(folder)
    return folder


@pytest.fixture(scope="module")
def compared(case_dir, tmp_path_factory):
    pytest.importorskip("matplotlib")
    out = tmp_path_factory.mktemp("out")
    table = compare.compare(case_dir, window_s=30.0, out=out, km={"motion": "ca"})
    return table, out


def test_one_row_per_method_with_scores_times_and_memory(compared, case_dir):
    table, out = compared
    assert list(table.columns) == list(compare.COLUMNS)
    assert table["method"].tolist() == ["flow", "km"]
    case = io.read_case(case_dir)
    for row in table.itertuples():
        # The scores are evaluate's of the result written for the method.
        result = io.read_result(out / row.method, case.detections["det_id"].to_numpy())
        s = metrics.evaluate(result, case.truth, sensors=case.sensors, detections=case.detections)
        assert (row.idf1, row.id_switches, row.count_error) == (
            s.idf1,
            s.id_switches,
            s.count_error,
        )
        assert 0.5 < row.idf1 <= 1.0
        assert 0 < row.build_s and 0 < row.solve_s and row.build_s + row.solve_s <= row.total_s
        assert 0 < row.base_mib <= row.peak_mib < 100_000


def test_written_tables_and_pictures(compared):
    table, out = compared
    pd.testing.assert_frame_equal(pd.read_csv(out / "compare.csv"), table, check_dtype=False)
    document = json.loads((out / "compare.json").read_text())
    assert [r["method"] for r in document["rows"]] == ["flow", "km"]
    assert document["rows"][1]["idf1"] == pytest.approx(table["idf1"].iloc[1])
    # The window reached flow only; the per-method option reached km.
    assert document["params"] == {"flow": {"window_s": 30.0}, "km": {"motion": "ca"}}
    for name in ("time_space_flow.png", "time_space_km.png", "error_view.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]  # no temporary file


def test_method_params():
    params = compare.method_params(["km", "flow"], 45.0, {"flow": {"n_passes": 1}})
    assert params == {"km": {}, "flow": {"n_passes": 1, "window_s": 45.0}}
    assert compare.method_params(["flow"], None, {}) == {"flow": {}}


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"methods": ("flow", "hungarian")},
            r"unknown method 'hungarian'; available: flow, km, lp",
        ),
        ({"methods": ()}, "no methods"),
        ({"methods": ("km",), "flow": {"n_passes": 1}}, "options for flow"),
        ({"methods": ("km",), "km": {"speed": 3}}, "method 'km'"),
    ],
)
def test_bad_methods_and_options_are_refused_before_any_fit(case_dir, kwargs, message):
    with pytest.raises(ValueError, match=message):
        compare.compare(case_dir, **kwargs)


def test_a_case_without_truth_is_refused(case_dir):
    case = io.read_case(case_dir)
    with pytest.raises(ValueError, match="no truth"):
        compare.compare(io.Case(case.sensors, case.detections, None))


def test_text_table_has_units_and_no_nan():
    table = pd.DataFrame(
        [dict.fromkeys(compare.COLUMNS, 1.0) | {"method": "km", "speed_mae_mps": np.nan}]
    )
    text = compare.to_text(table)
    assert "speed_mae (m/s)" in text and "total (s)" in text and "peak (MiB)" in text
    assert "n/a" in text
    assert compare.to_json(table)[0]["speed_mae_mps"] is None


def test_cli_compare(case_dir, capsys):
    assert main(["compare", str(case_dir), "--methods", "km", "--json"]) == EXIT_OK
    (row,) = json.loads(capsys.readouterr().out)
    assert row["method"] == "km" and 0.5 < row["idf1"] <= 1.0

    assert main(["compare", str(case_dir), "--methods", "flow,hungarian"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert (
        "unknown method 'hungarian'; available: flow, km, lp" in err and len(err.splitlines()) == 1
    )
    assert main(["compare", str(case_dir), "--window=0s"]) == EXIT_BAD_INPUT
    assert "--window" in capsys.readouterr().err
