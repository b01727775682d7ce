"""Kalman filters along the road: constant-velocity (CV) and constant-acceleration (CA) models.

Plain NumPy arrays in filterpy's style. A state is ``x = [position m, speed m/s]`` (CV) or
``x = [position m, speed m/s, acceleration m/s²]`` (CA); the model is the state's length, 2
or 3. The only measurement is a position: the sensor's ``x_m`` at the detection time, with
variance ``r`` (m²).

Every function is batched: ``x`` has shape ``(..., k)``, ``P`` shape ``(..., k, k)`` and
every per-track quantity (``dt``, ``q``, ``z``, ``r``) shape ``(...)``, broadcast against
each other, so thousands of independent tracks are predicted and updated in one call; a
single track is the case ``x.shape == (k,)``. Nothing loops over tracks in Python;
:func:`filter_batch` and :func:`rts_smooth` loop over the time steps only.

Process noise
-------------
The continuous white-noise models of Bar-Shalom, Li & Kirubarajan (*Estimation with
Applications to Tracking and Navigation*, 2001, §6.2): white acceleration for CV (CWNA) and
white jerk for CA (the Wiener-process acceleration model, CWPA), each of power spectral
density ``q`` — m²/s³ for CV, m²/s⁵ for CA. They are the exact discretisation of a
continuous-time motion, so ``Q`` depends only on the elapsed time and composes:
predicting over ``dt1 + dt2`` in one step or in two gives the same covariance. Detections
arrive at irregular times (two lane lines a few ms apart, missed sensors, a queue that
holds a vehicle for minutes), which rules out the piecewise-constant *discrete* models
(DWNA/DWPA, filterpy's ``Q_discrete_white_noise``): their covariance depends on how the
time axis happens to be cut into steps. The paper's ``Q_a`` (m²/s⁴, the per-step variance
of those discrete models) converts with :func:`white_noise_intensity`.
"""

from __future__ import annotations

from functools import cache
from math import factorial
from typing import NamedTuple

import numpy as np

A_MAX_MPS2 = 100 / 3.6 / 10
"""The paper's ``a_max``: an ordinary car's 0–100 km/h in about 10 s, 2.78 m/s²."""

SIGMA_T_S = 0.025
"""Default timing noise of one detection, seconds: a per-sensor NTP offset of 1–20 ms ⊕ the
magnetometer's 66 ms sampling period quantising the trigger instant (66/√12 ≈ 19 ms rms).
The same value as the link model's ``sigma_time_s`` (``flowtrack.costs``)."""

SIGMA_X_M = 0.5
"""Default spread of where along the road a detection fires, metres (a GUESS): the trigger
point moves with the vehicle's shape, its lateral distance and its field strength, plus the
sensor's surveyed position. Its mean offset (~0.5 m ahead of the front bumper) is a bias to
subtract from the sensor position, not noise."""

V_MIN_MPS = 0.5
"""Speed floor for arrival predictions, m/s (see :func:`predict_arrival`)."""

STATE_DIM = {"cv": 2, "ca": 3}
"""State length of each motion model."""


# --------------------------------------------------------------------------- motion models


@cache
def _kinematic_terms(k: int) -> tuple[np.ndarray, ...]:
    """Exponents and coefficients of :func:`_kinematic` for ``k`` integrators."""
    i, j = np.indices((k, k))
    lag = j - i
    fact = np.array([factorial(n) for n in range(2 * k)], dtype=float)
    f_coef = np.where(lag >= 0, 1.0 / fact[np.abs(lag)], 0.0)
    # Q_ij = q h^e / (e (k-1-i)! (k-1-j)!), e = 2k-1-i-j: the integral of F(s) G G' F(s)'.
    e = 2 * k - 1 - i - j
    q_coef = 1.0 / (e * fact[k - 1 - i] * fact[k - 1 - j])
    return np.maximum(lag, 0), f_coef, e, q_coef


def _kinematic(k: int, dt, q) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of a chain of ``k`` integrators driven by white noise of intensity ``q``."""
    f_pow, f_coef, e, q_coef = _kinematic_terms(k)
    dt = np.asarray(dt, dtype=float)
    # Every power of dt up to 2k - 1 at once: F and Q are entries of this table.
    powers = dt[..., None] ** np.arange(2 * k)
    F = powers[..., f_pow] * f_coef
    Q = (np.asarray(q, dtype=float)[..., None, None] * q_coef) * np.abs(powers[..., e])
    return F, Q


def cv_model(dt, q) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity transition and continuous white-acceleration process noise.

    Parameters
    ----------
    dt : float or array of shape (...)
        Time step, seconds.
    q : float or array of shape (...)
        Power spectral density of the white acceleration, m²/s³.

    Returns
    -------
    F : ndarray of shape (..., 2, 2)
        ``[[1, dt], [0, 1]]``.
    Q : ndarray of shape (..., 2, 2)
        ``q * [[h³/3, h²/2], [h²/2, h]]`` with ``h = |dt|``, m² · (m/s)².

    Notes
    -----
    A negative ``dt`` predicts backwards (retrodiction) with the noise of ``|dt|``: an
    approximation meant for the few milliseconds by which co-located sensors disorder.
    """
    return _kinematic(2, dt, q)


def ca_model(dt, q) -> tuple[np.ndarray, np.ndarray]:
    """Constant-acceleration transition and continuous white-jerk process noise.

    Parameters
    ----------
    dt : float or array of shape (...)
        Time step, seconds.
    q : float or array of shape (...)
        Power spectral density of the white jerk, m²/s⁵.

    Returns
    -------
    F : ndarray of shape (..., 3, 3)
        ``[[1, dt, dt²/2], [0, 1, dt], [0, 0, 1]]``.
    Q : ndarray of shape (..., 3, 3)
        ``q * [[h⁵/20, h⁴/8, h³/6], [h⁴/8, h³/3, h²/2], [h³/6, h²/2, h]]``, ``h = |dt|``.

    Notes
    -----
    As in :func:`cv_model`, a negative ``dt`` uses the noise of ``|dt|``. Over long gaps the
    entries span many orders of magnitude (``h⁵/20`` is 1.2e11 s⁵ at 5 min against ``h``):
    the covariance stays symmetric positive semi-definite but loses relative precision.
    """
    return _kinematic(3, dt, q)


MOTION_MODELS = {"cv": cv_model, "ca": ca_model}
"""Model functions by name; each takes ``(dt, q)`` and returns ``(F, Q)``."""


def _model_of(k: int):
    for name, dim in STATE_DIM.items():
        if dim == k:
            return MOTION_MODELS[name]
    raise ValueError(f"a state has 2 (CV) or 3 (CA) entries, not {k}")


def white_noise_intensity(q_a, period_s, model: str):
    """Continuous intensity ``q`` equivalent to a discrete per-step noise variance ``Q_a``.

    Bar-Shalom's rule of thumb, which the paper follows (``√Q_a`` between ``0.5 a_max`` and
    ``a_max``), is stated for the discrete models sampled every ``period_s``. Matching the
    spread that the noise puts on the driven state over one period gives: CV (acceleration
    of variance ``Q_a`` held over the period, so ``Var Δv = Q_a T²``): ``q = Q_a T``;
    CA (acceleration increment of variance ``Q_a`` per period): ``q = Q_a / T``.

    Parameters
    ----------
    q_a : float or array
        Per-step variance, m²/s⁴.
    period_s : float or array
        Nominal time between measurements ``T``, seconds (sensor spacing / speed).
    model : {"cv", "ca"}

    Returns
    -------
    float or ndarray
        ``q`` in m²/s³ (CV) or m²/s⁵ (CA).
    """
    if model not in STATE_DIM:
        raise ValueError(f"model must be one of {sorted(STATE_DIM)}, not {model!r}")
    q_a = np.asarray(q_a, dtype=float)
    period = np.asarray(period_s, dtype=float)
    return q_a * period if model == "cv" else q_a / period


def measurement_variance(speed_mps, sigma_t_s=SIGMA_T_S, sigma_x_m=SIGMA_X_M):
    """Variance of a detection read as "the vehicle is at the sensor now", m².

    ``r = (σ_t · v)² + σ_x²``: the timing noise moves the apparent position by speed × time
    error; the trigger-point and placement spread adds directly.

    Parameters
    ----------
    speed_mps : float or array
        Vehicle speed, m/s (its magnitude is used).
    sigma_t_s : float
        Timing noise of one detection, seconds (default :data:`SIGMA_T_S`).
    sigma_x_m : float
        Spread of the trigger position, metres (default :data:`SIGMA_X_M`).

    Returns
    -------
    float or ndarray
        Measurement variance, m². 0.37 m² at 50 km/h with the defaults.
    """
    v = np.abs(np.asarray(speed_mps, dtype=float))
    return (sigma_t_s * v) ** 2 + sigma_x_m**2


def initial_state(
    model: str,
    position_m,
    speed_mps,
    var_position_m2,
    var_speed_m2s2,
    var_accel_m2s4=A_MAX_MPS2**2,
) -> tuple[np.ndarray, np.ndarray]:
    """State and diagonal covariance of newly started tracks.

    Parameters
    ----------
    model : {"cv", "ca"}
    position_m, speed_mps : float or array of shape (...)
        Initial position (metres) and speed (m/s); the CA acceleration starts at 0.
    var_position_m2, var_speed_m2s2 : float or array of shape (...)
        Their variances, m² and (m/s)².
    var_accel_m2s4 : float or array of shape (...)
        Variance of the initial acceleration (CA only), m²/s⁴; default ``a_max²``.

    Returns
    -------
    x : ndarray of shape (..., k)
    P : ndarray of shape (..., k, k)
    """
    if model not in STATE_DIM:
        raise ValueError(f"model must be one of {sorted(STATE_DIM)}, not {model!r}")
    k = STATE_DIM[model]
    columns = [position_m, speed_mps, 0.0][:k] + [var_position_m2, var_speed_m2s2, var_accel_m2s4][
        :k
    ]
    columns = np.broadcast_arrays(*[np.asarray(c, dtype=float) for c in columns])
    x = np.stack(columns[:k], axis=-1)
    diag = np.stack(columns[k:], axis=-1)
    return x, diag[..., None, :] * np.eye(k)


# --------------------------------------------------------------------------- filter steps


def predict(x, P, F, Q) -> tuple[np.ndarray, np.ndarray]:
    """Kalman prediction ``x ← F x``, ``P ← F P Fᵀ + Q``.

    Parameters
    ----------
    x : ndarray of shape (..., k)
    P : ndarray of shape (..., k, k)
    F, Q : ndarray of shape (..., k, k)
        From :func:`cv_model` / :func:`ca_model`.

    Returns
    -------
    x, P : the predicted state and covariance (broadcast shapes).
    """
    x = np.asarray(x, dtype=float)
    F = np.asarray(F, dtype=float)
    x = _product(F, x[..., None])[..., 0]
    P = _product(_product(F, np.asarray(P, dtype=float)), np.swapaxes(F, -1, -2)) + Q
    return x, 0.5 * (P + np.swapaxes(P, -1, -2))


def _product(A, B) -> np.ndarray:
    """``A @ B`` over stacks of small matrices, summed over the inner index term by term.

    The filter steps every track at once, and numpy's ``matmul`` is slow per matrix over a
    stack of 2×2 matrices: ``benchmarks/kalman_throughput.py`` times a CV prediction of
    5,000 tracks at 0.61 ms against 1.31 ms with ``matmul`` (``kalman_throughput.json``
    against ``kalman_throughput_5da680a.json``, run back to back). On a few matrices
    ``matmul`` is quicker: a filter step of 10 tracks took 99 µs against 49 µs there. The
    terms are added in index order, so a row's result does not depend on the stack it is
    in."""
    if A.shape[-1] != B.shape[-2]:
        raise ValueError(f"inner dimensions differ: {A.shape} and {B.shape}")
    out = A[..., :, :1] * B[..., None, 0, :]
    for i in range(1, A.shape[-1]):
        out = out + A[..., :, i : i + 1] * B[..., None, i, :]
    return out


def update(x, P, z, r) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Kalman update with a position measurement ``z`` of variance ``r``.

    Parameters
    ----------
    x : ndarray of shape (..., k)
        Predicted state at the measurement time.
    P : ndarray of shape (..., k, k)
        Its covariance.
    z : float or array of shape (...)
        Measured position, metres (the sensor's ``x_m``). NaN means "no measurement": that
        row is returned unchanged.
    r : float or array of shape (...)
        Measurement variance, m² (see :func:`measurement_variance`); must be > 0.

    Returns
    -------
    x, P : ndarray
        The updated state and covariance.
    y : ndarray of shape (...)
        Innovation ``z − x[..., 0]``, metres (NaN where ``z`` is NaN).
    S : ndarray of shape (...)
        Innovation variance ``P[..., 0, 0] + r``, m²; see :func:`log_likelihood`.

    Notes
    -----
    The covariance is updated in Joseph form, ``(I − K H) P (I − K H)ᵀ + K r Kᵀ``, which
    stays symmetric positive semi-definite under rounding even when ``r`` is tiny against
    ``P`` (a stopped vehicle's prediction after minutes).
    """
    x = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    z = np.asarray(z, dtype=float)
    r = np.asarray(r, dtype=float)
    y = z - x[..., 0]
    S = P[..., 0, 0] + r
    seen = np.isfinite(y)
    K = np.where(seen[..., None], P[..., :, 0] / S[..., None], 0.0)
    x = x + K * np.where(seen, y, 0.0)[..., None]
    # Joseph form with A = I − K e₀ᵀ multiplied out by its sparsity. Its first column a
    # holds 1 − K₀ = r / S, taken as that quotient: after a long gap K₀ → 1 and 1 − K₀
    # would cancel.
    a = -K
    a[..., 0] = np.where(seen, r / S, 1.0)
    AP = P - K[..., :, None] * P[..., None, 0, :]
    AP[..., 0, :] = a[..., None, 0] * P[..., 0, :]
    P = AP[..., :, :1] * a[..., None, :] + r[..., None, None] * K[..., :, None] * K[..., None, :]
    P[..., :, 1:] += AP[..., :, 1:]
    return x, 0.5 * (P + np.swapaxes(P, -1, -2)), y, S


def log_likelihood(y, S):
    """Gaussian log-density of innovations ``y`` (m) with variances ``S`` (m²), per row."""
    y = np.asarray(y, dtype=float)
    S = np.asarray(S, dtype=float)
    return -0.5 * (np.log(2 * np.pi * S) + y * y / S)


# --------------------------------------------------------------------------- arrival time


def predict_arrival(x, P, x_target, q, *, r=0.0, clock_var=0.0, v_min=V_MIN_MPS):
    """Predicted travel time to a position along the road and its variance.

    CV: ``τ = d / v``; CA: ``τ = (√(v² + 2ad) − v) / a``, computed as ``2d / (v + v₁)``
    with ``v₁ = √(v² + 2ad)`` the speed on arrival, which has no cancellation as ``a → 0``
    (where it becomes ``d / v``). ``d`` is the distance from the state's position.

    The variance is the delta method on the first-passage time: with ``h = ∂τ/∂x`` it is
    ``h P hᵀ``, which for these kinematics equals the position variance predicted to the
    arrival time divided by ``v₁²``; the process noise over the trip, the target
    measurement's own position noise ``r`` and the clock noise ``Δt`` are added:
    ``Var τ = (hPhᵀ + Q₀₀(τ) + r) / v₁² + clock_var``.

    Parameters
    ----------
    x : ndarray of shape (..., k)
        States, at their own time.
    P : ndarray of shape (..., k, k)
        Their covariances.
    x_target : float or array broadcastable with ``x[..., 0]``
        Target positions, metres. ``x[:, None, :]`` against targets of shape ``(1, m)``
        gives all track × target pairs.
    q : float or array of shape (...)
        Process-noise intensity of the model (m²/s³ CV, m²/s⁵ CA).
    r : float or array, optional
        Position variance of the target detection, m² (its trigger/placement spread
        ``σ_x²``; the timing part belongs in ``clock_var``).
    clock_var : float or array, optional
        Variance of the target detection's timing error ``Δt``, s² (e.g. ``SIGMA_T_S**2``).
        Leave 0 when the caller adds timing noise itself (``flowtrack.costs.time_loglik``
        adds ``2 σ_t²``); the source's timing noise is already in ``P`` through ``r``.
    v_min : float, optional
        Speed floor, m/s (default :data:`V_MIN_MPS`).

    Returns
    -------
    tau : ndarray
        Travel time from the state's time to the target, seconds (negative for a target
        behind the state's position).
    var : ndarray
        Its variance, s².

    Notes
    -----
    Stop-and-go: the speed estimate of a waiting vehicle goes to zero or even negative,
    where ``d / v`` has no meaning. The speed is floored at ``v_min`` and, for CA, a
    deceleration that would bring the vehicle below ``v_min`` before the target
    (``v² + 2ad < v_min²``, including "it never arrives") is taken to end at ``v_min`` on
    arrival. ``τ`` is then at most ``d / v_min`` (30 s for 15 m at the default), and its
    variance grows with ``τ`` through ``τ² P_vv`` and the process noise ``∝ τ³`` (CV) or
    ``τ⁵`` (CA) and is divided by ``v_min²``: finite, large, and honest about not knowing
    when a queue moves on (``h`` keeps the unfloored sensitivities, which overstates the
    variance there: the safe side). The Gaussian is a poor shape for such heavy-tailed waits; the
    link model should cap their weight. For ``d < 0`` (a co-located sensor slightly
    behind) the same formulas give a small negative ``τ`` with noise of ``|τ|``.
    """
    x = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    k = x.shape[-1]
    model = _model_of(k)
    d = np.asarray(x_target, dtype=float) - x[..., 0]
    v0 = np.maximum(x[..., 1], v_min)
    if k == 3:
        v1 = np.sqrt(np.maximum(v0 * v0 + 2 * x[..., 2] * d, v_min * v_min))
    else:
        v1 = np.broadcast_to(v0, d.shape)
    tau = 2 * d / (v0 + v1)
    h = np.stack([np.ones_like(tau), tau, 0.5 * tau * tau][:k], axis=-1)
    spread = np.einsum("...i,...ij,...j->...", h, P, h)
    _, Q = model(np.abs(tau), q)
    var = (spread + Q[..., 0, 0] + r) / (v1 * v1) + clock_var
    return tau, var


# --------------------------------------------------------------------------- batches


class Filtered(NamedTuple):
    """Output of :func:`filter_batch`; time is the axis before the state axes."""

    x: np.ndarray
    """Filtered states, shape (..., m, k)."""
    P: np.ndarray
    """Their covariances, shape (..., m, k, k)."""
    y: np.ndarray
    """Innovations, metres, shape (..., m) (NaN where there was no measurement)."""
    S: np.ndarray
    """Innovation variances, m², shape (..., m)."""


def _steps(t) -> np.ndarray:
    """Time steps along the last axis; raise on a non-finite time or a step backwards."""
    if not np.isfinite(t).all():
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(t))[0])
        raise ValueError(f"time at index {where} is not finite")
    dt = np.diff(t, axis=-1)
    bad = np.argwhere(dt < 0)
    if bad.size:
        before = tuple(int(i) for i in bad[0])
        after = (*before[:-1], before[-1] + 1)
        raise ValueError(
            f"times decrease along the last axis: t[{after}] = {t[after]:g} s "
            f"after t[{before}] = {t[before]:g} s"
        )
    return dt


def filter_batch(t, z, x0, P0, q, r) -> Filtered:
    """Run the filter over the detections of one track or of many tracks at once.

    Parameters
    ----------
    t : array of shape (..., m)
        Detection times, seconds, non-decreasing along the last axis.
    z : array broadcastable to ``t``
        Measured positions, metres (sensor ``x_m``); NaN skips the update, which is how
        ragged tracks are padded (see :func:`pad_tracks`).
    x0 : ndarray of shape (..., k)
        Prior state at ``t[..., 0]``, before the first measurement (see
        :func:`initial_state`). ``k`` selects the model: 2 CV, 3 CA.
    P0 : ndarray of shape (..., k, k)
        Its covariance.
    q : float or array of shape (...)
        Process-noise intensity (m²/s³ CV, m²/s⁵ CA).
    r : float or array broadcastable to ``t``
        Measurement variances, m².

    Returns
    -------
    Filtered
        States, covariances, innovations and their variances at every detection.

    Raises
    ------
    ValueError
        If a time is not finite or the times decrease along a track.

    Notes
    -----
    Stop-and-go: after a wait of minutes the prediction has run kilometres ahead with a huge
    covariance, and the first detection after the wait pulls it back along the position–speed
    correlation, which can leave a near-zero or even negative speed; the next detection
    restores it. :func:`predict_arrival` floors such speeds;
    a tracker that knows a vehicle waited (a gap ≫ spacing / speed) may prefer to restart the
    speed from a local prior. Zero steps (co-located sensors) are exact: no process noise,
    two measurements at one instant.
    """
    t = np.asarray(t, dtype=float)
    z = np.broadcast_to(np.asarray(z, dtype=float), t.shape)
    r = np.broadcast_to(np.asarray(r, dtype=float), t.shape)
    model = _model_of(np.shape(x0)[-1])
    dt = np.concatenate([np.zeros((*t.shape[:-1], 1)), _steps(t)], axis=-1)
    k = np.shape(x0)[-1]
    batch = np.broadcast_shapes(t.shape[:-1], np.shape(x0)[:-1], np.shape(P0)[:-2])
    m = t.shape[-1]
    xs = np.empty((*batch, m, k))
    Ps = np.empty((*batch, m, k, k))
    ys = np.empty((*batch, m))
    Ss = np.empty((*batch, m))
    x, P = np.asarray(x0, dtype=float), np.asarray(P0, dtype=float)
    F, Q = _transitions(model, dt, q)
    for i in range(m):
        x, P = predict(x, P, F[..., i, :, :], Q[..., i, :, :])
        x, P, ys[..., i], Ss[..., i] = update(x, P, z[..., i], r[..., i])
        xs[..., i, :], Ps[..., i, :, :] = x, P
    return Filtered(xs, Ps, ys, Ss)


def _transitions(model, dt, q) -> tuple[np.ndarray, np.ndarray]:
    """``F`` and ``Q`` of every step ``dt`` (s, shape (..., m)) at once, shapes
    (..., m, k, k), for process-noise intensity ``q`` (m²/s³ CV, m²/s⁵ CA; a float or one per
    batch row, shape (...)): one vectorised call instead of one per step of the filter's
    loop."""
    return model(dt, np.asarray(q, dtype=float)[..., None])


def rts_smooth(t, xs, Ps, q) -> tuple[np.ndarray, np.ndarray]:
    """Rauch–Tung–Striebel smoother over filtered states, for offline use.

    Parameters
    ----------
    t : array of shape (..., m)
        The times given to :func:`filter_batch`, seconds.
    xs : ndarray of shape (..., m, k)
        Filtered states (``Filtered.x``).
    Ps : ndarray of shape (..., m, k, k)
        Filtered covariances (``Filtered.P``).
    q : float or array of shape (...)
        The process-noise intensity the filter used.

    Returns
    -------
    xs, Ps : ndarray
        Smoothed states and covariances, same shapes. The last step equals the filtered one.

    Notes
    -----
    The gain ``C = P Fᵀ P⁻¹_pred`` is computed by a linear solve. After a long gap the
    predicted covariance is ill-conditioned (see :func:`ca_model`); the smoothed values
    then carry fewer significant digits, but zero steps (co-located sensors, padding) are
    exact: there ``C = I`` and the earlier state equals the later smoothed one.
    """
    t = np.asarray(t, dtype=float)
    xs = np.array(xs, dtype=float)
    Ps = np.array(Ps, dtype=float)
    model = _model_of(xs.shape[-1])
    F_all, Q_all = _transitions(model, _steps(t), q)
    for i in range(t.shape[-1] - 2, -1, -1):
        F = F_all[..., i, :, :]
        x, P = xs[..., i, :], Ps[..., i, :, :]
        x_pred, P_pred = predict(x, P, F, Q_all[..., i, :, :])
        C = np.swapaxes(np.linalg.solve(P_pred, F @ P), -1, -2)
        xs[..., i, :] = x + (C @ (xs[..., i + 1, :] - x_pred)[..., None])[..., 0]
        P = P + C @ (Ps[..., i + 1, :, :] - P_pred) @ np.swapaxes(C, -1, -2)
        Ps[..., i, :, :] = 0.5 * (P + np.swapaxes(P, -1, -2))
    return xs, Ps


class Padded(NamedTuple):
    """Ragged tracks laid out as a rectangle for :func:`filter_batch` (see :func:`pad_tracks`)."""

    track: np.ndarray
    """Track ids, one per row, shape (n,)."""
    t: np.ndarray
    """Times, seconds, shape (n, m); past a track's end its last time repeats."""
    z: np.ndarray
    """Positions, metres, shape (n, m); NaN past a track's end."""
    row: np.ndarray
    """Row of each input detection, shape (N,)."""
    col: np.ndarray
    """Column of each input detection, shape (N,); ``out[row, col]`` is in input order."""


def pad_tracks(track, t, z) -> Padded:
    """Lay out detections of many tracks as one time-sorted row per track.

    Parameters
    ----------
    track : array of shape (N,)
        Track id of each detection (any sortable dtype).
    t : array of shape (N,)
        Detection times, seconds.
    z : array of shape (N,)
        Positions, metres.

    Returns
    -------
    Padded
        Arrays ready for :func:`filter_batch` and :func:`rts_smooth`, and the indices
        that map their results back to the input order.
    """
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    ids, inverse = np.unique(np.asarray(track), return_inverse=True)
    order = np.lexsort((t, inverse))
    counts = np.bincount(inverse, minlength=ids.size)
    width = int(counts.max()) if counts.size else 0
    rows = inverse[order]
    cols = np.arange(order.size) - (np.cumsum(counts) - counts)[rows]
    t_pad = np.empty((ids.size, width))
    if order.size:
        t_pad[:] = t[order][np.cumsum(counts) - 1][:, None]
    t_pad[rows, cols] = t[order]
    z_pad = np.full((ids.size, width), np.nan)
    z_pad[rows, cols] = z[order]
    row = np.empty(order.size, dtype=np.intp)
    col = np.empty(order.size, dtype=np.intp)
    row[order], col[order] = rows, cols
    return Padded(ids, t_pad, z_pad, row, col)
