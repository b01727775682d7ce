"""Small hand-made road cases with known truth, for the tracker tests.

Vehicles keep their lane and never overtake (a follower is never faster than its leader on
average), their speeds swing gently (a few per cent over tens of seconds) so that a constant-
velocity filter has something to follow. Detections follow the contract: the event starts
when the front bumper is 0.5 m before the sensor and ends 1.5 m after the rear bumper.
Faults are off unless asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd


@dataclass(frozen=True)
class Case:
    sensors: pd.DataFrame
    detections: pd.DataFrame
    vehicle: np.ndarray
    """Truth vehicle of each detection row, −1 for a false one."""


def make_case(
    *,
    n_lanes: int = 1,
    n_cross_sections: int = 30,
    spacing_m: float = 15.0,
    stagger_m: float = 0.0,
    vehicles_per_lane: int = 40,
    min_headway_s: float = 1.5,
    speed_mps: tuple[float, float] = (18.0, 30.0),
    p_miss: float = 0.0,
    false_per_sensor_h: float = 0.0,
    p_side_error: float = 0.0,
    sigma_time_s: float = 0.0,
    p_split: float = 0.0,
    seed: int = 0,
) -> Case:
    """A road of ``n_lanes`` lanes (``n_lanes + 1`` lines 3.5 m apart) and its detections."""
    rng = np.random.default_rng(seed)
    xs = np.arange(n_cross_sections) * spacing_m
    sensors = pd.DataFrame(
        {
            "sensor_id": [f"L{j}-{i:03d}" for j in range(n_lanes + 1) for i in range(xs.size)],
            "x_m": np.concatenate([xs + (stagger_m if j % 2 else 0.0) for j in range(n_lanes + 1)]),
            "y_m": np.repeat(np.arange(n_lanes + 1) * 3.5, xs.size),
            "line": np.repeat(np.arange(n_lanes + 1), xs.size),
        }
    )
    grid = np.arange(0.0, 600.0, 0.05)
    rows = []
    vehicle = 0
    for lane in range(n_lanes):
        entry = np.cumsum(min_headway_s + rng.exponential(2.0, vehicles_per_lane))
        base = np.minimum.accumulate(rng.uniform(*speed_mps, vehicles_per_lane))
        for t0, v0 in zip(entry, base, strict=True):
            length = rng.choice([4.5, 4.5, 4.5, 6.0, 12.0])
            phase = rng.uniform(0, 2 * np.pi)
            speed = v0 * (1.0 + 0.04 * np.sin(2 * np.pi * grid / 25.0 + phase))
            front = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * 0.05)])
            strength = 3000.0 * rng.lognormal(0.0, 0.35) * (3.0 if length > 10 else 1.0)
            for line, side in ((lane, 1), (lane + 1, -1)):
                sx = xs + (stagger_m if line % 2 else 0.0)
                t_on = t0 + np.interp(sx - 0.5, front, grid)
                t_off = t0 + np.interp(sx + 1.5 + length, front, grid)
                for i in range(sx.size):
                    rows.append(
                        (f"L{line}-{i:03d}", t_on[i], t_off[i], strength, side, vehicle, length)
                    )
            vehicle += 1
    columns = ["sensor_id", "t_on", "t_off", "strength_nT", "side", "veh", "length"]
    det = pd.DataFrame(rows, columns=columns)
    n = len(det)
    det["strength_nT"] *= rng.lognormal(0.0, 0.1, n)
    noise = rng.normal(0.0, sigma_time_s, n) if sigma_time_s > 0 else np.zeros(n)
    det["t_on"] += noise
    det["t_off"] += noise
    det = det[rng.random(n) >= p_miss]
    # A long vehicle's event split in two by a 20 ms gap a third of the way through.
    split = det[(det["length"] > 10.0) & (rng.random(len(det)) < p_split)]
    if len(split):
        cut = split["t_on"] + (split["t_off"] - split["t_on"]) / 3.0
        second = split.assign(t_on=cut + 0.02)
        det.loc[split.index, "t_off"] = cut
        det = pd.concat([det, second], ignore_index=True)
    flip = rng.random(len(det)) < p_side_error
    det.loc[flip, "side"] = -det.loc[flip, "side"]
    span_h = (det["t_on"].max() - det["t_on"].min()) / 3600.0
    counts = rng.poisson(false_per_sensor_h * span_h, len(sensors))
    if counts.sum():
        t = rng.uniform(det["t_on"].min(), det["t_on"].max(), counts.sum())
        false = pd.DataFrame(
            {
                "sensor_id": np.repeat(sensors["sensor_id"].to_numpy(), counts),
                "t_on": t,
                "t_off": t + rng.lognormal(np.log(0.4), 0.5, t.size),
                "strength_nT": rng.lognormal(np.log(400.0), 0.5, t.size),
                "side": rng.choice([-1, 1], t.size),
                "veh": -1,
                "length": 0.0,
            }
        )
        det = pd.concat([det, false], ignore_index=True)
    det = det.sort_values("t_on", kind="stable").reset_index(drop=True)
    det.insert(0, "det_id", [f"d{i:06d}" for i in range(len(det))])
    det["side"] = det["side"].astype(np.int8)
    vehicle_of = det.pop("veh").to_numpy()
    det = det.drop(columns="length")
    return Case(sensors, det, vehicle_of)
