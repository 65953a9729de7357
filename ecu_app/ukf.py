"""Constrained unscented Kalman filter for the ABS observer (SPEC section 3, paper section IV-B).

State ``x = [omega, v_x, v_x', z, theta, sigma0]``, measurement ``y = [omega, v_x']``, input the
brake torque ``M_b`` applied over the last interval. The algorithm is the additive-noise UKF of
eqs. 33-51 with the sigma points projected into a feasible box after drawing (eq. 37), after
propagation (eq. 39) and when redrawn from the a-priori estimate for the output prediction
(eqs. 43-44); the covariance update uses ``P = P- - K P_y K^T`` (eq. 51 in the paper is a typo).

The models are pure functions over the whole ``(2N+1, N)`` sigma array (one numpy expression per
state, no Python loop over points), so one step costs about a fifth of filterpy's per-point
loops; the class is only the stateful shell around them.
The sigma-point convention is filterpy's ``JulierSigmaPoints(6, kappa=beta)`` (upper Cholesky
factor of ``(N+beta)*P``, its rows as offsets), so the tests can compare the two filters.
"""

from __future__ import annotations

import math

import numpy as np

from abs_bench.errors import ConfigError, ObserverDivergedError
from abs_bench.model import friction_coefficient, z_exact_step
from abs_bench.params import ObserverParams

N_STATE = 6
"""Dimension N of the state (eq. 18)."""
N_SIGMA = 2 * N_STATE + 1
"""Number of sigma points, 2N+1 (eq. 35)."""


def state_bounds(params: ObserverParams) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corner of the feasible box used by the projection Phi (eq. 37).

    omega >= 0 and v_x >= 0 (a brake cannot spin the wheel backwards), theta and sigma0 inside
    their configured ranges; v_x' and z are unbounded.
    """
    lo = np.array(
        [0.0, 0.0, -np.inf, -np.inf, params.theta_bounds[0], params.sigma0_bounds_per_m[0]]
    )
    hi = np.array(
        [np.inf, np.inf, np.inf, np.inf, params.theta_bounds[1], params.sigma0_bounds_per_m[1]]
    )
    return lo, hi


def project(sigmas: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Phi of eqs. 37/39/44: clip every sigma point onto the box, in place; returns ``sigmas``.

    For a box the Euclidean projection is a per-component clip.
    """
    np.maximum(sigmas, lo, out=sigmas)
    np.minimum(sigmas, hi, out=sigmas)
    return sigmas


def process_model(sigmas: np.ndarray, M_b: float, params: ObserverParams) -> np.ndarray:
    """Discrete process model f (eq. 38) applied to every row of ``sigmas`` at once.

    ``z`` takes the exact exponential step of ``abs_bench.model`` (forward Euler is unstable
    for ``k*dt > 2``, SPEC 1) over ``params.z_substeps`` sub-steps with ``v_r`` and ``omega``
    frozen, and the friction coefficient uses the mean of ``z`` over the step. ``omega`` and
    ``v_x`` take a forward-Euler step (eqs. 21-22 with cos(alpha) = 1: the ECU does not know
    alpha). ``v_x'`` is propagated by its time derivative, eq. 24, so a constant inclination
    stays inside that state instead of biasing the model (SPEC 3). theta and sigma0 are
    constant (eqs. 16-17; their random walk is in Q).
    """
    vp = params.vehicle
    dt = params.dt_s
    n_sub = params.z_substeps
    h = dt / n_sub
    # one state per contiguous row: numpy is measurably faster on contiguous operands
    omega, v_x, a, z0, theta, sigma0 = np.ascontiguousarray(sigmas.T)

    v_r = vp.r_m * omega - v_x
    z, z_mean = z_exact_step(z0, v_r, omega, theta, sigma0, vp, h)
    if n_sub > 1:
        z_sum = z_mean
        for _ in range(n_sub - 1):
            z, z_mean = z_exact_step(z, v_r, omega, theta, sigma0, vp, h)
            z_sum = z_sum + z_mean
        z_mean = z_sum / n_sub
    mu = friction_coefficient(z_mean, sigma0)
    # mu' = -sigma0*z' averaged over the step is -sigma0*(z - z0)/dt; the dt cancels below

    out = np.empty((sigmas.shape[1], sigmas.shape[0]))
    # eq. 21 with cos(alpha) = 1: omega' = (r*m*g*mu - M_b)/J
    out[0] = omega + (dt * vp.r_m * vp.m_kg * vp.g_mps2 / vp.J_kgm2) * mu - dt * M_b / vp.J_kgm2
    out[1] = v_x + dt * a
    # eq. 24: v_x'' = -g*mu' - 2*C_w*v_x*v_x'
    out[2] = a + vp.g_mps2 * (sigma0 * (z - z0)) - (2.0 * dt * vp.C_w_per_m) * (v_x * a)
    out[3] = z
    out[4] = theta
    out[5] = sigma0
    return out.T


def measurement_model(sigmas: np.ndarray) -> np.ndarray:
    """Output function g (eq. 45): ``y = [omega, v_x']`` for every row of ``sigmas``."""
    return sigmas[:, 0:3:2]


class ConstrainedUKF:
    """Constrained UKF of eqs. 33-51 for the quarter car with lumped LuGre tyre.

    ``quantisation_var`` is the DBC quantisation variance ``LSB^2/12`` of ``[omega, v_x']``,
    added to ``R`` (SPEC 2). The object is valid right after construction (it holds
    ``reset(0, 0, 0)``), but the ECU should call :meth:`reset` with the first measurements while
    the car is rolling: with P0 at standstill half the sigma points lie beyond omega >= 0 and
    v_x >= 0, the projected points no longer match P-, and ``P- - K P_y K^T`` turns indefinite,
    which the next step reports as :class:`ObserverDivergedError`. A converged filter survives
    braking to standstill.
    """

    def __init__(
        self, params: ObserverParams, quantisation_var: tuple[float, float] = (0.0, 0.0)
    ) -> None:
        if len(quantisation_var) != 2 or not all(
            math.isfinite(v) and v >= 0.0 for v in quantisation_var
        ):
            raise ConfigError(
                f"ConstrainedUKF: quantisation_var must be two finite values >= 0, "
                f"got {quantisation_var!r}"
            )
        if not (math.isfinite(params.beta) and params.beta >= 0.0):
            # eq. 36: beta >= 0 keeps the weights non-negative and the covariance PSD
            raise ConfigError(f"ObserverParams.beta must be >= 0, got {params.beta!r}")
        self._params = params
        self._nb = N_STATE + params.beta  # (eta)^2 = N + beta, eq. 36
        w = np.full(N_SIGMA, 0.5 / self._nb)  # eq. 42
        w[0] = params.beta / self._nb
        self._w = w
        self._wcol = w[:, np.newaxis]
        self._Q = np.diag(np.square(np.asarray(params.q_std, dtype=float)))
        self._R = np.diag(
            np.square(np.asarray(params.r_std, dtype=float))
            + np.asarray(quantisation_var, dtype=float)
        )
        self._P0 = np.diag(np.square(np.asarray(params.p0_std, dtype=float)))
        self._lo, self._hi = state_bounds(params)
        self._x = np.zeros(N_STATE)
        self._P = self._P0.copy()
        self._sigmas_propagated = np.zeros((N_SIGMA, N_STATE))
        self._sigmas_redrawn = np.zeros((N_SIGMA, N_STATE))
        self._coasting = False
        self._k = 0
        self.reset(0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ lifecycle

    def reset(self, omega_meas: float, a_meas: float, v_x0_guess: float) -> None:
        """Initialise from the first measurements (eqs. 33-34 with the paper's section V guess).

        ``x = init_factor*[omega_meas, v_x0_guess, a_meas]``, ``z = 0``, ``theta = theta0``,
        ``sigma0 = sigma0_0``, ``P = P0``. The ECU passes ``v_x0_guess = r*omega_meas`` at the
        first frame, when the car is still rolling freely.
        """
        vals = (omega_meas, a_meas, v_x0_guess)
        if not all(math.isfinite(v) for v in vals):
            raise ConfigError(
                f"ConstrainedUKF.reset: non-finite initial values (omega, a, v_x0) = {vals!r}"
            )
        p = self._params
        f = p.init_factor
        self._x = np.array(
            [f * omega_meas, f * v_x0_guess, f * a_meas, 0.0, p.theta0, p.sigma0_0_per_m]
        )
        self._P = self._P0.copy()
        self._coasting = False
        self._k = 0

    def step(self, M_b: float, y: tuple[float, float] | np.ndarray | None) -> np.ndarray:
        """One 1 ms cycle: predict with ``M_b``, then update with ``y`` if a measurement came.

        ``y = None`` coasts on the prediction (a lost or rejected frame). Returns a copy of x.
        """
        self.predict(M_b)
        if y is not None:
            self.update(y)
        return self._x.copy()

    # ------------------------------------------------------------------ the two UKF stages

    def predict(self, M_b: float) -> None:
        """Time update, eqs. 35-42: draw and project, propagate and project, mean and cov + Q."""
        if not math.isfinite(M_b):
            raise ConfigError(f"ConstrainedUKF.predict: brake torque M_b = {M_b!r} is not finite")
        chi = self._draw("predict (eq. 35)")
        chi_f = project(process_model(chi, float(M_b), self._params), self._lo, self._hi)
        x = self._w @ chi_f  # eq. 40
        d = chi_f - x
        P = (d.T * self._w) @ d + self._Q  # eq. 41
        P = 0.5 * (P + P.T)
        self._check_finite(x, P, "predict")
        self._x = x
        self._P = P
        self._sigmas_propagated = chi_f
        self._coasting = True
        self._k += 1

    def update(self, y: tuple[float, float] | np.ndarray) -> None:
        """Measurement update, eqs. 43-51, on sigma points redrawn from the a-priori (x-, P-).

        A malformed ``y`` raises ConfigError and leaves the filter at the prediction.
        """
        yv = np.asarray(y, dtype=float)
        if yv.shape != (2,) or not np.isfinite(yv).all():
            raise ConfigError(
                f"ConstrainedUKF.update: measurement y = {y!r} must be two finite values "
                "[omega rad/s, v_x' m/s^2]"
            )
        x = self._x
        chi = self._draw("update (eq. 43)")  # eqs. 43-44
        gam = measurement_model(chi)  # eq. 45
        y_hat = self._w @ gam  # eq. 46
        dy = gam - y_hat
        dyw = dy * self._wcol
        Py = dy.T @ dyw + self._R  # eq. 47
        Pxy = (chi - x).T @ dyw  # eq. 48
        a, b, c, e = Py[0, 0], Py[0, 1], Py[1, 0], Py[1, 1]
        det = a * e - b * c
        if not det > 0.0:
            raise ObserverDivergedError(
                f"UKF update at step {self._k}: innovation covariance P_y is not positive "
                f"definite (det = {det!r})"
            )
        Py_inv = np.array([[e, -b], [-c, a]]) / det
        K = Pxy @ Py_inv  # eq. 49
        x_new = x + K @ (yv - y_hat)  # eq. 50
        P = self._P - K @ Py @ K.T  # eq. 51, corrected (SPEC 3)
        P = 0.5 * (P + P.T)
        self._check_finite(x_new, P, "update")
        self._x = x_new
        self._P = P
        self._sigmas_redrawn = chi
        self._coasting = False

    # ------------------------------------------------------------------ helpers

    def _draw(self, stage: str) -> np.ndarray:
        """Sigma points of (x, P) (eqs. 35/43), projected into the box (eqs. 37/44).

        Rows of the upper Cholesky factor ``U`` of ``(N+beta)*P`` (``U^T U = (N+beta) P``) are
        the offsets, as in filterpy's ``JulierSigmaPoints``.
        """
        try:
            U = np.linalg.cholesky(self._nb * self._P).T
        except np.linalg.LinAlgError as e:
            raise ObserverDivergedError(
                f"UKF {stage} at step {self._k}: covariance P is not positive definite "
                "(Cholesky failed)"
            ) from e
        x = self._x
        chi = np.empty((N_SIGMA, N_STATE))
        chi[0] = x
        np.add(x, U, out=chi[1 : N_STATE + 1])
        np.subtract(x, U, out=chi[N_STATE + 1 :])
        return project(chi, self._lo, self._hi)

    def _check_finite(self, x: np.ndarray, P: np.ndarray, stage: str) -> None:
        # one reduction: any NaN or inf in x or P makes the sum non-finite
        if not math.isfinite(float(x.sum() + P.sum())):
            raise ObserverDivergedError(
                f"UKF {stage} at step {self._k}: state or covariance became non-finite (x = {x!r})"
            )

    # ------------------------------------------------------------------ read-only views

    @property
    def x(self) -> np.ndarray:
        """Current estimate ``[omega, v_x, v_x', z, theta, sigma0]`` (a copy)."""
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:  # noqa: N802 - Kalman-filter notation, as filterpy
        """Current covariance (a copy)."""
        return self._P.copy()

    @property
    def coasting(self) -> bool:
        """True if the last step had no measurement update (prediction only)."""
        return self._coasting

    @property
    def omega(self) -> float:
        """Estimated wheel speed [rad/s]."""
        return float(self._x[0])

    @property
    def v_x(self) -> float:
        """Estimated vehicle speed [m/s]."""
        return float(self._x[1])

    @property
    def theta(self) -> float:
        """Estimated road parameter theta (1 dry asphalt, 4 ice)."""
        return float(self._x[4])

    @property
    def sigma0(self) -> float:
        """Estimated tyre rubber stiffness [1/m] (not identifiable on ice, SPEC 3)."""
        return float(self._x[5])

    @property
    def sigmas_propagated(self) -> np.ndarray:
        """Constrained propagated sigma points of the last predict (eq. 39), a copy."""
        return self._sigmas_propagated.copy()

    @property
    def sigmas_redrawn(self) -> np.ndarray:
        """Constrained redrawn sigma points of the last update (eq. 44), a copy."""
        return self._sigmas_redrawn.copy()
