"""Throughput of the batched Kalman filter at the scale of an hour of the paper's road.

Run from the repository root (one benchmark at a time, niced: the machine is shared)::

    PYTHONPATH=src nice /work/venv/bin/python benchmarks/kalman_throughput.py

Synthetic tracks (ragged, 100–300 detections, a cross-section every 7.5 m seen by both lane
lines a few ms apart, now and then a stop of 1–3 min) are laid out with
:func:`flowtrack.kalman.pad_tracks`, filtered and smoothed in one batch per model; the one-hop
tracker's inner step (predict + update of every live track, arrival times of every track ×
candidate pair) is timed on its own; the same filter called one track at a time on a
sample gives the per-track loop it replaces; and a CV filter of 100 steps over batches of
10–5,000 tracks splits a step's time into a fixed part and a part per track (the ratio is
``flowtrack.tracks.FILTER_STEP_COST``'s).
Prints a table and writes ``benchmarks/results/kalman_throughput.json``. It measures and
asserts nothing.
"""

from __future__ import annotations

import argparse
import sys
import time
import tracemalloc

import numpy as np
from _results import RESULTS_DIR, command, machine, write_json

from flowtrack.kalman import (
    MOTION_MODELS,
    filter_batch,
    initial_state,
    measurement_variance,
    pad_tracks,
    predict,
    predict_arrival,
    rts_smooth,
    update,
)

Q = {"cv": 2.0, "ca": 2.0}
"""Process-noise intensities used (m²/s³ CV, m²/s⁵ CA); throughput does not depend on them."""


def synthetic_detections(n_detections: int, mean_per_track: int, seed: int):
    """Long-format ``(track, t, z)`` of ragged tracks: ~``n_detections`` in all, seconds/metres."""
    rng = np.random.default_rng(seed)
    n_tracks = max(1, n_detections // mean_per_track)
    length = rng.integers(mean_per_track // 2, 3 * mean_per_track // 2 + 1, n_tracks)
    track = np.repeat(np.arange(n_tracks), length)
    first = np.cumsum(length) - length
    step = np.arange(track.size) - first[track]
    speed = rng.uniform(3.0, 30.0, n_tracks)[track]
    # Two lane lines: every other detection is the same cross-section a few ms later.
    z = 7.5 * (step // 2)
    jitter = np.where(step % 2, rng.uniform(0.0, 0.01, track.size), 0.0)
    # Now and then a queue holds the vehicle 1–3 min; the delay carries to the track's end.
    extra = np.where(rng.random(track.size) < 0.002, rng.uniform(60, 180, track.size), 0.0)
    extra[first] = 0.0
    held = np.cumsum(extra)
    held -= held[first][track]
    t = rng.uniform(0, 3600, n_tracks)[track] + z / speed + jitter + held
    z = z + rng.normal(0, 0.5, z.size)
    shuffle = rng.permutation(track.size)
    return track[shuffle], t[shuffle], z[shuffle]


def _timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def run_model(model: str, padded, n_loop: int) -> dict:
    n = padded.t.shape[0]
    r = measurement_variance(15.0)
    x0, P0 = initial_state(model, np.nan_to_num(padded.z[:, 0]), 15.0, 100.0, 25.0)
    tracemalloc.start()
    filtered, t_filter = _timed(filter_batch, padded.t, padded.z, x0, P0, Q[model], r)
    (_, _), t_smooth = _timed(rts_smooth, padded.t, filtered.x, filtered.P, Q[model])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    n_det = int(np.isfinite(padded.z).sum())

    # The one-hop tracker's inner step at this many live tracks.
    x, P = filtered.x[:, -1], filtered.P[:, -1]
    dt = np.full(n, 1.0)
    (xp, Pp), t_predict = _timed(predict, x, P, *MOTION_MODELS[model](dt, Q[model]))
    _, t_update = _timed(update, xp, Pp, xp[:, 0] + 0.3, r)
    targets = x[:, None, 0] + np.linspace(5, 40, 20)[None, :]
    _, t_arrival = _timed(predict_arrival, x[:, None, :], P[:, None], targets, Q[model])

    # The same filter one track at a time, on a sample, as a per-track loop would run it.
    start = time.perf_counter()
    loop_det = 0
    for i in range(min(n_loop, n)):
        seen = np.isfinite(padded.z[i])
        filter_batch(padded.t[i, seen], padded.z[i, seen], x0[i], P0[i], Q[model], r)
        loop_det += int(seen.sum())
    t_loop = time.perf_counter() - start
    return {
        "model": model,
        "tracks": n,
        "padded_width": int(padded.t.shape[1]),
        "detections": n_det,
        "filter_s": t_filter,
        "smooth_s": t_smooth,
        "filter_det_per_s": n_det / t_filter,
        "smooth_det_per_s": n_det / t_smooth,
        "peak_traced_mb": peak / 2**20,
        "step_tracks": n,
        "predict_s": t_predict,
        "update_s": t_update,
        "arrival_pairs": int(targets.size),
        "arrival_s": t_arrival,
        "loop_det_per_s": loop_det / t_loop,
        "batch_speedup_vs_loop": (n_det / t_filter) / (loop_det / t_loop),
    }


STEP_BATCHES = (10, 100, 1000, 5000)
"""Tracks per batch in the step-cost fit."""


def step_cost(n_steps: int = 100, repeat: int = 3) -> dict:
    """Least-squares fit of a CV filter step's time, ``fixed + per_track × tracks`` (µs)."""
    rng = np.random.default_rng(0)
    seconds = []
    for n in STEP_BATCHES:
        t = np.cumsum(rng.random((n, n_steps)), axis=1)
        x0, P0 = np.zeros((n, 2)), np.tile(np.eye(2), (n, 1, 1))
        best = min(
            _timed(filter_batch, t, 10.0 * t, x0, P0, Q["cv"], 0.25)[1] for _ in range(repeat)
        )
        seconds.append(best / n_steps)
    per_track, fixed = np.polyfit(STEP_BATCHES, 1e6 * np.asarray(seconds), 1)
    return {
        "batches": list(STEP_BATCHES),
        "step_us": [1e6 * s for s in seconds],
        "fixed_us": float(fixed),
        "per_track_us": float(per_track),
        "ratio": float(fixed / per_track),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--detections", type=int, default=1_000_000)
    parser.add_argument("--per-track", type=int, default=200, help="mean detections per track")
    parser.add_argument("--loop-sample", type=int, default=100, help="tracks run one at a time")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=RESULTS_DIR / "kalman_throughput.json")
    args = parser.parse_args(argv)

    track, t, z = synthetic_detections(args.detections, args.per_track, args.seed)
    padded, t_pad = _timed(pad_tracks, track, t, z)
    rows = [run_model(model, padded, args.loop_sample) for model in ("cv", "ca")]

    print(
        f"{track.size:,} detections in {padded.t.shape[0]:,} tracks "
        f"(padded to {padded.t.shape[1]}); pad_tracks {t_pad:.2f} s"
    )
    header = (
        "model",
        "filter s",
        "det/s",
        "smooth s",
        "det/s",
        "peak MB",
        "loop det/s",
        "speedup",
        "step ms",
        "arrival ms",
    )
    print("".join(f"{h:>11}" for h in header))
    for row in rows:
        step_ms = 1e3 * (row["predict_s"] + row["update_s"])
        cells = (
            row["model"],
            f"{row['filter_s']:.2f}",
            f"{row['filter_det_per_s']:.3g}",
            f"{row['smooth_s']:.2f}",
            f"{row['smooth_det_per_s']:.3g}",
            f"{row['peak_traced_mb']:.0f}",
            f"{row['loop_det_per_s']:.3g}",
            f"{row['batch_speedup_vs_loop']:.0f}x",
            f"{step_ms:.1f}",
            f"{1e3 * row['arrival_s']:.1f}",
        )
        print("".join(f"{c:>11}" for c in cells))
    print(
        f"step: predict+update of {rows[0]['step_tracks']:,} tracks; arrival: "
        f"{rows[0]['arrival_pairs']:,} track x candidate pairs"
    )
    steps = step_cost()
    print(
        f"CV filter step: {steps['fixed_us']:.0f} us fixed + {steps['per_track_us']:.2f} us per "
        f"track (ratio {steps['ratio']:.0f}); per batch of {steps['batches']}: "
        + ", ".join(f"{v:.0f}" for v in steps["step_us"])
        + " us"
    )
    payload = {
        "benchmark": "batched Kalman filter throughput",
        "command": command("kalman_throughput.py", argv),
        "machine": machine(),
        "detections": int(track.size),
        "pad_tracks_s": t_pad,
        "models": rows,
        "step_cost": steps,
    }
    write_json(args.out, payload)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
