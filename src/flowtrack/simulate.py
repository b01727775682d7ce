"""Simulated cases with ground truth: traffic → sensors → the contract's tables.

:func:`simulate` runs the traffic model (:mod:`flowtrack.traffic`) or reads external
trajectories (:mod:`flowtrack.external`), lays sensors on the lane lines and runs the magnetic
detection model (:mod:`flowtrack.sensing`). :class:`SimulationConfig` gathers every parameter;
:func:`load_config` reads it from TOML or YAML, :func:`config_text` prints it with units and
sources, and :data:`SCENARIOS` holds the presets:

- ``free``: 1,500 veh/h/lane, well below the model's ~1,850 veh/h/lane capacity;
- ``dense``: 1,900 veh/h/lane, at capacity (the entrance holds back what does not fit);
- ``stopgo``: 1,500 veh/h/lane and a recurring closure of lane 0 at ¾ of the road (60 s of
  every 180 s from t = 60 s): each closure starts a jam that travels upstream at about
  −15 km/h, so vehicles stop and restart in waves.
"""

from __future__ import annotations

import ast
import inspect
import json
import time
import tomllib
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from functools import cache
from pathlib import Path

import numpy as np
import pandas as pd

from flowtrack import io
from flowtrack.sensing import LayoutConfig, SensingConfig, build_layout, detect, surveyed
from flowtrack.traffic import Closure, Road, Traffic, TrafficConfig, VehicleClass, simulate_traffic
from flowtrack.trajectories import prepare, resample


class ConfigError(ValueError):
    """A configuration file or value that cannot be used (names the key)."""


@dataclass(frozen=True)
class SimulationConfig:
    """Everything a simulated case depends on (units in the names)."""

    scenario: str = "free"
    """Preset: ``free``, ``dense`` or ``stopgo`` (see the module docstring)."""
    duration_s: float | None = None
    """Recorded time, s (default 600 s; external trajectories: their whole span)."""
    seed: int = 0
    """Seed of every random stream."""
    truth_interval_s: float = 1.0
    """Sampling interval of ``truth_trajectories``, s (the contract asks ≥ 1 Hz)."""
    trajectories: str | None = None
    """External trajectories file driving the sensors instead of the traffic model."""
    trajectories_format: str = "auto"
    """``auto``, ``ngsim``, ``sumo-xml`` or ``sumo-csv``."""
    trajectories_coverage: float = 0.9
    """External trajectories: sensors from this quantile of the vehicles' first positions to
    1 − it of their last, so this share at least is recorded at each end (0: everywhere)."""
    road: Road = field(default_factory=Road)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    sensing: SensingConfig = field(default_factory=SensingConfig)


DEFAULT_DURATION_S = 600.0


def _free(road: Road) -> dict:
    return {"traffic": {"demand_veh_h_lane": 1500.0, "closure": None}}


def _dense(road: Road) -> dict:
    return {"traffic": {"demand_veh_h_lane": 1900.0, "closure": None}}


def _stopgo(road: Road) -> dict:
    x0 = round(0.75 * road.length_m, 1)
    closure = {
        "lane": 0,
        "x_start_m": x0,
        "x_end_m": round(min(x0 + 100.0, road.length_m), 1),
        "t_start_s": 60.0,
        "t_end_s": 120.0,
        "repeat_s": 180.0,
    }
    return {"traffic": {"demand_veh_h_lane": 1500.0, "closure": closure}}


SCENARIOS = {"free": _free, "dense": _dense, "stopgo": _stopgo}
"""Scenario presets: name → function of the road giving nested config overrides."""


# --------------------------------------------------------------------------- config building


def _deep_merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _as_dict(obj) -> dict:
    """A (nested) dataclass as plain dicts, keeping ``None``."""
    if is_dataclass(obj):
        return {f.name: _as_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, dict):
        return {k: _as_dict(v) for k, v in obj.items()}
    return obj


def _convert(tp, value, path: str):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None or value == "none":
            return None
        return _convert(args[0], value, path)
    if is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        return _from_dict(tp, value, path)
    if origin is dict:
        _, val_t = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        return {str(k): _convert(val_t, v, f"{path}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp in (int, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if tp is int and float(value) != int(value):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return tp(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    return value


def _from_dict(cls, data: dict, path: str = ""):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(
            f"unknown setting {where}{unknown[0]} (known: {', '.join(sorted(names))})"
        )
    kwargs = {}
    for f in fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(hints[f.name], data[f.name], f"{path}.{f.name}".lstrip("."))
    if cls is VehicleClass:
        missing = sorted(names - set(kwargs))
        if missing:
            raise ConfigError(f"{path}: a new vehicle class needs every field; missing {missing}")
    return cls(**kwargs)


def read_config_file(path) -> dict:
    """Nested settings from a TOML (``.toml``) or YAML (``.yaml``/``.yml``) file."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: file not found")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            data = tomllib.loads(text)
    except Exception as exc:  # both parsers raise their own error types
        raise ConfigError(f"{path}: not a readable config file ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a table of settings")
    return data


def build_config(settings: dict | None = None) -> SimulationConfig:
    """A :class:`SimulationConfig` from nested ``settings``, on top of the scenario's preset.

    The scenario (``settings['scenario']``, default ``free``) gives the preset; any value in
    ``settings`` overrides it (e.g. ``{"traffic": {"demand_veh_h_lane": 1200}}``); vehicle
    classes given in part are merged into the default class of that name.
    """
    settings = dict(settings or {})
    name = settings.get("scenario", "free")
    if name not in SCENARIOS:
        raise ConfigError(f"scenario {name!r} is not one of {', '.join(SCENARIOS)}")
    road = _from_dict(Road, settings.get("road", {}), "road")
    merged = _deep_merge(_as_dict(SimulationConfig()), SCENARIOS[name](road))
    merged = _deep_merge(merged, settings)
    closure = merged["traffic"].get("closure")
    if isinstance(closure, dict):
        merged["traffic"]["closure"] = _deep_merge(_as_dict(Closure()), closure)
    cfg = _from_dict(SimulationConfig, merged)
    _check(cfg)
    return cfg


def _check(cfg: SimulationConfig) -> None:
    if cfg.duration_s is not None and cfg.duration_s <= 0:
        raise ConfigError("duration_s must be positive")
    if cfg.truth_interval_s <= 0:
        raise ConfigError("truth_interval_s must be positive")
    if cfg.road.n_lanes < 1 or cfg.road.length_m <= 0 or cfg.road.lane_width_m <= 0:
        raise ConfigError("road needs n_lanes ≥ 1 and positive length_m and lane_width_m")
    if not 0 < cfg.layout.spacing_m:
        raise ConfigError("layout.spacing_m must be positive")
    if cfg.traffic.demand_veh_h_lane < 0:
        raise ConfigError("traffic.demand_veh_h_lane must not be negative")
    if cfg.trajectories_format not in ("auto", "ngsim", "sumo-xml", "sumo-csv"):
        raise ConfigError("trajectories_format must be auto, ngsim, sumo-xml or sumo-csv")
    if not 0 <= cfg.trajectories_coverage < 1:
        raise ConfigError(
            f"trajectories_coverage must be in [0, 1), got {cfg.trajectories_coverage}"
        )
    c = cfg.traffic.closure
    if c is not None and not 0 <= c.lane < cfg.road.n_lanes:
        raise ConfigError(f"traffic.closure.lane {c.lane} is not a lane of the road")
    for name, p in (("miss_rate", cfg.sensing.miss_rate), ("split_rate", cfg.sensing.split_rate)):
        if not 0 <= p <= 1:
            raise ConfigError(f"sensing.{name} must be a probability, got {p}")


WHOLE_MARGIN_S = 2.0
"""A vehicle first or last recorded this close to the recording's start or end, s, was cut by
the recording's time (:func:`_covered_span`); two sampling periods of SUMO's default 1 s."""


def _covered_span(trajectories: pd.DataFrame, coverage: float) -> tuple[float, float]:
    """The stretch (m) to lay sensors on for external trajectories: from the ``coverage``
    quantile of the vehicles' first positions to the ``1 − coverage`` quantile of their last
    (:attr:`SimulationConfig.trajectories_coverage`), in whole metres. So at least that
    share of the vehicles is recorded at the first sensors, and at least that share at the
    last ones (at least ``2 · coverage − 1`` at both). Traffic moves towards +x: a
    vehicle's first position is its smallest ``x_m``.

    A recording's extent is its camera's, not the road's: NGSIM I-80's re-extraction spans
    383–475 m, but half of its vehicles leave it before 459 m and nine in ten before 462 m;
    sensors laid to its end would see them vanish a cross-section or two early, which no
    vehicle on a road does. At 0.9 its sensors span 385–453 m.

    Only vehicles recorded whole count, not those within :data:`WHOLE_MARGIN_S` of the
    recording's start or end: the recording's time cut those, not its extent (a
    simulation's warm-up, the vehicles still on the road when it stops). Where none is whole
    (a recording shorter than a crossing of its stretch) the sensors span every recorded
    position, as at 0."""
    t, x = trajectories["t"], trajectories["x_m"]
    ends = trajectories.groupby("vehicle_id").agg(
        min=("x_m", "min"), max=("x_m", "max"), t0=("t", "min"), t1=("t", "max")
    )
    ends = ends[(ends["t0"] > t.min() + WHOLE_MARGIN_S) & (ends["t1"] < t.max() - WHOLE_MARGIN_S)]
    if coverage == 0 or ends.empty:
        return float(np.ceil(x.min())), float(np.floor(x.max()))
    x_from = float(np.ceil(ends["min"].quantile(coverage)))
    x_to = float(np.floor(ends["max"].quantile(1.0 - coverage)))
    if x_to <= x_from:
        raise ConfigError(
            f"trajectories_coverage {coverage}: no stretch is covered by that share of the "
            f"vehicles (their first positions reach {x_from:g} m, last ones {x_to:g} m)"
        )
    return x_from, x_to


def load_config(path=None, **settings) -> SimulationConfig:
    """:func:`build_config` from a TOML/YAML file (optional) overridden by ``settings``."""
    data = read_config_file(path) if path else {}
    return build_config(_deep_merge(data, settings))


# --------------------------------------------------------------------------- printing


@cache
def _field_docs(cls) -> dict[str, str]:
    """Attribute docstrings (the string literal after each field) of a dataclass."""
    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, [*body[1:], None], strict=True):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    return json.dumps(value, ensure_ascii=False)


def config_text(cfg: SimulationConfig | None = None) -> str:
    """``cfg`` (default: the ``free`` preset) as commented TOML that :func:`load_config` reads.

    Each setting carries its unit (in its name) and source; GUESS marks a figure without a
    published source.
    """
    cfg = cfg or build_config()
    lines = [
        f"# flowtrack simulate configuration (scenario {cfg.scenario!r}).",
        "# Units are in the names: _m metres, _s seconds, _mps m/s, _mps2 m/s², _nT nanotesla,",
        "# _veh_h_lane vehicles per hour per lane. Sources in the comments; GUESS = no source.",
        "",
    ]

    def emit(obj, path):
        docs = _field_docs(type(obj))
        tables = []
        for f in fields(obj):
            value = getattr(obj, f.name)
            doc = docs.get(f.name, "")
            if is_dataclass(value) or isinstance(value, dict):
                tables.append((f.name, value, doc))
            elif value is None:
                lines.append(f"# {f.name} = (unset)  # {doc}" if doc else f"# {f.name} unset")
            else:
                comment = f"  # {doc}" if doc else ""
                lines.append(f"{f.name} = {_toml_value(value)}{comment}")
        for name, value, doc in tables:
            sub = f"{path}.{name}" if path else name
            lines.append("")
            if doc:
                lines.append(f"# {doc}")
            lines.append(f"[{sub}]")
            if is_dataclass(value):
                emit(value, sub)
            elif value and all(is_dataclass(v) for v in value.values()):
                lines.pop()
                for key, item in value.items():
                    lines.append(f"[{sub}.{key}]")
                    emit(item, f"{sub}.{key}")
                    lines.append("")
            else:
                for key, item in value.items():
                    lines.append(f"{key} = {_toml_value(item)}")

    emit(cfg, "")
    return "\n".join(lines).rstrip() + "\n"


# --------------------------------------------------------------------------- running


@dataclass(frozen=True)
class Simulation:
    """A simulated case.

    ``sensors``, ``detections`` and ``truth`` (:class:`flowtrack.io.Truth`) are the contract's
    tables, exactly as :meth:`write` writes them and :func:`flowtrack.io.read_case` reads
    them back. ``traffic`` holds the trajectories at the simulation step (integer vehicle
    ids; ``None`` for external trajectories), ``passes`` every vehicle–sensor pass the sensor
    model considered (see :class:`flowtrack.sensing.Detections`), ``timings_s`` the wall
    time of each stage (``traffic``, ``sensing``, ``truth``), seconds. ``sensors`` holds the
    surveyed positions (what a user knows); ``actual_sensors`` where they really are.
    """

    config: SimulationConfig
    sensors: pd.DataFrame
    detections: pd.DataFrame
    truth: io.Truth
    traffic: Traffic | None
    passes: pd.DataFrame
    timings_s: dict = field(default_factory=dict)
    actual_sensors: pd.DataFrame | None = None

    def write(self, folder) -> list[Path]:
        """Write the case into ``folder`` (all tables or none) plus ``simulation.toml``."""
        return io.write_case(
            folder,
            self.sensors,
            self.detections,
            self.truth,
            extra={"simulation.toml": config_text(self.config)},
        )


def simulate(config: SimulationConfig | None = None, **settings) -> Simulation:
    """Simulate a case.

    Parameters
    ----------
    config : SimulationConfig, optional
        Full configuration; default :func:`build_config` of ``settings``.
    **settings
        Nested settings as in a config file, e.g. ``scenario="stopgo", duration_s=120,
        seed=3, road={"length_m": 400}, sensing={"miss_rate": 0.05}``. With ``config`` they
        override its values.

    Returns
    -------
    Simulation
    """
    if config is None:
        cfg = build_config(settings)
    elif settings:
        cfg = build_config(_deep_merge(_as_dict(config), settings))
    else:
        cfg = config
    clock = time.perf_counter()
    timings = {}
    if cfg.trajectories:
        from flowtrack.external import read_trajectories

        trajectories, vehicles = read_trajectories(
            cfg.trajectories,
            fmt=cfg.trajectories_format,
            lane_width_m=cfg.road.lane_width_m,
            seed=cfg.seed,
        )
        t0 = float(trajectories["t"].min())
        trajectories = trajectories.assign(t=trajectories["t"] - t0)
        span = float(trajectories["t"].max())
        duration = min(cfg.duration_s, span) if cfg.duration_s else span
        n_lanes = int(trajectories["lane"].max()) + 1
        x_from, x_to = _covered_span(trajectories, cfg.trajectories_coverage)
        traffic = None
        raw = trajectories
    else:
        duration = cfg.duration_s or DEFAULT_DURATION_S
        traffic = simulate_traffic(cfg.road, cfg.traffic, duration, seed=cfg.seed)
        trajectories, vehicles = traffic.trajectories, traffic.vehicles
        n_lanes, x_from, x_to = cfg.road.n_lanes, 0.0, cfg.road.length_m
        raw = trajectories
    timings["traffic"] = time.perf_counter() - clock
    sensors = build_layout(n_lanes, cfg.road.lane_width_m, x_from, x_to, cfg.layout, cfg.seed)
    sorted_tr = prepare(raw)
    det = detect(
        sorted_tr, vehicles, sensors, cfg.sensing, t_from=0.0, t_to=duration, seed=cfg.seed
    )
    timings["sensing"] = time.perf_counter() - clock - timings["traffic"]
    truth = _truth(sorted_tr, vehicles, det, cfg, duration, x_from, x_to, traffic is not None)
    detections = det.detections.assign(
        t_on=det.detections["t_on"].round(4),
        t_off=det.detections["t_off"].round(4),
        strength_nT=det.detections["strength_nT"].round(1),
    )
    timings["truth"] = time.perf_counter() - clock - timings["traffic"] - timings["sensing"]
    reported = surveyed(sensors, cfg.layout, cfg.seed)
    return Simulation(cfg, reported, detections, truth, traffic, det.passes, timings, sensors)


def _truth(tr, vehicles, det, cfg, duration, x_from, x_to, simulated: bool) -> io.Truth:
    def label(ids):
        ids = np.asarray(ids, dtype=object)
        if simulated:
            return np.array([f"v{int(i):05d}" for i in ids], dtype=object)
        return ids.astype(str).astype(object)

    samples = resample(tr, cfg.truth_interval_s, 0.0, duration)
    length = vehicles.set_index("vehicle_id")["length_m"]
    body_rear = samples["x_m"].to_numpy() - length.reindex(samples["vehicle_id"]).to_numpy()
    on_road = (samples["x_m"].to_numpy() >= x_from) & (body_rear <= x_to)
    samples = samples[on_road]
    tdet = det.truth
    real = tdet["vehicle_id"].notna().to_numpy()
    involved = pd.unique(
        np.concatenate([samples["vehicle_id"].to_numpy(), tdet["vehicle_id"].to_numpy()[real]])
    )
    # pd.Index, not numpy: string ids (SUMO) carry a pandas dtype numpy cannot cast to
    ids = pd.Index(involved).astype(vehicles["vehicle_id"].dtype).sort_values()
    v = vehicles.set_index("vehicle_id").loc[ids]
    v_label = label(v.index.to_numpy())
    n_det = tdet["vehicle_id"][real].value_counts()
    truth_vehicles = pd.DataFrame(
        {
            "vehicle_id": v_label,
            "vtype": v["vtype"].to_numpy(dtype=object),
            "length_m": v["length_m"].to_numpy(dtype=float).round(3),
            "n_det": n_det.reindex(v.index).fillna(0).to_numpy(dtype=np.int64),
        }
    )
    det_vehicle = np.full(len(tdet), "", dtype=object)
    det_vehicle[real] = label(tdet["vehicle_id"].to_numpy()[real])
    truth_detections = pd.DataFrame(
        {"det_id": tdet["det_id"].to_numpy(), "vehicle_id": det_vehicle, "kind": tdet["kind"]}
    )
    trajectories = pd.DataFrame(
        {
            "vehicle_id": label(samples["vehicle_id"].to_numpy()),
            "t": samples["t"].to_numpy().round(3),
            "x_m": samples["x_m"].to_numpy().round(3),
            "y_m": samples["y_m"].to_numpy().round(3),
            "lane": samples["lane"].to_numpy(dtype=np.int32),
            "speed_mps": samples["speed_mps"].to_numpy().round(3),
        }
    )
    return io.Truth(truth_detections, truth_vehicles, trajectories)


def summary(sim: Simulation) -> dict:
    """Headline numbers of a case: vehicles, detections by kind, flows and speeds."""
    kinds = sim.truth.detections["kind"].value_counts()
    tr = sim.truth.trajectories
    duration = sim.config.duration_s or (float(tr["t"].max()) if len(tr) else 0.0)
    return {
        "scenario": sim.config.scenario if not sim.config.trajectories else "external",
        "duration_s": duration,
        "sensors": len(sim.sensors),
        "vehicles": len(sim.truth.vehicles),
        "detections": len(sim.detections),
        "by_kind": {k: int(kinds.get(k, 0)) for k in io.TRUTH_KINDS},
        "mean_speed_mps": round(float(tr["speed_mps"].mean()), 2) if len(tr) else None,
        "share_below_5_mps": round(float((tr["speed_mps"] < 5).mean()), 3) if len(tr) else None,
    }


__all__ = [
    "SCENARIOS",
    "ConfigError",
    "Simulation",
    "SimulationConfig",
    "build_config",
    "config_text",
    "load_config",
    "read_config_file",
    "simulate",
    "summary",
]
