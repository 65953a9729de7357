"""Wheel-slip control (SPEC section 4): reference slip map, PI with anti-windup, activation.

Pure logic on Python floats, no numpy: it runs once per 1 ms cycle, where a numpy call on a
scalar costs more than the whole controller. The ECU runner feeds it the observer's estimates
and its clock.
"""

from __future__ import annotations

from bisect import bisect_right
from functools import lru_cache
from typing import NamedTuple

from abs_bench.model import driver_demand, slip, steady_state_mu
from abs_bench.params import ActuatorParams, ControllerParams, VehicleParams

#: Where the computed map is taken (SPEC 4): the steady-state mu(lambda) curve at 15 m/s, with
#: Table I's tyre stiffness (the ECU's nominal model; its sigma0 estimate starts elsewhere on
#: purpose), over the observer's theta box.
# the defaults live in ControllerParams; these names serve callers that have no params object
SLIP_MAP_SPEED_MPS = ControllerParams.slip_map_speed_mps
SLIP_MAP_SIGMA0_PER_M = ControllerParams.slip_map_sigma0_per_m
SLIP_MAP_THETA_RANGE = (0.5, 5.0)
SLIP_MAP_THETA_STEP = 0.005


class SlipMap(NamedTuple):
    """lambda_d(theta) on a fine theta grid, computed once from the model (:func:`slip_map`)."""

    theta: tuple[float, ...]
    lam: tuple[float, ...]


@lru_cache(maxsize=8)
def slip_map(
    vp: VehicleParams,
    v_x: float = SLIP_MAP_SPEED_MPS,
    sigma0: float = SLIP_MAP_SIGMA0_PER_M,
    theta_range: tuple[float, float] = SLIP_MAP_THETA_RANGE,
    theta_step: float = SLIP_MAP_THETA_STEP,
) -> SlipMap:
    """The slip at the peak of the steady-state mu(lambda) curve, per theta, from the model.

    SPEC 4's five points are this curve rounded to 3 decimals; interpolating linearly between
    them overshoots the true peak by up to 0.008 (theta 0.9). Here each grid theta gets its own
    peak: the best of a 1e-3 lambda grid, refined by the parabola through it and its two
    neighbours (the curve is smooth there, so the refinement is good to ~1e-6). Cached: every
    ECU with the same vehicle parameters shares one map, built in well under a second.
    """
    import numpy as np  # start-up only: the hot path below is plain floats

    lo, hi = theta_range
    n = round((hi - lo) / theta_step) + 1
    thetas = np.linspace(lo, hi, n)
    h = 1e-3
    lam = np.arange(1, 901) * h  # 0.001 .. 0.9
    full = np.ones((n, lam.size))  # one array type for steady_state_mu's F
    mu = steady_state_mu(lam * full, v_x * full, thetas[:, None] * full, sigma0 * full, vp)
    i = np.clip(np.argmax(mu, axis=1), 1, lam.size - 2)
    rows = np.arange(n)
    m0, m1, m2 = mu[rows, i - 1], mu[rows, i], mu[rows, i + 1]
    den = m0 - 2.0 * m1 + m2
    shift = np.where(den < 0.0, 0.5 * (m0 - m2) / np.where(den < 0.0, den, -1.0), 0.0)
    peak = lam[i] + np.clip(shift, -0.5, 0.5) * h
    return SlipMap(tuple(thetas.tolist()), tuple(peak.tolist()))


def reference_slip(theta_hat: float, m: SlipMap) -> float:
    """lambda_d = f(theta_hat): the slip at the peak of the steady-state mu curve at 15 m/s.

    Linear between the points of the fine map, held constant beyond its ends (as
    ``np.interp``); a bisect on precomputed tuples, because this runs every 1 ms.
    """
    xs, ys = m.theta, m.lam
    if theta_hat <= xs[0]:
        return ys[0]
    if theta_hat >= xs[-1]:
        return ys[-1]
    i = bisect_right(xs, theta_hat)  # xs[i-1] <= theta_hat < xs[i]; NaN falls through to NaN
    i = min(max(i, 1), len(xs) - 1)
    x0, y0 = xs[i - 1], ys[i - 1]
    return (ys[i] - y0) / (xs[i] - x0) * (theta_hat - x0) + y0


class ControlOutput(NamedTuple):
    """One control cycle's result (a NamedTuple: built every cycle, a dataclass costs 4x)."""

    torque_Nm: float
    abs_active: bool
    lambda_d: float
    slip: float
    omega_d: float


class SlipController:
    """PI on e = omega_d - omega with e limited so the output respects the actuator (eq. 14).

    With M = Kp*e + Ki*(I + e*dt) and both gains negative, M falls monotonically in e, so the
    actuator's window [M_prev - dM_dec*dt, M_prev + dM_inc*dt] ∩ [0, M_max] maps to one
    interval of e. Clipping e to it keeps the integrator from winding up against either the
    magnitude or the rate limit, and the command never asks for more than the actuator does.
    """

    def __init__(self, cp: ControllerParams, ap: ActuatorParams, vp: VehicleParams) -> None:
        self.cp, self.ap, self.vp = cp, ap, vp
        dt = cp.dt_s
        # per-cycle constants, read once (products as ``step`` wrote them: same floats)
        self._dt = dt
        self._dec = ap.dM_dec_Nmps * dt  # the rate window's step down and up
        self._inc = ap.dM_inc_Nmps * dt
        self._m_max = ap.M_b_max_Nm
        self._r = vp.r_m
        self._kp, self._ki = cp.Kp_Nms_per_rad, cp.Ki_Nm_per_rad
        self._slope = self._kp + self._ki * dt  # dM/de < 0
        self._v_handback = cp.handback_speed_mps
        self.reset()

    def reset(self) -> None:
        self.active = False
        self.finished = False
        self.integral = 0.0
        self.torque = 0.0

    def step(
        self,
        t_s: float,
        omega: float,
        v_x_hat: float,
        lambda_d: float,
        allow_abs: bool = True,
    ) -> ControlOutput:
        """One control cycle at manoeuvre time t_s.

        ``allow_abs=False`` (data invalid or timed out, or the `locked` strategy) leaves ABS
        control and passes the driver's demand through, rate-limited like the actuator.
        """
        dt, v_handback = self._dt, self._v_handback
        lam = slip(omega, v_x_hat, self.vp)
        omega_d = v_x_hat * (1.0 - lambda_d) / self._r
        if self.active and (v_x_hat < v_handback or not allow_abs):
            self.active = False
            self.finished = v_x_hat < v_handback
        if (
            not self.active
            and allow_abs
            and not self.finished
            and lam > self.cp.activation_slip
            and v_x_hat >= v_handback
        ):
            self.active = True
            # bumpless start: choose I so that the PI output equals the torque applied now
            e0 = omega_d - omega
            self.integral = (self.torque - self._kp * e0) / self._ki - e0 * dt
        # the actuator's window: [M_prev - dM_dec*dt, M_prev + dM_inc*dt] within [0, M_max]
        lo = max(0.0, self.torque - self._dec)
        hi = min(self._m_max, self.torque + self._inc)
        if self.active:
            kp, ki, slope = self._kp, self._ki, self._slope
            base = ki * self.integral
            e = omega_d - omega
            e_lo = (hi - base) / slope  # e giving the highest allowed torque
            e_hi = (lo - base) / slope  # e giving the lowest allowed torque
            e_aw = min(max(e, e_lo), e_hi)
            self.integral += e_aw * dt
            self.torque = min(max(kp * e_aw + ki * self.integral, lo), hi)
        else:
            self.torque = min(max(driver_demand(t_s + dt, self.ap), lo), hi)
        return ControlOutput(self.torque, self.active, lambda_d, lam, omega_d)
