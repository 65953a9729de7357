"""Pure dynamics of the quarter car with lumped LuGre tyre (SPEC section 1).

Every function is a pure, numpy-broadcastable function of states, inputs and parameters, so the
plant (scalars) and the observer (a whole set of sigma points at once) share one implementation.
The integrator is separate from the derivatives: ``z`` is stiff, so it gets an exact exponential
step for frozen ``v_r`` and ``omega`` instead of forward Euler (which is unstable for
``k*dt > 2``; ``k*dt`` reaches ~17 at 1 ms for a locked wheel on ice).
"""

from __future__ import annotations

import math
from typing import NamedTuple, TypeVar

import numpy as np

from .params import ActuatorParams, VehicleParams

F = TypeVar("F", float, np.ndarray)


class PlantState(NamedTuple):
    """True plant state: wheel speed [rad/s], vehicle speed [m/s], LuGre bristle state [m]."""

    omega: float
    v_x: float
    z: float


class Road(NamedTuple):
    """Road seen by the tyre: theta (1 dry asphalt, 4 ice) and inclination [rad], > 0 uphill."""

    theta: float
    alpha_rad: float = 0.0


def stribeck(v_r: F, vp: VehicleParams) -> F:
    """Normalised static friction phi(v_r), eq. 2."""
    return vp.mu_c + (vp.mu_s - vp.mu_c) / (1.0 + (v_r / vp.v_s_mps) ** 2)


def z_decay_rate(v_r: F, omega: F, theta: F, sigma0: F, vp: VehicleParams) -> F:
    """k in z' = v_r - k*z: the stiffness of the LuGre state [1/s]."""
    return sigma0 * theta * np.abs(v_r) / stribeck(v_r, vp) + vp.kappa_per_m * vp.r_m * omega


def z_rate(z: F, v_r: F, omega: F, theta: F, sigma0: F, vp: VehicleParams) -> F:
    """z' of eq. 1 (used by the stiff reference solver in the tests and by the observer)."""
    return v_r - z_decay_rate(v_r, omega, theta, sigma0, vp) * z


_SERIES_BELOW = 1e-4  # k*h below which the series of g1, g2 is used (cancellation above)


def z_exact_step(
    z: F, v_r: F, omega: F, theta: F, sigma0: F, vp: VehicleParams, h: float
) -> tuple[F, F]:
    """Exact solution of the linear z ODE over h for frozen v_r and omega.

    Returns (z at the end, mean of z over the step); the mean feeds the friction force of the
    wheel and vehicle equations over the same sub-step. With u = k*h,
    z(h) = z*(1 - u*g1) + v_r*h*g1 and mean(z) = z*g1 + v_r*h*g2, where
    g1 = (1 - e^-u)/u and g2 = (u - 1 + e^-u)/u^2; both have series for small u.
    """
    u = z_decay_rate(v_r, omega, theta, sigma0, vp) * h
    us = np.maximum(u, _SERIES_BELOW)
    em = np.expm1(-us)
    small = u < _SERIES_BELOW
    g1 = np.where(small, 1.0 - u * (0.5 - u / 6.0), -em / us)
    g2 = np.where(small, 0.5 - u * (1.0 / 6.0 - u / 24.0), (us + em) / (us * us))
    z_end = z * (1.0 - u * g1) + v_r * h * g1
    z_mean = z * g1 + v_r * h * g2
    if not isinstance(u, np.ndarray):  # scalars in, scalars out
        return float(z_end), float(z_mean)
    return z_end, z_mean


def friction_coefficient(z: F, sigma0: F) -> F:
    """mu = -sigma0*z (eq. 3); positive while braking."""
    return -sigma0 * z


def wheel_accel(mu: F, M_b: F, alpha_rad: float, vp: VehicleParams) -> F:
    """omega' of eq. 5 [rad/s^2]."""
    return (vp.r_m * vp.m_kg * vp.g_mps2 * np.cos(alpha_rad) * mu - M_b) / vp.J_kgm2


def vehicle_accel(mu: F, v_x: F, alpha_rad: float, vp: VehicleParams) -> F:
    """v_x' of eq. 6 [m/s^2]: the kinematic acceleration."""
    g = vp.g_mps2
    return -g * np.cos(alpha_rad) * mu - g * np.sin(alpha_rad) - vp.C_w_per_m * v_x**2


def slip(omega: F, v_x: F, vp: VehicleParams, v_min: float = 0.1) -> F:
    """Wheel slip lambda = -v_r/v_x (0 rolling, 1 locked); v_x floored to stay finite."""
    v = np.maximum(v_x, v_min)
    return -(vp.r_m * omega - v_x) / v


def steady_state_mu(lam: F, v_x: F, theta: F, sigma0: F, vp: VehicleParams) -> F:
    """Friction coefficient at z' = 0 for a given slip and speed (Fig. 1 of the paper)."""
    v_r = -lam * v_x
    omega = (v_x + v_r) / vp.r_m
    k = z_decay_rate(v_r, omega, theta, sigma0, vp)
    return -sigma0 * v_r / k


def plant_substep(
    s: PlantState, M_b: float, road: Road, sigma0: float, vp: VehicleParams, h: float
) -> PlantState:
    """Advance the plant by one sub-step h [s] with brake torque M_b [Nm] held.

    Same math as ``z_exact_step``/``wheel_accel``/``vehicle_accel`` but written with ``math``
    on floats: numpy's per-call overhead made the vectorised path 40x slower for one wheel.
    A test keeps the two paths equal.
    """
    r = vp.r_m
    omega, v_x, z = s
    v_r = r * omega - v_x
    k = (
        sigma0
        * road.theta
        * abs(v_r)
        / (vp.mu_c + (vp.mu_s - vp.mu_c) / (1.0 + (v_r / vp.v_s_mps) ** 2))
        + vp.kappa_per_m * r * omega
    )
    kh = k * h
    if kh < 1e-6:
        p1 = h * (1.0 - 0.5 * kh)
        mean_v = 0.5 * h * (1.0 - kh / 3.0)
    else:
        p1 = -math.expm1(-kh) / k
        mean_v = (h - p1) / (k * h)
    z_end = z * (1.0 - k * p1) + v_r * p1
    mu = -sigma0 * (z * p1 / h + v_r * mean_v)
    g = vp.g_mps2
    cos_a = math.cos(road.alpha_rad)
    omega += h * (r * vp.m_kg * g * cos_a * mu - M_b) / vp.J_kgm2
    v_x += h * (-g * cos_a * mu - g * math.sin(road.alpha_rad) - vp.C_w_per_m * v_x * v_x)
    # brake torque is a friction torque: it can stop the wheel but never spin it backwards
    return PlantState(max(omega, 0.0), max(v_x, 0.0), z_end)


def plant_step(
    s: PlantState,
    M_b: float,
    road: Road,
    sigma0: float,
    vp: VehicleParams,
    dt: float,
    n_sub: int,
) -> PlantState:
    """Advance by one bus cycle dt with n_sub exact-z sub-steps (about 0.1 ms each)."""
    h = dt / n_sub
    for _ in range(n_sub):
        s = plant_substep(s, M_b, road, sigma0, vp, h)
    return s


def measured_accel(
    s: PlantState, road: Road, sigma0: float, vp: VehicleParams, specific_force: bool = False
) -> float:
    """Longitudinal acceleration as the sensor sees it.

    The paper measures the kinematic v_x'. A real accelerometer measures specific force, which
    also contains g*sin(alpha); ``specific_force=True`` models that.
    """
    mu = friction_coefficient(s.z, sigma0)
    a = float(vehicle_accel(mu, s.v_x, road.alpha_rad, vp))
    if specific_force:
        a += vp.g_mps2 * float(np.sin(road.alpha_rad))
    return a


def actuator_step(M_applied: float, M_request: float, ap: ActuatorParams, h: float) -> float:
    """Applied torque after h [s]: magnitude limit, then rate limit (eqs. 7-8)."""
    target = min(max(M_request, 0.0), ap.M_b_max_Nm)
    delta = min(max(target - M_applied, -ap.dM_dec_Nmps * h), ap.dM_inc_Nmps * h)
    return M_applied + delta


def driver_demand(t_s: float, ap: ActuatorParams) -> float:
    """Panic braking: the driver's torque demand ramps at the actuator rate to its maximum."""
    return min(max(t_s, 0.0) * ap.dM_inc_Nmps, ap.M_b_max_Nm)
