"""Fig. 5(b) of Ren, Tu & Geng: Kalman velocity variance of CV against CA, one vehicle.

Run from the repository root::

    PYTHONPATH=src /work/venv/bin/python benchmarks/fig5b_kalman.py

It prints the converged velocity variances against the paper's, writes
``benchmarks/results/fig5b_kalman.json`` and draws ``benchmarks/results/fig5b_kalman.png``.

The experiment
--------------
One vehicle passes sensors every 15 m; the only measurement is "the vehicle is at the
sensor's position at the detection time". The Kalman velocity variance ``P_vv`` after each
update is plotted over the sensors passed. In a linear Kalman filter ``P`` does not depend on
the measured values, only on the times, so the curves are exact, not sampled.

The paper gives ``Q_a`` only for CA (``√Q_a`` from ``0.5 a_max`` to ``a_max``). Everything else
is our assumption, stated here and in the JSON:

- ``a_max`` = 0–100 km/h in 10 s = 2.78 m/s² (an ordinary car takes 9–12 s).
- Speed 50 km/h (13.9 m/s), the urban limit on a road like Zhangba East Road: a detection every
  1.08 s.
- Measurement variance ``r = (σ_t v)² + σ_x²`` with the library defaults σ_t = 0.025 s and
  σ_x = 0.5 m: 0.37 m².
- CV's noise follows the same rule as CA's, each on its own driven state (Bar-Shalom): CV's
  white acceleration with ``Q_a`` = (0.5 a_max)² (the CV curve of the ordering) and a_max²
  (shown too). The per-step ``Q_a`` (m²/s⁴) becomes the continuous intensity with
  :func:`flowtrack.kalman.white_noise_intensity` at the 1.08 s period.
- Prior at the first sensor: position variance 100 m², speed (5 m/s)², acceleration a_max².
  The steady state does not depend on it.

The paper does not give its measurement noise either, so the figure is drawn twice: with our
default ``r`` and with ``r`` calibrated so that CA a_max² converges to the paper's 7.5, which
leaves the paper's other two values as predictions to check. Beyond the figure the script
reports (1) the curves with the discrete piecewise-constant noise (filterpy's
``Q_discrete_white_noise``, which the paper probably used), (2) grids over speed and ``σ_x``,
(3) Monte Carlo runs on vehicles whose speed really varies, giving the filters' actual velocity
error next to their self-assessed variance.

What we find (numbers of the default run; ``tests/test_kalman.py`` asserts the orderings)
-----------------------------------------------------------------------------------------
- With ``r`` calibrated on the paper (2.85 m², σ ≈ 1.7 m: plausible if a detection's time
  stands anywhere in its several-metre occupancy window), the ordering CV < CA (0.5 a_max)²
  < CA a_max² is reproduced with a clear margin (2.39 < 4.11 < 7.5), and CA (0.5 a_max)²
  comes to 4.11 against the paper's 4.5 — at any speed from 30 to 100 km/h (4.02–4.12). CV
  comes to 2.39, not ~1; it reaches 1 only with ``Q_a`` ≈ (0.27 a_max)² (or at 126 km/h),
  so the paper's CV must have used less noise than the rule it states for CA.
- With our own sensor noise (``r`` = 0.37 m²) the CA values are about a third of the
  paper's (1.30 and 2.43 against 4.5 and 7.5; CV 1.28), and CV (0.5 a_max)² is below
  CA (0.5 a_max)² only above ~49 km/h: at the 50 km/h reference the ordering holds by 1.7 %,
  a coincidence of the chosen speed, not a finding. CV with ``Q_a = a_max²`` is above CA
  with the same ``Q_a`` at 30 and 50 km/h, below it at 80 km/h.
- The discrete piecewise-constant noise gives nearly the same values (1.13, 2.62, 1.27, 2.29).
- ``P_vv`` is each filter's own claim, set by the chosen noise levels; the paper's reason
  ("speed is not measured") explains why the unobserved acceleration costs CA variance at
  equal ``Q_a``, not which model wins. The actual errors (Monte Carlo, 1000 vehicles) are
  below every filter's ``P_vv`` (the ``Q_a`` rule overstates ordinary motion), and on vehicles
  whose speed swings by up to ±4 m/s (accelerations up to 2.5 m/s²) CV (0.5 a_max)² has the
  lowest velocity error (MSE 0.50 against 0.77 and 1.32 for CA): the paper's practical
  choice of CV holds here, for a reason its figure does not show.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from _results import RESULTS_DIR, save_figure, write_json
from scipy.optimize import brentq

from flowtrack.kalman import (
    A_MAX_MPS2,
    MOTION_MODELS,
    SIGMA_T_S,
    SIGMA_X_M,
    STATE_DIM,
    filter_batch,
    initial_state,
    measurement_variance,
    predict,
    update,
    white_noise_intensity,
)

SPACING_M = 15.0
SPEED_MPS = 50 / 3.6
N_SENSORS = 30
PRIOR_VAR_POSITION_M2 = 100.0
PRIOR_VAR_SPEED_M2S2 = 5.0**2
PAPER = {"cv_half": 1.0, "ca_half": 4.5, "ca_full": 7.5}
"""Converged velocity variances read from the paper's text, (m/s)²."""

FILTERS = {
    "cv_half": ("cv", 0.25),
    "cv_full": ("cv", 1.0),
    "ca_half": ("ca", 0.25),
    "ca_full": ("ca", 1.0),
}
"""Curve name → (model, Q_a as a fraction of a_max²)."""

LABELS = {
    "cv_half": "CV, $Q_a=(0.5a_{max})^2$",
    "cv_full": "CV, $Q_a=a_{max}^2$",
    "ca_half": "CA, $Q_a=(0.5a_{max})^2$",
    "ca_full": "CA, $Q_a=a_{max}^2$",
}


def _sensor_line(speed_mps: float):
    """Detection period (s), times (s) and sensor positions (m) of the constant-speed pass."""
    period = SPACING_M / speed_mps
    return period, np.arange(N_SENSORS) * period, np.arange(N_SENSORS) * SPACING_M


def velocity_variance(
    name: str,
    speed_mps: float = SPEED_MPS,
    r_m2: float | None = None,
    q_a_fraction: float | None = None,
) -> np.ndarray:
    """Kalman velocity variance after each sensor, (m/s)², continuous white-noise model.

    ``name`` is a key of :data:`FILTERS`; ``r_m2`` defaults to the library's
    :func:`measurement_variance` at the speed; ``q_a_fraction`` overrides the filter's
    ``Q_a / a_max²``.
    """
    model, fraction = FILTERS[name]
    fraction = fraction if q_a_fraction is None else q_a_fraction
    period, t, z = _sensor_line(speed_mps)
    r = measurement_variance(speed_mps) if r_m2 is None else r_m2
    q = white_noise_intensity(fraction * A_MAX_MPS2**2, period, model)
    x0, P0 = initial_state(model, 0.0, speed_mps, PRIOR_VAR_POSITION_M2, PRIOR_VAR_SPEED_M2S2)
    return filter_batch(t, z, x0, P0, q, r).P[:, 1, 1]


def velocity_variance_discrete(name: str, speed_mps: float = SPEED_MPS, r_m2=None) -> np.ndarray:
    """The same curve with Bar-Shalom's discrete piecewise-constant noise (DWNA / DWPA).

    ``Q = Γ Γᵀ Q_a`` with ``Γ = [T²/2, T]`` (CV) or ``[T²/2, T, 1]`` (CA): filterpy's
    ``Q_discrete_white_noise``. Only valid for the regular steps of this experiment.
    """
    model, fraction = FILTERS[name]
    period, _, z = _sensor_line(speed_mps)
    r = measurement_variance(speed_mps) if r_m2 is None else r_m2
    F, _ = MOTION_MODELS[model](period, 0.0)
    gamma = np.array([period**2 / 2, period, 1.0][: STATE_DIM[model]])
    Q = np.outer(gamma, gamma) * fraction * A_MAX_MPS2**2
    x, P = initial_state(model, 0.0, speed_mps, PRIOR_VAR_POSITION_M2, PRIOR_VAR_SPEED_M2S2)
    out = np.empty(N_SENSORS)
    for i in range(N_SENSORS):
        if i:
            x, P = predict(x, P, F, Q)
        x, P, _, _ = update(x, P, z[i], r)
        out[i] = P[1, 1]
    return out


def ordering_holds(values: dict[str, float]) -> bool:
    """The paper's ordering CV(0.5 a_max)² < CA(0.5 a_max)² < CA a_max²."""
    return values["cv_half"] < values["ca_half"] < values["ca_full"]


def converged(speed_mps: float = SPEED_MPS, r_m2: float | None = None) -> dict[str, float]:
    """Velocity variance at the last sensor for every filter, (m/s)²."""
    return {name: float(velocity_variance(name, speed_mps, r_m2)[-1]) for name in FILTERS}


def calibrated_measurement_variance(speed_mps: float = SPEED_MPS) -> float:
    """The ``r`` (m²) at which CA a_max² converges to the paper's 7.5 (m/s)².

    The paper does not give its measurement noise; calibrating it on one reported value
    leaves the other two (CA (0.5 a_max)² ≈ 4.5, CV ≈ 1) as predictions to check.
    """
    target = PAPER["ca_full"]
    return float(
        brentq(lambda r: velocity_variance("ca_full", speed_mps, r)[-1] - target, 1e-3, 1e3)
    )


def cv_noise_for_paper_value(r_m2: float, speed_mps: float = SPEED_MPS) -> float:
    """``Q_a / a_max²`` that makes CV converge to the paper's ~1 (m/s)² at ``r_m2``."""
    target = PAPER["cv_half"]
    return float(
        brentq(
            lambda f: velocity_variance("cv_half", speed_mps, r_m2, q_a_fraction=f)[-1] - target,
            1e-6,
            10.0,
        )
    )


def crossover_speed_kmh(low_kmh: float = 20.0, high_kmh: float = 120.0) -> float:
    """Speed (km/h) above which CV (0.5 a_max)² has the lower variance than CA (0.5 a_max)²,
    with the default measurement variance at each speed."""

    def gap(kmh):
        values = converged(kmh / 3.6)
        return values["cv_half"] - values["ca_half"]

    return float(brentq(gap, low_kmh, high_kmh))


def calibrated_by_speed(speeds_kmh=(30, 50, 80, 100)) -> list[dict]:
    """At each speed, ``r`` calibrated on the paper's CA a_max² and the converged variances."""
    rows = []
    for kmh in speeds_kmh:
        r = calibrated_measurement_variance(kmh / 3.6)
        values = converged(kmh / 3.6, r)
        rows.append(
            {"speed_kmh": kmh, "r_m2": r, **values, "ordering_holds": ordering_holds(values)}
        )
    return rows


def sensitivity(speeds_kmh=(30, 50, 80), sigmas_x_m=(0.3, 0.5, 1.0)) -> list[dict]:
    """Converged variances over a grid of speeds and trigger spreads."""
    rows = []
    for kmh in speeds_kmh:
        for sx in sigmas_x_m:
            speed = kmh / 3.6
            r = float(measurement_variance(speed, SIGMA_T_S, sx))
            values = converged(speed, r)
            rows.append(
                {
                    "speed_kmh": kmh,
                    "sigma_x_m": sx,
                    "r_m2": r,
                    **values,
                    "ordering_holds": ordering_holds(values),
                }
            )
    return rows


def _crossings(t, pos, queries):
    """Times at which each row's increasing ``pos`` reaches each query position (row-wise)."""
    n, m = pos.shape
    span = pos.max() - pos.min() + queries.max() - queries.min() + 1.0
    offset = span * np.arange(n)[:, None]
    flat = (pos + offset).ravel()
    idx = np.searchsorted(flat, (queries + offset).ravel()).reshape(queries.shape)
    idx = np.clip(idx - np.arange(n)[:, None] * m, 1, m - 1)
    rows = np.arange(n)[:, None]
    p0, p1 = pos[rows, idx - 1], pos[rows, idx]
    w = (queries - p0) / (p1 - p0)
    return t[idx - 1] + w * (t[idx] - t[idx - 1])


def monte_carlo(n_vehicles: int = 1000, seed: int = 0, amplitude_mps: float = 4.0) -> dict:
    """Actual velocity errors of the four filters on simulated vehicles.

    Each vehicle's speed is ``v̄ + A sin(2π t / P + φ)`` with ``A ~ U(0, amplitude)``,
    ``P ~ U(10, 40)`` s, ``φ ~ U(0, 2π)``: accelerations up to ~a_max, as in stop-free urban
    traffic; ``amplitude_mps = 0`` is the constant-speed case. Detections fire where the
    vehicle reaches ``x_s + ε_x`` (ε_x ~ N(0, σ_x²)) and are stamped ``+ ε_t``
    (ε_t ~ N(0, σ_t²)). Returns, per filter, the mean squared velocity error and the mean
    ``P_vv`` over the last 10 sensors.
    """
    rng = np.random.default_rng(seed)
    dt = 0.01
    t = np.arange(0.0, 1.5 * N_SENSORS * SPACING_M / (SPEED_MPS - amplitude_mps), dt)
    amp = rng.uniform(0, amplitude_mps, (n_vehicles, 1))
    per = rng.uniform(10, 40, (n_vehicles, 1))
    phase = rng.uniform(0, 2 * np.pi, (n_vehicles, 1))
    omega = 2 * np.pi / per
    pos = SPEED_MPS * t - amp / omega * (np.cos(omega * t + phase) - np.cos(phase))
    sensors = np.arange(N_SENSORS) * SPACING_M
    trigger = sensors + rng.normal(0, SIGMA_X_M, (n_vehicles, N_SENSORS))
    t_true = _crossings(t, pos, trigger)
    speed_true = SPEED_MPS + amp * np.sin(omega * t_true + phase)
    t_det = t_true + rng.normal(0, SIGMA_T_S, t_true.shape)
    # Clock noise can swap two detections a few ms apart; keep each track time-ordered.
    order = np.argsort(t_det, axis=1, kind="stable")
    t_det = np.take_along_axis(t_det, order, 1)
    z = np.take_along_axis(np.broadcast_to(sensors, t_det.shape), order, 1)
    speed_true = np.take_along_axis(speed_true, order, 1)
    period = SPACING_M / SPEED_MPS
    r = measurement_variance(SPEED_MPS)
    out = {}
    for name, (model, fraction) in FILTERS.items():
        q = white_noise_intensity(fraction * A_MAX_MPS2**2, period, model)
        x0, P0 = initial_state(
            model, np.zeros(n_vehicles), SPEED_MPS, PRIOR_VAR_POSITION_M2, PRIOR_VAR_SPEED_M2S2
        )
        f = filter_batch(t_det, z, x0, P0, q, r)
        err2 = (f.x[:, -10:, 1] - speed_true[:, -10:]) ** 2
        out[name] = {"mse": float(err2.mean()), "mean_p_vv": float(f.P[:, -10:, 1, 1].mean())}
        out[name]["mse_by_sensor"] = ((f.x[..., 1] - speed_true) ** 2).mean(axis=0).tolist()
    return out


def _plot(path: Path, curves_by_r: dict[float, dict[str, np.ndarray]], varying: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    sensors = np.arange(1, N_SENSORS + 1)
    colours = {"cv_half": "C0", "cv_full": "C9", "ca_half": "C1", "ca_full": "C3"}
    titles = ["default r", "r calibrated on the paper's CA $a_{max}^2$"]
    for ax, (r, curves), title in zip(axes, curves_by_r.items(), titles, strict=False):
        for name, curve in curves.items():
            ax.plot(sensors, curve, marker=".", color=colours[name], label=LABELS[name])
        for name, value in PAPER.items():
            ax.axhline(value, color=colours[name], linestyle=":", linewidth=1)
        ax.set_ylim(0, 10)
        ax.set_xlabel("sensors passed")
        ax.set_ylabel("Kalman velocity variance $P_{vv}$ (m/s)$^2$")
        ax.set_title(f"{title}: r = {r:.2f} m² (dotted: paper)", fontsize=10)
        ax.legend(fontsize=8)
    for name in FILTERS:
        axes[2].plot(
            sensors, varying[name]["mse_by_sensor"], color=colours[name], label=LABELS[name]
        )
    axes[2].set_xlabel("sensors passed")
    axes[2].set_ylabel("actual velocity MSE (m/s)$^2$")
    axes[2].set_title("Monte Carlo, speed swinging up to ±4 m/s, default r", fontsize=10)
    axes[2].legend(fontsize=8)
    fig.suptitle(
        f"Fig. 5(b): one vehicle, sensors every {SPACING_M:g} m, {SPEED_MPS * 3.6:g} km/h, "
        f"$a_{{max}}$ = {A_MAX_MPS2:.2f} m/s²",
        fontsize=10,
    )
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=RESULTS_DIR)
    parser.add_argument("--vehicles", type=int, default=1000, help="Monte Carlo vehicles")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args(argv)

    r_default = float(measurement_variance(SPEED_MPS))
    r_paper = calibrated_measurement_variance()
    curves = {name: velocity_variance(name) for name in FILTERS}
    curves_paper = {name: velocity_variance(name, r_m2=r_paper) for name in FILTERS}
    values = {name: float(c[-1]) for name, c in curves.items()}
    values_paper = {name: float(c[-1]) for name, c in curves_paper.items()}
    settled = {
        name: bool(abs(c[-1] - c[-5]) <= 1e-3 * c[-1])
        for name, c in [*curves.items(), *curves_paper.items()]
    }
    discrete = {name: float(velocity_variance_discrete(name)[-1]) for name in FILTERS}
    cv_fraction = cv_noise_for_paper_value(r_paper)
    crossover = crossover_speed_kmh()
    grid = sensitivity()
    grid_paper = calibrated_by_speed()
    steady = monte_carlo(args.vehicles, args.seed, amplitude_mps=0.0)
    varying = monte_carlo(args.vehicles, args.seed)

    print(
        f"Fig. 5(b): converged Kalman velocity variance P_vv, (m/s)^2; one vehicle at "
        f"{SPEED_MPS * 3.6:g} km/h, sensors every {SPACING_M:g} m"
    )
    print(
        f"  default r = {r_default:.3f} m^2 (sigma_t {SIGMA_T_S} s, sigma_x {SIGMA_X_M} m); "
        f"paper-calibrated r = {r_paper:.3f} m^2 (CA a_max^2 -> 7.5)"
    )
    print(
        f"{'filter':<10}{'default r':>10}{'paper r':>9}{'paper':>7}{'discrete':>10}"
        f"{'MC const':>10}{'MC vary':>9}"
    )
    for name in FILTERS:
        paper = f"{PAPER[name]:.1f}" if name in PAPER else "-"
        print(
            f"{name:<10}{values[name]:>10.3f}{values_paper[name]:>9.3f}{paper:>7}"
            f"{discrete[name]:>10.3f}{steady[name]['mse']:>10.3f}{varying[name]['mse']:>9.3f}"
        )
    print("  (discrete: piecewise-constant noise at default r; MC: actual velocity MSE, default r)")
    for label, vals in [("default r", values), ("paper-calibrated r", values_paper)]:
        verdict = "holds" if ordering_holds(vals) else "does NOT hold"
        margin = vals["ca_half"] / vals["cv_half"] - 1
        print(
            f"ordering CV(0.5a)^2 < CA(0.5a)^2 < CA(a)^2 at {label}: {verdict} "
            f"(CA(0.5a)^2 vs CV(0.5a)^2: {margin:+.1%})"
        )
    print(f"at default r, CV(0.5a)^2 is below CA(0.5a)^2 only above {crossover:.1f} km/h")
    print(
        f"at paper-calibrated r, CV converges to 1 only with Q_a = {cv_fraction:.3f} a_max^2 "
        f"= ({np.sqrt(cv_fraction):.2f} a_max)^2"
    )
    print(f"all curves settled (last 5 sensors within 0.1 %): {all(settled.values())}")
    best = min(FILTERS, key=lambda n: varying[n]["mse"])
    print(f"lowest actual velocity MSE on speed-varying vehicles: {best}")
    for title, rows in [
        ("sensitivity at default sigma_t, converged P_vv:", grid),
        ("r calibrated on the paper's CA a_max^2 = 7.5 at each speed:", grid_paper),
    ]:
        print(title)
        print(
            f"{'km/h':>6}{'sx m':>6}{'r m2':>7}"
            + "".join(f"{n:>9}" for n in FILTERS)
            + "  ordering"
        )
        for row in rows:
            print(
                f"{row['speed_kmh']:>6}{row.get('sigma_x_m', '-'):>6}{row['r_m2']:>7.2f}"
                + "".join(f"{row[n]:>9.3f}" for n in FILTERS)
                + f"  {row['ordering_holds']}"
            )

    payload = {
        "experiment": "Ren-Tu-Geng Fig. 5(b): Kalman velocity variance, CV vs CA",
        "command": "PYTHONPATH=src python benchmarks/fig5b_kalman.py",
        "assumptions": {
            "a_max_mps2": A_MAX_MPS2,
            "speed_mps": SPEED_MPS,
            "spacing_m": SPACING_M,
            "n_sensors": N_SENSORS,
            "r_m2_default": r_default,
            "r_m2_paper_calibrated": r_paper,
            "sigma_t_s": SIGMA_T_S,
            "sigma_x_m": SIGMA_X_M,
            "noise_model": "continuous white noise (CWNA for CV, CWPA for CA), "
            "q = Q_a*T (CV), Q_a/T (CA), T = spacing/speed",
            "prior_var_position_m2": PRIOR_VAR_POSITION_M2,
            "prior_var_speed_m2s2": PRIOR_VAR_SPEED_M2S2,
            "prior_var_accel_m2s4": A_MAX_MPS2**2,
        },
        "paper": PAPER,
        "converged_default_r": values,
        "converged_paper_r": values_paper,
        "all_settled_within_1e-3": all(settled.values()),
        "ordering_holds_default_r": ordering_holds(values),
        "ordering_holds_paper_r": ordering_holds(values_paper),
        "cv_below_ca_above_kmh_default_r": crossover,
        "cv_q_a_over_a_max2_for_paper_cv_at_paper_r": cv_fraction,
        "curves_default_r": {name: c.tolist() for name, c in curves.items()},
        "curves_paper_r": {name: c.tolist() for name, c in curves_paper.items()},
        "converged_discrete_noise_default_r": discrete,
        "sensitivity_default_sigma_t": grid,
        "paper_calibrated_by_speed": grid_paper,
        "monte_carlo": {
            "vehicles": args.vehicles,
            "seed": args.seed,
            "constant_speed": steady,
            "speed_varying_4mps": varying,
        },
    }
    write_json(args.out / "fig5b_kalman.json", payload)
    if not args.no_plot:
        _plot(args.out / "fig5b_kalman.png", {r_default: curves, r_paper: curves_paper}, varying)
    print(f"wrote {args.out / 'fig5b_kalman.json'}" + ("" if args.no_plot else " and .png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
