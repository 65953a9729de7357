"""Wheel-slip control (SPEC section 4): reference slip map, PI with anti-windup, activation.

Pure logic on Python floats, no numpy: it runs once per 1 ms cycle, where a numpy call on a
scalar costs more than the whole controller. The ECU runner feeds it the observer's estimates
and its clock.
"""

from __future__ import annotations

from bisect import bisect_right
from typing import NamedTuple

from abs_bench.model import driver_demand, slip
from abs_bench.params import ActuatorParams, ControllerParams, VehicleParams


def reference_slip(theta_hat: float, cp: ControllerParams) -> float:
    """lambda_d = f(theta_hat): the slip at the peak of the steady-state mu curve at 15 m/s.

    Piecewise linear in the map, held constant beyond its ends (as ``np.interp``).
    """
    xs, ys = cp.slip_map_theta, cp.slip_map_lambda
    if theta_hat <= xs[0]:
        return float(ys[0])
    if theta_hat >= xs[-1]:
        return float(ys[-1])
    i = bisect_right(xs, theta_hat)  # xs[i-1] <= theta_hat < xs[i]; NaN falls through to NaN
    i = min(max(i, 1), len(xs) - 1)
    x0, y0 = xs[i - 1], ys[i - 1]
    return float((ys[i] - y0) / (xs[i] - x0) * (theta_hat - x0) + y0)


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
        self.reset()

    def reset(self) -> None:
        self.active = False
        self.finished = False
        self.integral = 0.0
        self.torque = 0.0

    def _window(self) -> tuple[float, float]:
        dt = self.cp.dt_s
        lo = max(0.0, self.torque - self.ap.dM_dec_Nmps * dt)
        hi = min(self.ap.M_b_max_Nm, self.torque + self.ap.dM_inc_Nmps * dt)
        return lo, hi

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
        cp, dt = self.cp, self.cp.dt_s
        lam = slip(omega, v_x_hat, self.vp)
        omega_d = v_x_hat * (1.0 - lambda_d) / self.vp.r_m
        if self.active and (v_x_hat < cp.handback_speed_mps or not allow_abs):
            self.active = False
            self.finished = v_x_hat < cp.handback_speed_mps
        if (
            not self.active
            and allow_abs
            and not self.finished
            and lam > cp.activation_slip
            and v_x_hat >= cp.handback_speed_mps
        ):
            self.active = True
            # bumpless start: choose I so that the PI output equals the torque applied now
            e0 = omega_d - omega
            self.integral = (self.torque - cp.Kp_Nms_per_rad * e0) / cp.Ki_Nm_per_rad - e0 * dt
        lo, hi = self._window()
        if self.active:
            kp, ki = cp.Kp_Nms_per_rad, cp.Ki_Nm_per_rad
            slope = kp + ki * dt  # dM/de < 0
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
