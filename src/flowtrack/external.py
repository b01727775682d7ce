"""Trajectories produced elsewhere, as the frames the sensor model reads.

Each reader returns ``(trajectories, vehicles)``:

- ``trajectories``: ``vehicle_id, t`` (s), ``x_m`` (front bumper, m), ``y_m`` (lateral centre,
  m, positive left), ``lane`` (0 = rightmost), ``speed_mps`` (m/s);
- ``vehicles``: ``vehicle_id, vtype`` (car, van, bus, truck), ``length_m``, ``width_m`` (m).

Formats and the columns each needs:

**NGSIM-style tables** (:func:`read_ngsim`; CSV, optionally gzipped), one row per vehicle and
frame. Required: ``Vehicle_ID``, ``Lane_ID`` (1 = leftmost), and a time — ``t_s`` (s) or
``Frame_ID`` (0.1 s frames, t = (Frame_ID − 1)·0.1) — and a position — ``y_m`` (m) or
``Local_Y`` (ft). Optional: ``v_mps`` (m/s) or ``v_Vel`` (ft/s) for speed (else differentiated
from position), ``v_Length`` (ft) for lengths, ``v_Class`` (1 motorcycle, 2 auto, 3 truck).
NGSIM has no lateral position here: vehicles ride their lane centre and a lane change
(a switch of ``Lane_ID``) becomes a ``lc_duration_s`` lateral motion centred on the switch.
Without lengths, a ``heavy_share`` of vehicles are trucks of 10–20 m and the rest cars of
~4.5 m, drawn by ``seed`` (the Coifman & Li README: median car ~4.5 m, ~3 % heavy 10–20 m).
``bumper='rear'`` (default) says positions are rear bumpers, as in the Coifman & Li 2017
re-extraction; original NGSIM ``Local_Y`` is the front (``bumper='front'``). Ramp lanes
(``ramp_lanes``, default 7, 8, 9) are dropped: a vehicle appears when it enters a main lane.

**SUMO FCD output** (:func:`read_sumo_fcd`): the XML of ``sumo --fcd-output`` (``<timestep
time=...><vehicle id= x= speed= lane= pos= type= [posLat=] [length=]/>``) or the CSV that
SUMO's ``tools/xml/xml2csv.py`` writes from it (``timestep_time; vehicle_id; vehicle_x; ...``,
``;``-separated). Required: time, ``id``, ``lane`` (``edge_index``, 0 = rightmost, as ours),
``speed`` and the position column (``x`` by default: a straight road along the network's x
axis; or ``pos``, the distance along the lane, for a single-edge road). Optional: ``posLat``
(lateral offset from the lane centre, m), ``type`` (mapped to a class by its name: truck,
trailer → truck; bus, coach → bus; delivery, van → van; else car) and ``length`` (m).
SUMO positions are front bumpers.
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pandas as pd

from flowtrack.io import ContractError
from flowtrack.rng import stream
from flowtrack.traffic import default_classes, min_jerk

FT = 0.3048


def _widths(vtype: np.ndarray) -> np.ndarray:
    classes = default_classes()
    return np.array([classes[v].width_m for v in vtype], dtype=float)


def _need(df: pd.DataFrame, path, *alternatives: str) -> str:
    for column in alternatives:
        if column in df.columns:
            return column
    found = ", ".join(map(str, df.columns))
    raise ContractError(
        path,
        f"missing column (need one of {', '.join(alternatives)}; found: {found})",
        column=alternatives[0],
    )


def lateral_positions(codes, t, lane, lane_width_m: float, duration_s: float) -> np.ndarray:
    """Lateral centre (m) of vehicles riding lane centres, with each lane switch spread into a
    ``duration_s`` minimum-jerk motion centred on it.

    ``codes``, ``t`` and ``lane`` are per sample, sorted by (code, t).
    """
    codes, t, lane = np.asarray(codes), np.asarray(t, float), np.asarray(lane)
    centre = (lane + 0.5) * lane_width_m
    if t.size < 2 or duration_s <= 0:
        return centre
    switch = np.flatnonzero((codes[1:] == codes[:-1]) & (lane[1:] != lane[:-1])) + 1
    if switch.size == 0:
        return centre
    t_sw = 0.5 * (t[switch] + t[switch - 1])
    span = float(t.max() - t.min()) + 10.0 * duration_s + 1.0
    key_sw = codes[switch] * span + t_sw
    key = codes * span + t
    # Nearest switch of the same vehicle, before or after each sample.
    j = np.searchsorted(key_sw, key)
    best = np.full(t.size, -1)
    dist = np.full(t.size, np.inf)
    for cand in (j - 1, j):
        ok = (cand >= 0) & (cand < switch.size)
        c = np.clip(cand, 0, switch.size - 1)
        d = np.where(ok, np.abs(key - key_sw[c]), np.inf)
        better = d < dist
        best, dist = np.where(better, c, best), np.where(better, d, dist)
    active = dist < 0.5 * duration_s
    sw = switch[np.maximum(best, 0)]
    y_from = centre[sw - 1]
    y_to = centre[sw]
    tau = (t - t_sw[np.maximum(best, 0)]) / duration_s + 0.5
    return np.where(active, y_from + (y_to - y_from) * min_jerk(tau), centre)


def _speed_from_position(codes, t, x):
    """Speeds (m/s) by forward differences within each vehicle (backward at its end)."""
    if x.size < 2:
        return np.zeros(x.size)
    same = codes[1:] == codes[:-1]
    d = np.where(same, np.diff(x) / np.maximum(np.diff(t), 1e-9), np.nan)
    forward = np.r_[d, np.nan]
    backward = np.r_[np.nan, d]
    v = np.where(np.isnan(forward), backward, forward)
    return np.nan_to_num(v, nan=0.0).clip(min=0.0)


def read_ngsim(
    path,
    *,
    lane_width_m: float = 3.7,
    bumper: str = "rear",
    ramp_lanes=(7, 8, 9),
    heavy_share: float = 0.03,
    lc_duration_s: float = 5.0,
    seed: int = 0,
):
    """Read an NGSIM-style trajectory table (see the module docstring for its columns).

    Parameters
    ----------
    path : path-like
        CSV or CSV.gz.
    lane_width_m : float
        Lane width, m (I-80: 12 ft ≈ 3.7 m).
    bumper : {'rear', 'front'}
        Which bumper the positions refer to.
    ramp_lanes : tuple of int
        ``Lane_ID`` values that are ramps, dropped.
    heavy_share : float
        Share of trucks when the table has no lengths.
    lc_duration_s : float
        Lateral motion given to each lane change, s.
    seed : int
        Seed of the assumed lengths.

    Returns
    -------
    (DataFrame, DataFrame)
        ``trajectories`` and ``vehicles``.
    """
    if bumper not in ("rear", "front"):
        raise ValueError("bumper must be 'rear' or 'front'")
    df = pd.read_csv(path)
    vid_col = _need(df, path, "Vehicle_ID")
    lane_col = _need(df, path, "Lane_ID")
    t_col = _need(df, path, "t_s", "Frame_ID")
    x_col = _need(df, path, "y_m", "Local_Y")
    df = df[~df[lane_col].isin(ramp_lanes)]
    vid = df[vid_col].to_numpy()
    t = df[t_col].to_numpy(dtype=float)
    if t_col == "Frame_ID":
        t = (t - 1.0) * 0.1
    pos = df[x_col].to_numpy(dtype=float) * (FT if x_col == "Local_Y" else 1.0)
    lane_id = df[lane_col].to_numpy(dtype=np.int64)
    order = np.lexsort((t, vid))
    vid, t, pos, lane_id = vid[order], t[order], pos[order], lane_id[order]
    codes, ids = pd.factorize(vid, sort=True)
    ids = np.asarray(ids)
    n = ids.size
    rng = stream(seed, "external.ngsim.lengths")
    u = rng.random((n, 2))
    first = np.r_[True, codes[1:] != codes[:-1]]
    if "v_Length" in df.columns:
        length = df["v_Length"].to_numpy(dtype=float)[order][first] * FT
        cls = df["v_Class"].to_numpy()[order][first] if "v_Class" in df else np.full(n, 2)
        vtype = np.where((cls == 3) | (length >= 10.0), "truck", "car").astype(object)
    else:
        heavy = u[:, 0] < heavy_share
        vtype = np.where(heavy, "truck", "car").astype(object)
        from scipy.special import ndtri

        car = np.clip(4.5 + 0.35 * ndtri(np.clip(u[:, 1], 1e-9, 1 - 1e-9)), 3.6, 5.5)
        length = np.where(heavy, 10.0 + 10.0 * u[:, 1], car)
    front = pos + (length[codes] if bumper == "rear" else 0.0)
    top = int(lane_id.max()) if lane_id.size else 1
    lane = (top - lane_id).astype(np.int32)
    if "v_mps" in df.columns:
        speed = df["v_mps"].to_numpy(dtype=float)[order]
    elif "v_Vel" in df.columns:
        speed = df["v_Vel"].to_numpy(dtype=float)[order] * FT
    else:
        speed = _speed_from_position(codes, t, front)
    y = lateral_positions(codes, t, lane, lane_width_m, lc_duration_s)
    trajectories = pd.DataFrame(
        {"vehicle_id": vid, "t": t, "x_m": front, "y_m": y, "lane": lane, "speed_mps": speed}
    )
    vehicles = pd.DataFrame(
        {"vehicle_id": ids, "vtype": vtype, "length_m": length, "width_m": _widths(vtype)}
    )
    return trajectories, vehicles


def _sumo_class(type_names: np.ndarray) -> np.ndarray:
    low = pd.Series(type_names, dtype="string").fillna("").str.lower()
    out = np.full(low.size, "car", dtype=object)
    for words, name in (
        (("delivery", "van"), "van"),
        (("bus", "coach"), "bus"),
        (("truck", "trailer"), "truck"),
    ):
        hit = np.zeros(low.size, dtype=bool)
        for w in words:
            hit |= low.str.contains(w, regex=False).to_numpy(dtype=bool, na_value=False)
        out[hit] = name
    return out


def _read_fcd_xml(path) -> pd.DataFrame:
    import xml.etree.ElementTree as ET

    opener = gzip.open if str(path).endswith(".gz") else open
    rows: dict[str, list] = {}
    n = 0
    with opener(path, "rb") as fh:
        time = None
        try:
            for event, elem in ET.iterparse(fh, events=("start", "end")):
                if event == "start" and elem.tag == "timestep":
                    time = elem.get("time")
                elif event == "end" and elem.tag == "vehicle":
                    attrs = dict(elem.attrib, time=time)
                    for key in rows.keys() - attrs.keys():
                        rows[key].append(None)
                    for key, value in attrs.items():
                        if key not in rows:  # a new attribute: absent from the rows before
                            rows[key] = [None] * n
                        rows[key].append(value)
                    n += 1
                    elem.clear()
                elif event == "end" and elem.tag == "timestep":
                    elem.clear()
        except ET.ParseError as exc:
            raise ContractError(path, f"not a readable FCD XML file ({exc})") from exc
    return pd.DataFrame(rows)


def read_sumo_fcd(path, *, lane_width_m: float = 3.2, position: str = "x"):
    """Read SUMO FCD output, XML or xml2csv's CSV (see the module docstring).

    Parameters
    ----------
    path : path-like
        ``.xml`` / ``.xml.gz`` or ``.csv``.
    lane_width_m : float
        Lane width, m (SUMO's default 3.2 m).
    position : {'x', 'pos'}
        Column giving the front bumper's position along the road.

    Returns
    -------
    (DataFrame, DataFrame)
        ``trajectories`` and ``vehicles``.
    """
    path = Path(path)
    name = path.name.lower()
    if name.endswith((".xml", ".xml.gz")):
        df = _read_fcd_xml(path)
    else:
        df = pd.read_csv(path, sep=None, engine="python")
        df.columns = [str(c).removeprefix("timestep_").removeprefix("vehicle_") for c in df]
    for column in ("time", "id", "lane", "speed", position):
        _need(df, path, column)
    lane_text = df["lane"].astype(str)
    internal = lane_text.str.startswith(":")
    df = df[~internal.to_numpy()]
    lane_text = lane_text[~internal]
    lane = pd.to_numeric(lane_text.str.rsplit("_", n=1).str[-1], errors="coerce")
    if lane.isna().any():
        bad = int(np.flatnonzero(lane.isna().to_numpy())[0])
        raise ContractError(path, f"lane {lane_text.iloc[bad]!r} is not edge_index", column="lane")
    vid = df["id"].astype(str).to_numpy(dtype=object)
    t = pd.to_numeric(df["time"]).to_numpy(dtype=float)
    x = pd.to_numeric(df[position]).to_numpy(dtype=float)
    speed = pd.to_numeric(df["speed"]).to_numpy(dtype=float)
    # A row without posLat (written for some vehicles only) rides its lane centre.
    lat = pd.to_numeric(df["posLat"]).fillna(0.0).to_numpy(dtype=float) if "posLat" in df else 0.0
    lane = lane.to_numpy(dtype=np.int32)
    y = (lane + 0.5) * lane_width_m + lat
    traj = pd.DataFrame(
        {"vehicle_id": vid, "t": t, "x_m": x, "y_m": y, "lane": lane, "speed_mps": speed}
    ).sort_values(["vehicle_id", "t"], kind="stable", ignore_index=True)
    first = df.groupby(df["id"].astype(str), sort=True).first()
    types = first["type"].to_numpy(dtype=object) if "type" in first else np.full(len(first), "")
    vtype = _sumo_class(types)
    classes = default_classes()
    if "length" in first:
        length = pd.to_numeric(first["length"]).to_numpy(dtype=float)
    else:
        length = np.array([classes[v].length_m for v in vtype], dtype=float)
    vehicles = pd.DataFrame(
        {
            "vehicle_id": first.index.to_numpy(dtype=object),
            "vtype": vtype,
            "length_m": length,
            "width_m": _widths(vtype),
        }
    )
    return traj, vehicles


def detect_format(path) -> str:
    """``ngsim``, ``sumo-xml`` or ``sumo-csv`` from the file name and header."""
    name = Path(path).name.lower()
    if name.endswith((".xml", ".xml.gz")):
        return "sumo-xml"
    header = pd.read_csv(path, nrows=0, sep=None, engine="python").columns
    if "Vehicle_ID" in header:
        return "ngsim"
    if any(str(c).startswith(("timestep_", "vehicle_")) for c in header):
        return "sumo-csv"
    raise ContractError(path, "neither an NGSIM-style table nor SUMO FCD (see flowtrack.external)")


def read_trajectories(path, *, fmt: str = "auto", lane_width_m: float = 3.5, seed: int = 0):
    """Read external trajectories in any supported format (``fmt='auto'`` detects it)."""
    if not Path(path).exists():
        raise ContractError(path, "file not found")
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "ngsim":
        return read_ngsim(path, lane_width_m=lane_width_m, seed=seed)
    if fmt in ("sumo-xml", "sumo-csv"):
        return read_sumo_fcd(path, lane_width_m=lane_width_m)
    raise ValueError(f"unknown trajectory format {fmt!r}")
