"""Tests of flowtrack.kalman: models, filter steps, arrival times, batches, smoother."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm
from scipy.stats import norm

from flowtrack import kalman as K

FLOATS = {"allow_nan": False, "allow_infinity": False}


def _van_loan(k: int, dt: float, q: float):
    """F and Q of a k-integrator chain by Van Loan's matrix-exponential method."""
    A = np.eye(k, k, 1)
    G = np.zeros((k, 1))
    G[-1] = 1.0
    M = np.zeros((2 * k, 2 * k))
    M[:k, :k] = -A
    M[:k, k:] = q * G @ G.T
    M[k:, k:] = A.T
    E = expm(M * dt)
    F = E[k:, k:].T
    return F, F @ E[:k, k:]


def _passages(speed, accel=0.0, spacing=15.0, n=40):
    """Exact times at which a vehicle starting at 0 reaches sensors every ``spacing`` m."""
    x = np.arange(n) * spacing
    if accel == 0:
        return x / speed, x
    return (np.sqrt(speed**2 + 2 * accel * x) - speed) / accel, x


def _filtered_track(model="cv", speed=14.0, q=1.0, r=0.4, n=20):
    t, z = _passages(speed, n=n)
    x0, P0 = K.initial_state(model, 0.0, 10.0, 100.0, 25.0)
    return K.filter_batch(t, z, x0, P0, q, r)


# --------------------------------------------------------------------------- models


@pytest.mark.parametrize(("name", "k"), [("cv", 2), ("ca", 3)])
@pytest.mark.parametrize("dt", [1e-3, 0.5, 1.08, 30.0])
def test_models_equal_van_loan_discretisation(name, k, dt):
    F, Q = K.MOTION_MODELS[name](dt, 2.5)
    F_ref, Q_ref = _van_loan(k, dt, 2.5)
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(Q, Q_ref, rtol=1e-6, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    st.sampled_from(["cv", "ca"]),
    st.floats(0.0, 60.0, **FLOATS),
    st.floats(0.0, 60.0, **FLOATS),
    st.floats(1e-3, 10.0, **FLOATS),
)
def test_process_noise_composes_over_irregular_steps(name, dt1, dt2, q):
    model = K.MOTION_MODELS[name]
    F1, Q1 = model(dt1, q)
    F2, Q2 = model(dt2, q)
    F12, Q12 = model(dt1 + dt2, q)
    np.testing.assert_allclose(F2 @ F1, F12, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        F2 @ Q1 @ F2.T + Q2, Q12, rtol=1e-9, atol=1e-9 * np.abs(Q12).max() + 1e-300
    )


def test_white_noise_intensity_matches_one_step_spread():
    T, q_a = 1.08, K.A_MAX_MPS2**2
    q_cv = K.white_noise_intensity(q_a, T, "cv")
    q_ca = K.white_noise_intensity(q_a, T, "ca")
    # Var of the driven state over one period equals the discrete model's: CV Δv, CA Δa.
    assert K.cv_model(T, q_cv)[1][1, 1] == pytest.approx(q_a * T**2)
    assert K.ca_model(T, q_ca)[1][2, 2] == pytest.approx(q_a)
    with pytest.raises(ValueError, match="model"):
        K.white_noise_intensity(q_a, T, "ct")


def test_measurement_variance_default():
    assert K.measurement_variance(20.0, 0.02, 0.5) == pytest.approx(0.4**2 + 0.5**2)
    assert K.measurement_variance(0.0) == pytest.approx(K.SIGMA_X_M**2)
    assert K.measurement_variance(-10.0) == K.measurement_variance(10.0)


def test_bad_state_length_is_refused():
    with pytest.raises(ValueError, match="2 \\(CV\\) or 3 \\(CA\\)"):
        K.filter_batch([0.0, 1.0], [0.0, 1.0], np.zeros(4), np.eye(4), 1.0, 1.0)
    with pytest.raises(ValueError, match="model"):
        K.initial_state("cj", 0.0, 1.0, 1.0, 1.0)


# --------------------------------------------------------------------------- filter


def test_cv_converges_to_true_speed_on_exact_data():
    t, z = _passages(17.0)
    x0, P0 = K.initial_state("cv", 0.0, 8.0, 100.0, 100.0)
    f = K.filter_batch(t, z, x0, P0, 0.5, 0.4)
    errors = np.abs(f.x[:, 1] - 17.0)
    assert errors[-1] < 1e-6
    assert errors[-1] < errors[3] < errors[1]
    np.testing.assert_allclose(f.x[10:, 0], z[10:], atol=1e-3)
    assert np.all(np.diff(f.P[1:, 1, 1]) <= 1e-12)  # variance falls to its steady state


def test_ca_tracks_constant_acceleration():
    t, z = _passages(8.0, accel=1.5, n=40)
    x0, P0 = K.initial_state("ca", 0.0, 5.0, 100.0, 25.0)
    f = K.filter_batch(t, z, x0, P0, 0.05, 0.1)
    assert f.x[-1, 2] == pytest.approx(1.5, abs=1e-3)
    assert f.x[-1, 1] == pytest.approx(8.0 + 1.5 * t[-1], abs=1e-3)
    # CV lags behind an accelerating vehicle; CA does not.
    cv = K.filter_batch(t, z, *K.initial_state("cv", 0.0, 5.0, 100.0, 25.0), 0.05, 0.1)
    assert abs(cv.x[-1, 1] - (8.0 + 1.5 * t[-1])) > 10 * abs(f.x[-1, 1] - (8.0 + 1.5 * t[-1]))


def test_update_skips_missing_measurements():
    x, P = K.initial_state("ca", np.array([0.0, 1.0]), 10.0, 1.0, 4.0)
    x1, P1, y, S = K.update(x, P, np.array([np.nan, 1.5]), 0.5)
    np.testing.assert_array_equal(x1[0], x[0])
    np.testing.assert_array_equal(P1[0], P[0])
    assert np.isnan(y[0]) and y[1] == pytest.approx(0.5)
    assert S[1] == pytest.approx(1.5)
    assert x1[1, 0] == pytest.approx(1.0 + 0.5 / 1.5)


def test_log_likelihood_is_the_gaussian_density():
    y, S = np.array([-1.0, 0.0, 2.5]), np.array([0.5, 1.0, 4.0])
    np.testing.assert_allclose(K.log_likelihood(y, S), norm.logpdf(y, scale=np.sqrt(S)))


@settings(max_examples=80, deadline=None)
@given(
    st.sampled_from([2, 3]),
    st.integers(0, 2**32 - 1),
    st.floats(1e-6, 1e3, **FLOATS),
)
def test_update_keeps_covariance_symmetric_psd(k, seed, r):
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(k, k)) * rng.uniform(1e-3, 1e3, size=k)
    P = L @ L.T + 1e-9 * np.eye(k)
    _, P1, _, S = K.update(rng.normal(size=k), P, rng.normal(), r)
    assert np.allclose(P1, P1.T)
    assert np.linalg.eigvalsh(P1).min() >= -1e-9 * np.abs(P).max()
    assert P1[0, 0] <= P[0, 0] * (1 + 1e-9) and S >= r


def test_filter_refuses_times_going_backwards_or_not_finite():
    prior = K.initial_state("cv", 0, 10, 1, 1)
    with pytest.raises(ValueError, match=r"t\[\(2,\)\] = 1 s after t\[\(1,\)\] = 2 s"):
        K.filter_batch([0.0, 2.0, 1.0], [0.0, 15.0, 30.0], *prior, 1, 1)
    with pytest.raises(ValueError, match=r"index \(1, 0\) is not finite"):
        K.filter_batch([[0.0, 1.0], [np.nan, 1.0]], 0.0, *prior, 1, 1)


def test_filter_of_no_tracks_is_empty():
    x0, P0 = K.initial_state("ca", np.zeros(0), 10.0, 1.0, 1.0)
    f = K.filter_batch(np.zeros((0, 0)), np.zeros((0, 0)), x0, P0, 1.0, 1.0)
    assert f.x.shape == (0, 0, 3) and f.P.shape == (0, 0, 3, 3)


# --------------------------------------------------------------------------- arrival time


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_arrival_variance_positive_and_growing_with_distance(model):
    f = _filtered_track(model)
    d = np.array([0.5, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0])
    q = 1.0
    tau, var = K.predict_arrival(f.x[-1], f.P[-1], f.x[-1, 0] + d, q)
    assert np.all(var > 0)
    assert np.all(np.diff(tau) > 0) and np.all(np.diff(var) > 0)
    # Every extra noise term adds.
    _, var_r = K.predict_arrival(f.x[-1], f.P[-1], f.x[-1, 0] + d, q, r=0.25, clock_var=1e-3)
    np.testing.assert_allclose(var_r - var, 0.25 / f.x[-1, 1] ** 2 + 1e-3, rtol=1e-2)
    # The prediction step's position variance grows with the horizon too.
    Ps = K.predict(f.x[-1], f.P[-1], *K.MOTION_MODELS[model](np.array([0.1, 1, 10]), q))[1]
    assert np.all(np.diff(Ps[:, 0, 0]) > 0)


def test_cv_arrival_is_distance_over_speed():
    x, P = np.array([10.0, 12.5]), np.diag([0.3, 0.2])
    tau, var = K.predict_arrival(x, P, 40.0, 0.0)
    assert tau == pytest.approx(30 / 12.5)
    # Delta method with J = [-1/v, -d/v²].
    J = np.array([-1 / 12.5, -30 / 12.5**2])
    assert var == pytest.approx(J @ P @ J)


def test_ca_arrival_solves_the_kinematics_and_is_continuous_at_zero_acceleration():
    x = np.array([[0.0, 10.0, 1.2], [0.0, 10.0, -1.0], [0.0, 10.0, 1e-12], [0.0, 10.0, 0.0]])
    P = np.broadcast_to(np.diag([0.2, 0.5, 0.3]), (4, 3, 3))
    tau, var = K.predict_arrival(x, P, 30.0, 0.5)
    np.testing.assert_allclose(x[:, 1] * tau + 0.5 * x[:, 2] * tau**2, 30.0, rtol=1e-12)
    cv_tau, _ = K.predict_arrival(x[3, :2], P[3, :2, :2], 30.0, 0.5)
    assert tau[2] == pytest.approx(cv_tau, rel=1e-12) and tau[3] == pytest.approx(cv_tau)
    assert np.all(np.isfinite(var)) and var[2] == pytest.approx(var[3], rel=1e-9)


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_arrival_variance_matches_monte_carlo(model):
    rng = np.random.default_rng(7)
    k = K.STATE_DIM[model]
    x = np.array([0.0, 14.0, 0.4][:k])
    P = np.diag([0.3, 0.25, 0.01][:k])
    tau, var = K.predict_arrival(x, P, 15.0, 0.0, v_min=0.0)
    samples = rng.multivariate_normal(x, P, size=200_000)
    exact, _ = K.predict_arrival(samples, np.zeros((k, k)), 15.0, 0.0, v_min=0.0)
    assert exact.mean() == pytest.approx(tau, rel=3e-3)  # first order: Jensen bias ~ σ_v²/v²
    assert exact.var() == pytest.approx(var, rel=0.03)


def test_arrival_stays_finite_and_uncertain_near_zero_speed():
    P = np.diag([0.2, 0.3])
    speeds = np.array([14.0, 2.0, 0.5, 1e-9, 0.0, -3.0])
    x = np.stack([np.zeros(6), speeds], axis=-1)
    tau, var = K.predict_arrival(x, P, 15.0, 1.0)
    assert np.all(np.isfinite(tau)) and np.all(np.isfinite(var))
    assert np.all(tau > 0) and np.all(tau <= 15.0 / K.V_MIN_MPS * (1 + 1e-12))
    np.testing.assert_allclose(tau[2:], 15.0 / K.V_MIN_MPS)  # the floor
    assert np.all(np.diff(var[:3]) > 0) and np.all(var[2:] == var[2])
    # CA braking that would stop short of the target arrives at the floor speed instead.
    xa = np.array([[0.0, 5.0, -2.0], [0.0, 0.0, -1.0], [0.0, 0.1, 0.0]])
    tau_a, var_a = K.predict_arrival(xa, np.diag([0.2, 0.3, 0.5]), 15.0, 0.1)
    assert np.all(np.isfinite(tau_a)) and np.all(tau_a > 0) and np.all(np.isfinite(var_a))
    assert tau_a[0] == pytest.approx(2 * 15.0 / (5.0 + K.V_MIN_MPS))
    assert tau_a[1] == pytest.approx(15.0 / K.V_MIN_MPS)
    assert np.all(var_a > var[0])


def test_target_behind_gives_small_negative_time():
    tau, var = K.predict_arrival(np.array([10.0, 12.0]), np.diag([0.1, 0.1]), 9.9, 1.0)
    assert -0.01 < tau < 0 and var > 0


def test_filter_through_a_long_stop_stays_finite():
    # 100 m at 12 m/s, a 3-minute queue just after the sensor at 60 m, then on at 6 m/s.
    x = np.arange(0.0, 210.0, 15.0)
    t = np.where(x <= 60, x / 12, 60 / 12 + 180 + (x - 60) / 6)
    for model, q in [("cv", 2.0), ("ca", 2.0)]:
        x0, P0 = K.initial_state(model, 0.0, 12.0, 100.0, 25.0)
        f = K.filter_batch(t, x, x0, P0, q, 0.4)
        assert np.all(np.isfinite(f.x)) and np.all(np.isfinite(f.P))
        assert np.all(np.linalg.eigvalsh(f.P).min(axis=-1) > 0)
        assert abs(f.x[7, 1] - 6.0) < 0.3  # speed recovered two detections after the wait
        tau, var = K.predict_arrival(f.x[4], f.P[4], x[5], q)  # right after the stop began
        assert np.isfinite(tau) and np.isfinite(var) and var > 0
        xs, Ps = K.rts_smooth(t, f.x, f.P, q)
        assert np.all(np.isfinite(xs)) and np.all(np.isfinite(Ps))


# --------------------------------------------------------------------------- batches


def _ragged_tracks(rng, n_tracks=12):
    track, t, z = [], [], []
    for i in range(n_tracks):
        n = int(rng.integers(1, 25))
        speed = rng.uniform(3, 30)
        gaps = rng.choice([0.004, 15 / speed, 30 / speed, 60.0], size=n, p=[0.2, 0.6, 0.15, 0.05])
        ti = 100 * rng.random() + np.cumsum(gaps)
        track += [f"v{i:02d}"] * n
        t.append(ti)
        z.append(speed * (ti - ti[0]) + rng.normal(0, 0.5, n))
    t, z = np.concatenate(t), np.concatenate(z)
    shuffle = rng.permutation(t.size)
    return np.array(track)[shuffle], t[shuffle], z[shuffle]


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_batched_filter_and_smoother_equal_one_track_at_a_time(model):
    rng = np.random.default_rng(3)
    track, t, z = _ragged_tracks(rng)
    pad = K.pad_tracks(track, t, z)
    n = pad.track.size
    q = rng.uniform(0.2, 3.0, n)
    r = K.measurement_variance(15.0)
    x0, P0 = K.initial_state(model, np.nan_to_num(pad.z[:, 0]), 12.0, 100.0, 25.0)
    f = K.filter_batch(pad.t, pad.z, x0, P0, q, r)
    xs, Ps = K.rts_smooth(pad.t, f.x, f.P, q)
    for i, tid in enumerate(pad.track):
        mine = track == tid
        order = np.argsort(t[mine], kind="stable")
        ti, zi = t[mine][order], z[mine][order]
        one = K.filter_batch(ti, zi, x0[i], P0[i], q[i], r)
        sx, sP = K.rts_smooth(ti, one.x, one.P, q[i])
        m = ti.size
        np.testing.assert_allclose(f.x[i, :m], one.x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(f.P[i, :m], one.P, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f.y[i, :m], one.y, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(f.S[i, :m], one.S, rtol=1e-12)
        np.testing.assert_allclose(xs[i, :m], sx, rtol=1e-9, atol=1e-8)
        np.testing.assert_allclose(Ps[i, :m], sP, rtol=1e-9, atol=1e-10)
    # row/col map every detection back, in input order.
    np.testing.assert_array_equal(pad.t[pad.row, pad.col], t)
    np.testing.assert_array_equal(pad.z[pad.row, pad.col], z)
    np.testing.assert_array_equal(pad.track[pad.row], track)


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_prediction_is_the_matrix_product_and_independent_of_the_stack(model):
    rng = np.random.default_rng(5)
    n, k = 300, K.STATE_DIM[model]
    x = rng.normal(0, 30, (n, k))
    L = rng.normal(size=(n, k, k))
    P = L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(k)
    F, Q = K.MOTION_MODELS[model](rng.uniform(0, 60, n), rng.uniform(0.1, 3, n))
    xp, Pp = K.predict(x, P, F, Q)
    np.testing.assert_allclose(xp, np.einsum("nij,nj->ni", F, x), rtol=1e-13, atol=1e-12)
    reference = np.einsum("nij,njk,nlk->nil", F, P, F) + Q
    np.testing.assert_allclose(Pp, reference, rtol=1e-12, atol=1e-9)
    # Row by row, and a broadcast F, give the stack's values to the last bit.
    for i in (0, 17, n - 1):
        xi, Pi = K.predict(x[i], P[i], F[i], Q[i])
        assert np.array_equal(xi, xp[i]) and np.array_equal(Pi, Pp[i])
    xb, Pb = K.predict(x, P, F[0], Q[0])
    stacked = np.broadcast_to(F[0], F.shape), np.broadcast_to(Q[0], Q.shape)
    xs, Ps = K.predict(x, P, *stacked)
    assert np.array_equal(xb, xs) and np.array_equal(Pb, Ps)


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_batched_steps_and_arrivals_equal_looped(model):
    rng = np.random.default_rng(11)
    n, k = 50, K.STATE_DIM[model]
    x = np.column_stack([rng.normal(0, 5, n), rng.uniform(-1, 30, n), rng.normal(0, 1, n)])[:, :k]
    L = rng.normal(size=(n, k, k))
    P = L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(k)
    dt, q = rng.uniform(0, 5, n), rng.uniform(0.1, 3, n)
    z, r = rng.normal(0, 30, n), rng.uniform(0.1, 2, n)
    targets = rng.uniform(-5, 80, (1, 7))
    xp, Pp = K.predict(x, P, *K.MOTION_MODELS[model](dt, q))
    xu, Pu, y, S = K.update(xp, Pp, z, r)
    tau, var = K.predict_arrival(xu[:, None, :], Pu[:, None], targets, q[:, None], r=0.1)
    assert tau.shape == var.shape == (n, 7)
    for i in range(n):
        xpi, Ppi = K.predict(x[i], P[i], *K.MOTION_MODELS[model](dt[i], q[i]))
        xui, Pui, yi, Si = K.update(xpi, Ppi, z[i], r[i])
        taui, vari = K.predict_arrival(xui, Pui, targets[0], q[i], r=0.1)
        np.testing.assert_allclose(xu[i], xui, rtol=1e-13)
        np.testing.assert_allclose(Pu[i], Pui, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose([y[i], S[i]], [yi, Si], rtol=1e-13)
        np.testing.assert_allclose(tau[i], taui, rtol=1e-13)
        np.testing.assert_allclose(var[i], vari, rtol=1e-13)


def test_pad_tracks_of_nothing():
    pad = K.pad_tracks(np.array([], dtype=str), np.array([]), np.array([]))
    assert pad.t.shape == (0, 0) and pad.row.size == 0


# --------------------------------------------------------------------------- smoother


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_smoothed_variance_never_exceeds_filtered(model):
    rng = np.random.default_rng(5)
    t, z = _passages(14.0, n=30)
    t = t + rng.normal(0, 0.03, t.size)
    t.sort()
    z = z + rng.normal(0, 0.5, z.size)
    q = 1.0
    x0, P0 = K.initial_state(model, 0.0, 14.0, 100.0, 25.0)
    f = K.filter_batch(t, z, x0, P0, q, K.measurement_variance(14.0))
    xs, Ps = K.rts_smooth(t, f.x, f.P, q)
    diag_f = np.diagonal(f.P, axis1=-2, axis2=-1)
    diag_s = np.diagonal(Ps, axis1=-2, axis2=-1)
    assert np.all(diag_s <= diag_f * (1 + 1e-10))
    assert np.all(diag_s[5:-5, 1] < 0.9 * diag_f[5:-5, 1])  # strictly better inside
    np.testing.assert_allclose(xs[-1], f.x[-1])
    np.testing.assert_allclose(Ps[-1], f.P[-1])
    assert np.all(np.linalg.eigvalsh(Ps).min(axis=-1) > 0)


def test_smoother_is_more_accurate_than_filter():
    rng = np.random.default_rng(9)
    n_tracks = 400
    t, x = _passages(14.0, n=30)
    t = np.broadcast_to(t, (n_tracks, t.size))
    z = x + rng.normal(0, 0.7, t.shape)
    x0, P0 = K.initial_state("cv", np.zeros(n_tracks), 14.0, 100.0, 25.0)
    f = K.filter_batch(t, z, x0, P0, 0.5, 0.49)
    xs, _ = K.rts_smooth(t, f.x, f.P, 0.5)
    err_f = np.mean((f.x[:, 3:-3, 1] - 14.0) ** 2)
    err_s = np.mean((xs[:, 3:-3, 1] - 14.0) ** 2)
    assert err_s < 0.6 * err_f


# --------------------------------------------------------------------------- Fig. 5(b)


def _fig5b():
    benchmarks = Path(__file__).resolve().parents[1] / "benchmarks"
    if str(benchmarks) not in sys.path:
        sys.path.insert(0, str(benchmarks))  # the script imports its sibling _results
    spec = importlib.util.spec_from_file_location("fig5b_kalman", benchmarks / "fig5b_kalman.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_fig5b_ordering_with_the_paper_calibrated_measurement_noise():
    # r fitted to one reported value (CA a_max² = 7.5); the ordering and CA (0.5 a_max)² ≈ 4.5
    # are then predictions.
    fig5b = _fig5b()
    r = fig5b.calibrated_measurement_variance()
    curves = {name: fig5b.velocity_variance(name, r_m2=r) for name in fig5b.FILTERS}
    values = {name: curve[-1] for name, curve in curves.items()}
    assert values["ca_full"] == pytest.approx(7.5, rel=1e-6)
    assert values["cv_half"] < values["ca_half"] < values["ca_full"]
    assert values["ca_half"] == pytest.approx(fig5b.PAPER["ca_half"], rel=0.15)
    for curve in curves.values():  # converged, not still falling
        assert abs(curve[-1] - curve[-5]) <= 1e-3 * curve[-1]


def test_fig5b_ordering_at_our_sensor_noise_depends_on_speed_as_reported():
    # The benchmark reports that with our default r the CV < CA (0.5 a_max)² ordering holds
    # only above ~49 km/h; keep that claim true on both sides.
    fig5b = _fig5b()
    fast = fig5b.converged(speed_mps=80 / 3.6)
    slow = fig5b.converged(speed_mps=30 / 3.6)
    assert fig5b.ordering_holds(fast)
    assert slow["cv_half"] > slow["ca_half"] and slow["ca_half"] < slow["ca_full"]
    assert 30 < fig5b.crossover_speed_kmh() < 80
