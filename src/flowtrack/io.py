"""The data contract: reading, validating and atomically writing flowtrack's tables.

Every table is CSV, or Parquet when its name ends in ``.parquet`` (needs the ``[parquet]``
extra). Extra columns are kept and ignored. Units are in the column names: metres (``_m``),
seconds (``t``, ``t_on``, ...), metres per second (``_mps``), nanotesla (``_nT``).

Times are float seconds in any epoch, or ISO-8601 strings; ISO times are read as seconds
since 1970-01-01 UTC (a time without a zone is taken as UTC) and written back as seconds.

Every reader validates what it reads and raises :class:`ContractError`, which names the file,
the 1-based data row (the header is not counted) and the column. Writers go through a
temporary file in the destination folder and a rename, so a failed run never leaves a
half-written table nor replaces a good one.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from flowtrack.layout import assign_lines

TRUTH_KINDS = ("vehicle", "false", "split", "merged", "far_lane")

MAX_ABS_TIME_S = 1e11
"""Largest time a table may hold, in seconds from its epoch (about 3,000 years): Unix times
in seconds are near 1.8e9, in milliseconds 1.8e12."""


class ContractError(ValueError):
    """A table breaks the data contract.

    Attributes ``file``, ``row`` (1-based data row, or ``None`` for the header or the whole
    file) and ``column`` (or ``None``) locate the problem.
    """

    def __init__(self, file, message: str, row: int | None = None, column: str | None = None):
        self.file = str(file)
        self.row = row
        self.column = column
        self.message = message
        where = [Path(self.file).name if self.file else "<table>"]
        where.append(f"row {row}" if row is not None else "header" if column else "")
        if column is not None:
            where.append(f"column {column}")
        super().__init__(", ".join(w for w in where if w) + f": {message}")

    def __reduce__(self):
        # A worker process's error must reach the parent whole (pickle rebuilds an exception
        # from its ``args``, which hold only the formatted text).
        return type(self), (self.file, self.message, self.row, self.column)


# --------------------------------------------------------------------------- column parsing


def _fail_first(mask: np.ndarray, file, column: str | None, describe: Callable[[int], str]) -> None:
    """Raise for the first row where ``mask`` holds."""
    bad = np.flatnonzero(mask)
    if bad.size:
        i = int(bad[0])
        more = f" ({bad.size - 1} more rows like it)" if bad.size > 1 else ""
        raise ContractError(file, describe(i) + more, row=i + 1, column=column)


def _raw(series: pd.Series, i: int) -> str:
    return repr(series.iloc[i])


def _floats(df: pd.DataFrame, column: str, file, what: str = "a number") -> np.ndarray:
    s = df[column]
    # A CSV's True is text and fails below; a typed (Parquet) boolean column must too.
    if pd.api.types.is_bool_dtype(s):
        _fail_first(np.ones(len(s), bool), file, column, lambda i: f"not {what}: {s.iloc[i]}")
    if pd.api.types.is_numeric_dtype(s):
        values = s.to_numpy(dtype=float, na_value=np.nan)
    else:
        values = pd.to_numeric(s, errors="coerce").to_numpy(dtype=float, na_value=np.nan)
        unparsed = np.isnan(values) & ~_blank(s)
        _fail_first(unparsed, file, column, lambda i: f"not {what}: {_raw(s, i)}")
    _fail_first(np.isnan(values), file, column, lambda i: "missing value (empty or NaN)")
    _fail_first(~np.isfinite(values), file, column, lambda i: f"not finite: {values[i]}")
    return values


def _blank(s: pd.Series) -> np.ndarray:
    text = s.astype("string").str.strip()
    return (s.isna() | (text == "") | text.str.lower().isin(["nan", "na", "n/a", "null"])).to_numpy(
        dtype=bool, na_value=True
    )


def _ints(df: pd.DataFrame, column: str, file) -> np.ndarray:
    values = _floats(df, column, file)
    _fail_first(values != np.round(values), file, column, lambda i: f"not an integer: {values[i]}")
    return values.astype(np.int64)


def _times(df: pd.DataFrame, column: str, file) -> np.ndarray:
    """Float seconds; ISO-8601 strings and datetimes become seconds since the Unix epoch (UTC).
    Times beyond :data:`MAX_ABS_TIME_S` are refused."""
    values = _seconds(df, column, file)
    _fail_first(
        np.abs(values) > MAX_ABS_TIME_S,
        file,
        column,
        lambda i: (
            f"time {values[i]:g} s is beyond ±{MAX_ABS_TIME_S:g} s (3,000 years): "
            "not seconds (milliseconds?)"
        ),
    )
    return values


def _seconds(df: pd.DataFrame, column: str, file) -> np.ndarray:
    s = df[column]
    if pd.api.types.is_datetime64_any_dtype(s):  # Parquet timestamps
        stamps = s.dt.tz_localize("UTC") if s.dt.tz is None else s.dt.tz_convert("UTC")
        _fail_first(stamps.isna().to_numpy(), file, column, lambda i: "missing value (NaT)")
        return _epoch_seconds(stamps)
    if pd.api.types.is_timedelta64_dtype(s):  # Parquet durations: seconds since any epoch
        _fail_first(s.isna().to_numpy(), file, column, lambda i: "missing value (NaT)")
        return s.dt.total_seconds().to_numpy(dtype=float)
    if pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s):
        return _floats(df, column, file)
    numeric = pd.to_numeric(s, errors="coerce")
    stamps = pd.to_datetime(s, errors="coerce", utc=True, format="ISO8601")
    if stamps.notna().sum() > numeric.notna().sum():
        bad = stamps.isna().to_numpy()
        _fail_first(bad & _blank(s), file, column, lambda i: "missing value (empty or NaN)")
        _fail_first(bad, file, column, lambda i: f"not an ISO-8601 time: {_raw(s, i)}")
        return _epoch_seconds(stamps)
    unparsed = np.flatnonzero(numeric.isna().to_numpy() & ~_blank(s))
    if unparsed.size and stamps.notna().iloc[unparsed[0]]:
        raise ContractError(
            file,
            f"an ISO-8601 time among times in seconds: {_raw(s, unparsed[0])} "
            "(one format per column)",
            row=int(unparsed[0]) + 1,
            column=column,
        )
    return _floats(df, column, file, what="a time (seconds or ISO-8601)")


def _epoch_seconds(stamps: pd.Series) -> np.ndarray:
    """Seconds since 1970-01-01 UTC, rounded once (whole seconds and the fraction apart)."""
    ns = ((stamps - pd.Timestamp(0, tz="UTC")) // pd.Timedelta(1, "ns")).to_numpy(dtype=np.int64)
    whole, frac = np.divmod(ns, 10**9)
    return whole.astype(float) + frac / 1e9


def _ids(df: pd.DataFrame, column: str, file, *, allow_empty: bool = False) -> np.ndarray:
    values = df[column].astype("string").fillna("").str.strip().to_numpy(dtype=object)
    if not allow_empty:
        _fail_first(values == "", file, column, lambda i: "empty id")
    return values


def _unique(values: np.ndarray, file, column: str) -> None:
    codes, uniques = pd.factorize(values)
    if len(uniques) == len(values):
        return
    _, first = np.unique(codes, return_index=True)
    dup = np.ones(len(values), dtype=bool)
    dup[first] = False
    _fail_first(
        dup,
        file,
        column,
        lambda i: f"duplicate {column} {values[i]!r} (first at row {first[codes[i]] + 1})",
    )


# --------------------------------------------------------------------------- file reading


def _read_frame(path, id_columns: tuple[str, ...]) -> pd.DataFrame:
    path = Path(path)
    if not path.exists():
        raise ContractError(path, "file not found")
    if path.suffix == ".parquet":
        try:
            df = pd.read_parquet(path)
        except ImportError as exc:
            raise ContractError(
                path, "reading Parquet needs the [parquet] extra (pyarrow)"
            ) from exc
        except Exception as exc:  # pyarrow raises many types for a damaged file
            raise ContractError(path, f"not a readable Parquet file ({exc})") from exc
        # A named index (pandas writes ``set_index("det_id")`` so) is a column of the table,
        # unless the table holds that column as well (``drop=False``).
        named = [name for name in df.index.names if name is not None]
        df = df.reset_index(drop=not named or any(name in df.columns for name in named))
        if df.shape[1] == 0:
            raise ContractError(path, "empty file: no columns")
        return df
    if path.stat().st_size == 0 or not path.read_bytes()[:4096].strip():
        raise ContractError(path, "empty file: no header and no rows")
    try:
        df = pd.read_csv(
            path,
            dtype={c: str for c in id_columns},
            keep_default_na=False,
            na_values=["", "NaN", "nan", "NA"],
            skipinitialspace=True,
            # Blank lines are kept so that row numbers match the file's data rows.
            skip_blank_lines=False,
        )
    except pd.errors.ParserError as exc:
        match = re.search(r"line (\d+)", str(exc))
        row = int(match.group(1)) - 1 if match else None
        raise ContractError(path, f"malformed CSV ({exc})".replace("\n", " "), row=row) from exc
    except (UnicodeDecodeError, pd.errors.EmptyDataError) as exc:
        raise ContractError(path, f"not a readable CSV file ({exc})") from exc
    empty = df.isna().all(axis=1).to_numpy()
    n_rows = len(df) - int(np.argmin(empty[::-1])) if not empty.all() else 0
    _fail_first(empty[:n_rows], path, None, lambda i: "blank line (every field empty)")
    return df.iloc[:n_rows]


def _require(df: pd.DataFrame, columns: tuple[str, ...], file) -> None:
    for column in columns:
        if column not in df.columns:
            spaced = [c for c in df.columns if str(c).strip() == column]
            if spaced:
                message = (
                    f"missing column: the header has {spaced[0]!r}, with white space around it"
                )
            else:
                message = f"missing column (found: {', '.join(map(str, df.columns)) or 'none'})"
            raise ContractError(file, message, column=column)


def read_sensors(path) -> pd.DataFrame:
    """Read and validate a sensor layout (``sensors.csv``).

    Returns a frame with ``sensor_id`` (str), ``x_m``, ``y_m`` (metres) and ``line`` (int,
    0 = rightmost lane line; derived from ``y_m`` when the file has no ``line`` column), plus
    any extra columns. Rejects duplicate ids, fewer than two lane lines, lines with fewer
    than two sensors, and a ``line`` column that contradicts ``y_m`` where the positions
    separate as many lines (with a 0.5 m tolerance, :func:`flowtrack.layout.assign_lines`).
    """
    df = _read_frame(path, ("sensor_id",))
    _require(df, ("sensor_id", "x_m", "y_m"), path)
    out = df.copy()
    out["sensor_id"] = _ids(df, "sensor_id", path)
    _unique(out["sensor_id"].to_numpy(), path, "sensor_id")
    out["x_m"] = _floats(df, "x_m", path)
    out["y_m"] = _floats(df, "y_m", path)
    if "line" in df.columns:
        line = _ints(df, "line", path)
        _fail_first(line < 0, path, "line", lambda i: f"negative line {line[i]}")
        missing = np.setdiff1d(np.arange(line.max() + 1), line)
        if missing.size:
            raise ContractError(
                path,
                f"lines must be numbered 0..n-1; no sensor on line {missing[0]}",
                column="line",
            )
        # Where the lateral positions tell the lines apart, they must tell the same lines.
        y, derived = out["y_m"].to_numpy(), assign_lines(out["y_m"].to_numpy())
        if derived.max(initial=0) == line.max(initial=0) > 0:
            _fail_first(
                derived != line,
                path,
                "line",
                lambda i: (
                    f"line {line[i]}, but y_m {y[i]:g} m puts the sensor on line "
                    f"{derived[i]} (lines are counted from the right, the smallest y_m)"
                ),
            )
    else:
        line = assign_lines(out["y_m"].to_numpy())
    out["line"] = line.astype(np.int32)
    if out.empty:
        raise ContractError(path, "no sensors")
    counts = np.bincount(line)
    if counts.size < 2:
        raise ContractError(
            path, "only one lane line: sensors must be on both sides of each lane", column="y_m"
        )
    thin = np.flatnonzero(counts < 2)
    if thin.size:
        j = int(thin[0])
        row = int(np.flatnonzero(line == j)[0]) + 1
        raise ContractError(
            path,
            f"lane line {j} has {counts[j]} sensor; at least 2 are needed",
            row=row,
            column="y_m",
        )
    return out


def read_detections(path, sensors: pd.DataFrame | None = None) -> pd.DataFrame:
    """Read and validate detections (``detections.csv``).

    Returns ``det_id``, ``sensor_id`` (str), ``t_on``, ``t_off`` (seconds), ``strength_nT``
    (≥ 0) and ``side`` (int in {−1, 0, +1}), plus any extra columns. When ``sensors`` is given,
    every ``sensor_id`` must be in it. A file with a header and no rows is valid (no traffic).
    """
    df = _read_frame(path, ("det_id", "sensor_id"))
    _require(df, ("det_id", "sensor_id", "t_on", "t_off", "strength_nT", "side"), path)
    out = df.copy()
    out["det_id"] = _ids(df, "det_id", path)
    _unique(out["det_id"].to_numpy(), path, "det_id")
    out["sensor_id"] = _ids(df, "sensor_id", path)
    if sensors is not None:
        known = pd.Index(sensors["sensor_id"]).get_indexer(out["sensor_id"]) >= 0
        ids = out["sensor_id"].to_numpy()
        _fail_first(~known, path, "sensor_id", lambda i: f"sensor {ids[i]!r} is not in the layout")
    t_on = _times(df, "t_on", path)
    t_off = _times(df, "t_off", path)
    _fail_first(
        t_off < t_on,
        path,
        "t_off",
        lambda i: f"t_off ({t_off[i]}) is earlier than t_on ({t_on[i]})",
    )
    out["t_on"], out["t_off"] = t_on, t_off
    strength = _floats(df, "strength_nT", path)
    _fail_first(strength < 0, path, "strength_nT", lambda i: f"negative strength {strength[i]}")
    out["strength_nT"] = strength
    side = _ints(df, "side", path)
    _fail_first(
        ~np.isin(side, (-1, 0, 1)), path, "side", lambda i: f"side {side[i]} not in -1, 0, 1"
    )
    out["side"] = side.astype(np.int8)
    return out


def read_truth_detections(path, det_ids: np.ndarray | None = None) -> pd.DataFrame:
    """Read ``truth_detections.csv``: ``det_id``, ``vehicle_id`` (empty if false), ``kind``.

    With ``det_ids`` (the case's detections), unknown and missing detections are errors.
    """
    df = _read_frame(path, ("det_id", "vehicle_id", "kind"))
    _require(df, ("det_id", "vehicle_id", "kind"), path)
    out = df.copy()
    out["det_id"] = _ids(df, "det_id", path)
    _unique(out["det_id"].to_numpy(), path, "det_id")
    vehicle = _ids(df, "vehicle_id", path, allow_empty=True)
    kind = _ids(df, "kind", path, allow_empty=True)
    _fail_first(
        ~np.isin(kind, TRUTH_KINDS),
        path,
        "kind",
        lambda i: f"kind {kind[i]!r} not one of {', '.join(TRUTH_KINDS)}",
    )
    is_false = kind == "false"
    _fail_first(
        is_false & (vehicle != ""),
        path,
        "vehicle_id",
        lambda i: "a false detection must have an empty vehicle_id",
    )
    _fail_first(
        ~is_false & (vehicle == ""),
        path,
        "vehicle_id",
        lambda i: f"a {kind[i]!r} detection needs a vehicle_id",
    )
    out["vehicle_id"], out["kind"] = vehicle, kind
    if det_ids is not None:
        _check_covers(out["det_id"].to_numpy(), det_ids, path)
    return out


def read_truth_vehicles(path) -> pd.DataFrame:
    """Read ``truth_vehicles.csv``: ``vehicle_id``, ``vtype``, ``length_m`` (metres), ``n_det``."""
    df = _read_frame(path, ("vehicle_id", "vtype"))
    _require(df, ("vehicle_id", "vtype", "length_m", "n_det"), path)
    out = df.copy()
    out["vehicle_id"] = _ids(df, "vehicle_id", path)
    _unique(out["vehicle_id"].to_numpy(), path, "vehicle_id")
    out["vtype"] = _ids(df, "vtype", path)
    length = _floats(df, "length_m", path)
    _fail_first(length <= 0, path, "length_m", lambda i: f"length must be positive: {length[i]}")
    out["length_m"] = length
    n_det = _ints(df, "n_det", path)
    _fail_first(n_det < 0, path, "n_det", lambda i: f"negative count {n_det[i]}")
    out["n_det"] = n_det
    return out


def read_truth_trajectories(path) -> pd.DataFrame:
    """Read ``truth_trajectories.csv``: ``vehicle_id, t, x_m, y_m, lane, speed_mps`` (s, m, m/s)."""
    df = _read_frame(path, ("vehicle_id",))
    _require(df, ("vehicle_id", "t", "x_m", "y_m", "lane", "speed_mps"), path)
    out = df.copy()
    out["vehicle_id"] = _ids(df, "vehicle_id", path)
    out["t"] = _times(df, "t", path)
    out["x_m"] = _floats(df, "x_m", path)
    out["y_m"] = _floats(df, "y_m", path)
    out["lane"] = _ints(df, "lane", path).astype(np.int32)
    out["speed_mps"] = _floats(df, "speed_mps", path)
    return out


def read_assignments(path, det_ids: np.ndarray | None = None) -> pd.DataFrame:
    """Read ``assignments.csv``: ``det_id``, ``track_id`` (empty = judged false).

    With ``det_ids`` (the detections the result should cover), unknown and missing
    detections are errors.
    """
    df = _read_frame(path, ("det_id", "track_id"))
    _require(df, ("det_id", "track_id"), path)
    out = df.copy()
    out["det_id"] = _ids(df, "det_id", path)
    _unique(out["det_id"].to_numpy(), path, "det_id")
    out["track_id"] = _ids(df, "track_id", path, allow_empty=True)
    if det_ids is not None:
        _check_covers(out["det_id"].to_numpy(), det_ids, path)
    return out


def _check_covers(ids: np.ndarray, det_ids, path) -> None:
    """``ids`` (unique) must be exactly the detections ``det_ids``, in any order."""
    if len(ids) == len(det_ids) and np.array_equal(ids, np.asarray(det_ids, dtype=object)):
        return  # the common case: both tables list the detections in the same order
    known = pd.Index(det_ids).get_indexer(ids) >= 0
    _fail_first(~known, path, "det_id", lambda i: f"detection {ids[i]!r} is not in the input")
    if len(ids) != len(det_ids):
        absent = np.asarray(det_ids)[pd.Index(ids).get_indexer(det_ids) < 0]
        raise ContractError(
            path,
            f"{absent.size} input detections have no row, e.g. "
            f"{str(absent[0])!r}; write one row per detection",
            column="det_id",
        )


def read_tracks(path) -> pd.DataFrame:
    """Read ``tracks.csv`` (one row per track; see :data:`RESULT_COLUMNS`)."""
    df = _read_frame(path, ("track_id",))
    _require(df, RESULT_COLUMNS["tracks"], path)
    out = df.copy()
    out["track_id"] = _ids(df, "track_id", path)
    _unique(out["track_id"].to_numpy(), path, "track_id")
    for c in ("t_start", "t_end"):
        out[c] = _times(df, c, path)
    for c in ("x_start_m", "x_end_m", "mean_speed_mps"):
        out[c] = _floats(df, c, path)
    for c in ("n_detections", "lane_changes"):
        out[c] = _ints(df, c, path)
    return out


def read_trajectories(path) -> pd.DataFrame:
    """Read ``trajectories.csv``: ``track_id, t`` (s), ``x_m`` (m), ``lane``, ``speed_mps``."""
    df = _read_frame(path, ("track_id",))
    _require(df, RESULT_COLUMNS["trajectories"], path)
    out = df.copy()
    out["track_id"] = _ids(df, "track_id", path)
    out["t"] = _times(df, "t", path)
    out["x_m"] = _floats(df, "x_m", path)
    out["lane"] = _ints(df, "lane", path).astype(np.int32)
    out["speed_mps"] = _floats(df, "speed_mps", path)
    return out


# --------------------------------------------------------------------------- cases and results


def find_table(folder, stem: str, *, required: bool = True) -> Path | None:
    """``folder/stem.csv`` or ``folder/stem.parquet``, whichever exists (CSV first)."""
    for suffix in (".csv", ".parquet"):
        candidate = Path(folder) / f"{stem}{suffix}"
        if candidate.exists():
            return candidate
    if required:
        raise ContractError(Path(folder) / f"{stem}.csv", "file not found (nor .parquet)")
    return None


@dataclass(frozen=True)
class Truth:
    """Ground truth of a case; ``trajectories`` is ``None`` when the case has none."""

    detections: pd.DataFrame
    vehicles: pd.DataFrame
    trajectories: pd.DataFrame | None


def read_truth(folder, det_ids: np.ndarray | None = None) -> Truth:
    """Read the ``truth_*`` tables of a case folder.

    With ``det_ids`` (the case's detections), ``truth_detections`` must list exactly those.
    """
    trajectories = find_table(folder, "truth_trajectories", required=False)
    path = find_table(folder, "truth_detections")
    detections = read_truth_detections(path, det_ids)
    vehicles_path = find_table(folder, "truth_vehicles")
    vehicles = read_truth_vehicles(vehicles_path)
    ids = detections["vehicle_id"].to_numpy()
    known = (ids == "") | (pd.Index(vehicles["vehicle_id"]).get_indexer(ids) >= 0)
    where = Path(vehicles_path).name
    _fail_first(~known, path, "vehicle_id", lambda i: f"vehicle {ids[i]!r} is not in {where}")
    return Truth(
        detections=detections,
        vehicles=vehicles,
        trajectories=read_truth_trajectories(trajectories) if trajectories else None,
    )


@dataclass(frozen=True)
class Result:
    """The three tables ``flowtrack solve`` writes."""

    assignments: pd.DataFrame
    tracks: pd.DataFrame
    trajectories: pd.DataFrame


RESULT_COLUMNS: Mapping[str, tuple[str, ...]] = {
    "assignments": ("det_id", "track_id"),
    "tracks": (
        "track_id",
        "t_start",
        "t_end",
        "x_start_m",
        "x_end_m",
        "n_detections",
        "mean_speed_mps",
        "lane_changes",
    ),
    "trajectories": ("track_id", "t", "x_m", "lane", "speed_mps"),
}


def read_result(folder, det_ids: np.ndarray | None = None) -> Result:
    """Read a result folder written by :func:`write_result`.

    Track ids in ``assignments`` must all be in ``tracks``.
    """
    assignments = read_assignments(find_table(folder, "assignments"), det_ids)
    tracks = read_tracks(find_table(folder, "tracks"))
    track_ids = assignments["track_id"].to_numpy()
    unknown = (track_ids != "") & (pd.Index(tracks["track_id"]).get_indexer(track_ids) < 0)
    _fail_first(
        unknown,
        find_table(folder, "assignments"),
        "track_id",
        lambda i: f"track {track_ids[i]!r} is not in tracks",
    )
    return Result(assignments, tracks, read_trajectories(find_table(folder, "trajectories")))


def write_table(frame: pd.DataFrame, path) -> Path:
    """Write one table atomically (CSV, or Parquet for a ``.parquet`` name)."""
    return write_tables({path: frame})[0]


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def write_tables(tables: Mapping[object, pd.DataFrame | str]) -> list[Path]:
    """Write several tables so that either all of them are replaced or none is.

    A ``str`` value is written as UTF-8 text (a configuration beside the tables).

    Each table goes to a temporary file beside its destination (flushed to disk); only when
    every one has been written completely are they renamed into place. Should a rename
    fail, the files already replaced are restored from hard-linked backups. No temporary
    file is left behind either way.
    """
    staged: list[tuple[Path, Path]] = []
    try:
        for path, frame in tables.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            # mkstemp makes the file private (0600); a result is an ordinary file.
            os.fchmod(fd, 0o666 & ~_UMASK)
            os.close(fd)
            staged.append((Path(tmp), path))
            if isinstance(frame, str):
                with open(tmp, "w", encoding="utf-8") as fh:
                    fh.write(frame)
                    fh.flush()
                    os.fsync(fh.fileno())
            elif path.suffix == ".parquet":
                frame.to_parquet(tmp, index=False)
                with open(tmp, "rb+") as fh:
                    os.fsync(fh.fileno())
            else:
                _write_csv(frame, tmp)
        _replace_all(staged)
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
    return [path for _, path in staged]


def _write_csv(frame: pd.DataFrame, path) -> None:
    """Write ``frame`` as CSV (no index) and flush it to disk.

    With pyarrow (the ``[parquet]`` extra) the writer is Arrow's, about 8× faster than
    pandas' on a million rows of floats. Nothing is quoted unless some value holds a comma,
    a quote or a line break, and then every string is; floats are written in their shortest
    exact form (``1.0`` as ``1``). Without pyarrow, or with one whose writer cannot leave
    the header unquoted, pandas writes the same values.
    """
    try:
        import pyarrow as pa
        import pyarrow.csv as pa_csv

        plain = pa_csv.WriteOptions(quoting_style="none", quoting_header="none")
    except (ImportError, TypeError):  # no pyarrow, or one without quoting_header
        pa = None
    if pa is not None:
        table = pa.Table.from_pandas(frame, preserve_index=False)
        try:
            pa_csv.write_csv(table, path, plain)
        except pa.ArrowInvalid:  # a value needs quotes: quote every string
            pa_csv.write_csv(table, path)
        with open(path, "rb+") as fh:
            os.fsync(fh.fileno())
        return
    with open(path, "w", newline="", encoding="utf-8") as fh:
        frame.to_csv(fh, index=False, lineterminator="\n")
        fh.flush()
        os.fsync(fh.fileno())


def _replace_all(staged: list[tuple[Path, Path]]) -> None:
    """Rename every temporary file onto its destination, or restore every destination."""
    done: list[tuple[Path, Path | None]] = []  # destination, backup of what it held
    try:
        for tmp, path in staged:
            backup = None
            if path.exists():
                backup = tmp.with_suffix(".bak")
                try:
                    os.link(path, backup)
                except OSError:  # a filesystem without hard links
                    shutil.copy2(path, backup)
            done.append((path, backup))
            os.replace(tmp, path)
    except BaseException:
        for path, backup in reversed(done):
            if backup is not None:
                os.replace(backup, path)
            else:
                path.unlink(missing_ok=True)
        raise
    finally:
        for _, backup in done:
            if backup is not None:
                backup.unlink(missing_ok=True)


def write_result(folder, result: Result, *, suffix: str = ".csv") -> list[Path]:
    """Write ``assignments``, ``tracks`` and ``trajectories`` into ``folder`` atomically.

    The frames must carry the contract's columns (extra columns are written too).
    """
    return write_tables(result_tables(folder, result, suffix=suffix))


def result_tables(folder, result: Result, *, suffix: str = ".csv") -> dict[Path, pd.DataFrame]:
    """The tables :func:`write_result` writes, path → frame with the contract's columns first,
    to write them in one :func:`write_tables` transaction with others."""
    tables = {}
    for name, columns in RESULT_COLUMNS.items():
        frame = getattr(result, name)
        missing = [c for c in columns if c not in frame.columns]
        if missing:
            raise ValueError(f"result table {name} lacks columns {missing}")
        extra = [c for c in frame.columns if c not in columns]
        tables[Path(folder) / f"{name}{suffix}"] = frame[list(columns) + extra]
    return tables


# --------------------------------------------------------------------------- whole cases


@dataclass(frozen=True)
class Case:
    """A case folder: the layout, the detections and (when present) the ground truth."""

    sensors: pd.DataFrame
    detections: pd.DataFrame
    truth: Truth | None


def write_case(
    folder,
    sensors: pd.DataFrame,
    detections: pd.DataFrame,
    truth: Truth | None = None,
    extra: Mapping[str, str] | None = None,
) -> list[Path]:
    """Write ``sensors``, ``detections`` and the ``truth_*`` tables into ``folder`` at once
    (all of them are replaced or none is; see :func:`write_tables`), with ``extra`` text
    files (name → content) in the same transaction."""
    folder = Path(folder)
    tables = {folder / "sensors.csv": sensors, folder / "detections.csv": detections}
    tables.update({folder / name: text for name, text in (extra or {}).items()})
    if truth is not None:
        tables[folder / "truth_detections.csv"] = truth.detections
        tables[folder / "truth_vehicles.csv"] = truth.vehicles
        if truth.trajectories is not None:
            tables[folder / "truth_trajectories.csv"] = truth.trajectories
    return write_tables(tables)


def read_case(folder) -> Case:
    """Read and validate a case folder; ``truth`` is ``None`` when it has no truth tables."""
    sensors = read_sensors(find_table(folder, "sensors"))
    detections = read_detections(find_table(folder, "detections"), sensors)
    has_truth = find_table(folder, "truth_detections", required=False) is not None
    return Case(sensors, detections, read_truth(folder) if has_truth else None)
