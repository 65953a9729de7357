"""Constrained unscented Kalman filter for the ABS observer (SPEC section 3, paper section IV-B).

State ``x = [omega, v_x, v_x', z, theta, sigma0]``, measurement ``y = [omega, v_x']``, input the
brake torque ``M_b`` applied over the last interval. The algorithm is the additive-noise UKF of
eqs. 33-51 with the sigma points projected into a feasible box after drawing (eq. 37), after
propagation (eq. 39) and when redrawn from the a-priori estimate for the output prediction
(eqs. 43-44); the covariance update uses ``P = P- - K P_y K^T`` (eq. 51 in the paper is a typo).

The whole step is one compiled kernel (:func:`ukf_step`) of plain loops over the 13x6 sigma
array: a hand-written 6x6 Cholesky (numba's ``np.linalg`` would need scipy), the projection as
a clip, propagation through the shared process model ``abs_bench.kernels.observer_f_into``,
and the 2x2 inverse of ``P_y`` written out. numpy's per-call overhead made the vectorised
version cost ~80 µs per step for ~2 µs of arithmetic. :class:`ConstrainedUKF` is the thin
stateful shell: it validates input, owns the arrays and turns kernel status codes into errors.
The sigma-point convention is filterpy's ``JulierSigmaPoints(6, kappa=beta)`` (upper Cholesky
factor ``U`` of ``(N+beta)*P``, ``U^T U = (N+beta) P``, its rows as offsets), so the tests can
compare the two filters.
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from pathlib import Path

import numpy as np
from numba import njit

from abs_bench import kernels
from abs_bench.errors import ConfigError, DataError, ObserverDivergedError
from abs_bench.kernels import N_MEAS, N_STATE, observer_f_into, observer_g_into
from abs_bench.params import ObserverParams

log = logging.getLogger(__name__)

N_SIGMA = 2 * N_STATE + 1
"""Number of sigma points, 2N+1 (eq. 35)."""

# packed filter configuration (one float64 array, built once per filter)
C_NB = 0  # N + beta = eta^2 (eq. 36)
C_W0 = 1  # weight of the centre point, beta/(N+beta) (eq. 42)
C_WI = 2  # weight of the others, 1/(2(N+beta))
C_Q = 3  # diagonal of Q, 6 values
C_R = C_Q + N_STATE  # diagonal of R (incl. quantisation variance), 2 values
C_LO = C_R + N_MEAS  # lower corner of the feasible box, 6 values
C_HI = C_LO + N_STATE  # upper corner, 6 values
C_DT = C_HI + N_STATE  # observer step [s]
C_NSUB = C_DT + 1  # z sub-steps per observer step
N_CFG = C_NSUB + 1

# rows of the (W_ROWS, 6) workspace
W_L = 0  # rows 0-5: lower Cholesky factor L of (N+beta)*P (U = L^T)
W_P = N_STATE  # rows 6-11: the new covariance before it is accepted
W_X = 2 * N_STATE  # row 12: the new state before it is accepted
W_TMP = W_X + 1  # row 13: one sigma point while it is propagated
W_AUX = W_TMP + 1  # row 14: diagnostics ([0] = det P_y of the last update)
W_ROWS = W_AUX + 1

# kernel status codes
OK = 0
PREDICT_NOT_PD = 1
PREDICT_NON_FINITE = 2
UPDATE_NOT_PD = 3
UPDATE_PY_NOT_PD = 4
UPDATE_NON_FINITE = 5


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


def pack_config(params: ObserverParams, quantisation_var: tuple[float, float]) -> np.ndarray:
    """The filter's constants as the float64 array the kernels take (layout ``C_*``)."""
    cfg = np.empty(N_CFG)
    nb = N_STATE + params.beta
    cfg[C_NB] = nb
    cfg[C_W0] = params.beta / nb
    cfg[C_WI] = 0.5 / nb
    cfg[C_Q : C_Q + N_STATE] = np.square(np.asarray(params.q_std, dtype=float))
    cfg[C_R : C_R + N_MEAS] = np.square(np.asarray(params.r_std, dtype=float)) + np.asarray(
        quantisation_var, dtype=float
    )
    lo, hi = state_bounds(params)
    cfg[C_LO : C_LO + N_STATE] = lo
    cfg[C_HI : C_HI + N_STATE] = hi
    cfg[C_DT] = params.dt_s
    cfg[C_NSUB] = params.z_substeps
    return cfg


# ---------------------------------------------------------------------------- kernels


@njit(cache=True)
def cholesky_lower(A: np.ndarray, scale: float, L: np.ndarray) -> bool:
    """L with L L^T = scale*A for a 6x6 A (lower triangle read); False if not pos. definite.

    The Cholesky-Banachiewicz order; the strict upper triangle of L is zeroed.
    """
    n = A.shape[0]
    for j in range(n):
        s = scale * A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:  # also catches NaN
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = scale * A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
            L[j, i] = 0.0
    return True


@njit(cache=True)
def project_row(s: np.ndarray, cfg: np.ndarray) -> None:
    """Phi of eqs. 37/39/44 on one sigma point, in place: for a box the projection is a clip."""
    for j in range(N_STATE):
        v = s[j]
        lo = cfg[C_LO + j]
        hi = cfg[C_HI + j]
        if v < lo:
            v = lo
        if v > hi:
            v = hi
        s[j] = v


@njit(cache=True)
def draw_sigma_points(
    x: np.ndarray, P: np.ndarray, cfg: np.ndarray, L: np.ndarray, chi: np.ndarray
) -> bool:
    """Projected sigma points of (x, P) into chi (eqs. 35/43 with 37/44); False if P is not PD.

    chi[0] = x, chi[1+i] = x + U[i], chi[7+i] = x - U[i] with U = L^T the upper factor of
    (N+beta)*P, as filterpy's JulierSigmaPoints.
    """
    if not cholesky_lower(P, cfg[C_NB], L):
        return False
    for j in range(N_STATE):
        chi[0, j] = x[j]
    for i in range(N_STATE):
        for j in range(N_STATE):
            u = L[j, i]  # U[i, j]
            chi[1 + i, j] = x[j] + u
            chi[1 + N_STATE + i, j] = x[j] - u
    for i in range(N_SIGMA):
        project_row(chi[i], cfg)
    return True


@njit(cache=True)
def _all_finite(x: np.ndarray, P: np.ndarray) -> bool:
    for i in range(N_STATE):
        if not math.isfinite(x[i]):
            return False
        for j in range(N_STATE):
            if not math.isfinite(P[i, j]):
                return False
    return True


@njit(cache=True)
def _accept(x: np.ndarray, P: np.ndarray, ws: np.ndarray) -> None:
    for i in range(N_STATE):
        x[i] = ws[W_X, i]
        for j in range(N_STATE):
            P[i, j] = ws[W_P + i, j]


@njit(cache=True)
def ukf_predict(
    x: np.ndarray,
    P: np.ndarray,
    chi_f: np.ndarray,
    ws: np.ndarray,
    cfg: np.ndarray,
    vp: np.ndarray,
    M_b: float,
) -> int:
    """Time update, eqs. 35-42, in place on (x, P); chi_f gets the propagated points.

    Draw and project, propagate through f and project again, then the weighted mean and
    covariance plus Q. x and P change only if the result is finite; returns a status code.
    """
    L = ws[W_L : W_L + N_STATE]
    if not draw_sigma_points(x, P, cfg, L, chi_f):
        return PREDICT_NOT_PD
    dt = cfg[C_DT]
    n_sub = int(cfg[C_NSUB])
    tmp = ws[W_TMP]
    for i in range(N_SIGMA):
        row = chi_f[i]
        for j in range(N_STATE):
            tmp[j] = row[j]
        observer_f_into(tmp, M_b, vp, dt, n_sub, row)  # eq. 38
        project_row(row, cfg)  # eq. 39
    w0 = cfg[C_W0]
    wi = cfg[C_WI]
    xn = ws[W_X]
    for j in range(N_STATE):  # eq. 40
        s = w0 * chi_f[0, j]
        for i in range(1, N_SIGMA):
            s += wi * chi_f[i, j]
        xn[j] = s
    Pn = ws[W_P : W_P + N_STATE]
    for a in range(N_STATE):  # eq. 41, upper triangle mirrored: exactly symmetric
        for b in range(a, N_STATE):
            s = w0 * (chi_f[0, a] - xn[a]) * (chi_f[0, b] - xn[b])
            for i in range(1, N_SIGMA):
                s += wi * (chi_f[i, a] - xn[a]) * (chi_f[i, b] - xn[b])
            if a == b:
                s += cfg[C_Q + a]
            Pn[a, b] = s
            Pn[b, a] = s
    if not _all_finite(xn, Pn):
        return PREDICT_NON_FINITE
    _accept(x, P, ws)
    return OK


@njit(cache=True)
def ukf_update(
    x: np.ndarray,
    P: np.ndarray,
    chi: np.ndarray,
    ws: np.ndarray,
    cfg: np.ndarray,
    y0: float,
    y1: float,
) -> int:
    """Measurement update, eqs. 43-51, in place on (x, P); chi gets the redrawn points.

    The output prediction redraws projected sigma points from the a-priori (x-, P-) (eqs.
    43-44, not the propagated ones), then P_y, P_xy, K = P_xy P_y^-1 with the 2x2 inverse,
    x = x- + K (y - y_hat) and P = P- - K P_y K^T. Returns a status code.
    """
    L = ws[W_L : W_L + N_STATE]
    if not draw_sigma_points(x, P, cfg, L, chi):
        return UPDATE_NOT_PD
    w0 = cfg[C_W0]
    wi = cfg[C_WI]
    # eqs. 45-46: gamma_i = g(chi_i) = [omega, v_x'], y_hat their weighted mean
    gam = ws[W_TMP, 0:N_MEAS]
    observer_g_into(chi[0], gam)
    yh0 = w0 * gam[0]
    yh1 = w0 * gam[1]
    for i in range(1, N_SIGMA):
        observer_g_into(chi[i], gam)
        yh0 += wi * gam[0]
        yh1 += wi * gam[1]
    # eqs. 47-48: P_y and P_xy, with the deviations of the redrawn points from x-
    p00 = cfg[C_R]
    p01 = 0.0
    p11 = cfg[C_R + 1]
    xn = ws[W_X]
    Pn = ws[W_P : W_P + N_STATE]
    for a in range(N_STATE):  # P_xy parked in columns 0-1 of Pn
        Pn[a, 0] = 0.0
        Pn[a, 1] = 0.0
    for i in range(N_SIGMA):
        wt = w0 if i == 0 else wi
        observer_g_into(chi[i], gam)
        d0 = gam[0] - yh0
        d1 = gam[1] - yh1
        p00 += wt * d0 * d0
        p01 += wt * d0 * d1
        p11 += wt * d1 * d1
        for a in range(N_STATE):
            dx = wt * (chi[i, a] - x[a])
            Pn[a, 0] += dx * d0
            Pn[a, 1] += dx * d1
    det = p00 * p11 - p01 * p01
    ws[W_AUX, 0] = det
    if not det > 0.0:
        return UPDATE_PY_NOT_PD
    i00 = p11 / det
    i01 = -p01 / det
    i11 = p00 / det
    e0 = y0 - yh0
    e1 = y1 - yh1
    # K (eq. 49) in the scratch row pair: K[a] = P_xy[a] P_y^-1, then x (eq. 50)
    K = ws[W_L : W_L + N_STATE]  # the factor L is no longer needed
    for a in range(N_STATE):
        k0 = Pn[a, 0] * i00 + Pn[a, 1] * i01
        k1 = Pn[a, 0] * i01 + Pn[a, 1] * i11
        K[a, 0] = k0
        K[a, 1] = k1
        xn[a] = x[a] + k0 * e0 + k1 * e1
    # eq. 51 (corrected): P = P- - K P_y K^T, symmetric by construction
    for a in range(N_STATE):
        kp0 = K[a, 0] * p00 + K[a, 1] * p01
        kp1 = K[a, 0] * p01 + K[a, 1] * p11
        for b in range(a, N_STATE):
            s = P[a, b] - (kp0 * K[b, 0] + kp1 * K[b, 1])
            if b != a:
                kq0 = K[b, 0] * p00 + K[b, 1] * p01
                kq1 = K[b, 0] * p01 + K[b, 1] * p11
                s = 0.5 * (s + P[b, a] - (kq0 * K[a, 0] + kq1 * K[a, 1]))
            Pn[a, b] = s
            Pn[b, a] = s
    if not _all_finite(xn, Pn):
        return UPDATE_NON_FINITE
    _accept(x, P, ws)
    return OK


@njit(cache=True)
def ukf_step(
    x: np.ndarray,
    P: np.ndarray,
    chi_f: np.ndarray,
    chi: np.ndarray,
    ws: np.ndarray,
    cfg: np.ndarray,
    vp: np.ndarray,
    M_b: float,
    has_y: bool,
    y0: float,
    y1: float,
) -> int:
    """Predict, then update if a measurement came: one call per 1 ms cycle."""
    status = ukf_predict(x, P, chi_f, ws, cfg, vp, M_b)
    if status != OK or not has_y:
        return status
    return ukf_update(x, P, chi, ws, cfg, y0, y1)


_INLINES_KERNELS = (ukf_predict, ukf_update, ukf_step)
"""The kernels here that inline ``abs_bench.kernels`` (f and g) into their machine code."""
_STAMP_NAME = "ecu_app.ukf.kernels-sha256"
_cache_checked = False


def refresh_stale_cache(force: bool = False) -> bool:
    """Drop the cached machine code of the filter if ``abs_bench/kernels.py`` has changed.

    numba's cache checks only the timestamp of the caller's own source file (numba issue
    #1833): after an edit of f in ``abs_bench/kernels.py`` the cached ``ukf_step`` would still
    run the old f, inlined. So a hash of that file is kept next to the cache; when it differs,
    the kernels that inline it are recompiled. Runs once per process (at the first filter);
    returns True if it recompiled.
    """
    global _cache_checked
    if _cache_checked and not force:
        return False
    _cache_checked = True
    stamp = hashlib.sha256(Path(str(kernels.__file__)).read_bytes()).hexdigest()
    cache_dir = ukf_step.stats.cache_path
    if cache_dir is None:  # no cache, nothing stale
        return False
    path = Path(cache_dir) / _STAMP_NAME
    try:
        old = path.read_text().strip()
    except OSError:
        old = ""
    if old == stamp:
        return False
    for d in _INLINES_KERNELS:  # callees first: ukf_step inlines the other two
        d.recompile()
    try:
        path.write_text(stamp + "\n")
    except OSError:  # an unwritable cache only costs a compile per start
        log.warning("cannot write %s: the filter kernels compile at every start", path)
    return True


_MESSAGES = {
    PREDICT_NOT_PD: "predict (eq. 35)",
    PREDICT_NON_FINITE: "predict",
    UPDATE_NOT_PD: "update (eq. 43)",
    UPDATE_PY_NOT_PD: "update",
    UPDATE_NON_FINITE: "update",
}


def warm_up() -> float:
    """Compile or load from the cache the filter's kernels and the shared ones; the seconds.

    The ECU calls this before it announces itself ready.
    """
    t0 = time.perf_counter()
    kernels.warm_up()
    ukf = ConstrainedUKF(ObserverParams())
    ukf.reset(92.0, 0.0, 27.6)
    ukf.step(0.0, (92.0, 0.0))
    ukf.predict(0.0)
    ukf.update((92.0, 0.0))
    return time.perf_counter() - t0


class ConstrainedUKF:
    """Constrained UKF of eqs. 33-51 for the quarter car with lumped LuGre tyre.

    ``quantisation_var`` is the DBC quantisation variance ``LSB^2/12`` of ``[omega, v_x']``,
    added to ``R`` (SPEC 2). The object is valid right after construction (it holds
    ``reset(0, 0, 0)``), but the ECU should call :meth:`reset` with the first measurements while
    the car is rolling: with P0 at standstill half the sigma points lie beyond omega >= 0 and
    v_x >= 0, the projected points no longer match P-, and ``P- - K P_y K^T`` turns indefinite,
    which the next step reports as :class:`ObserverDivergedError`. A converged filter survives
    braking to standstill.

    All arrays are allocated here once; a step only runs the kernel on them.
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
        refresh_stale_cache()
        self._params = params
        self._cfg = pack_config(params, quantisation_var)
        self._vp = kernels.pack_vehicle(params.vehicle)
        self._P0 = np.diag(np.square(np.asarray(params.p0_std, dtype=float)))
        self._x = np.zeros(N_STATE)
        self._P = self._P0.copy()
        self._sigmas_propagated = np.zeros((N_SIGMA, N_STATE))
        self._sigmas_redrawn = np.zeros((N_SIGMA, N_STATE))
        self._ws = np.zeros((W_ROWS, N_STATE))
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
            raise DataError(
                f"ConstrainedUKF.reset: non-finite initial values (omega, a, v_x0) = {vals!r}"
            )
        p = self._params
        f = p.init_factor
        self._x[:] = (f * omega_meas, f * v_x0_guess, f * a_meas, 0.0, p.theta0, p.sigma0_0_per_m)
        self._P[:] = self._P0
        self._coasting = False
        self._k = 0

    def step(self, M_b: float, y: tuple[float, float] | np.ndarray | None) -> np.ndarray:
        """One 1 ms cycle: predict with ``M_b``, then update with ``y`` if a measurement came.

        ``y = None`` coasts on the prediction (a lost or rejected frame). Returns the filter's
        own state array, not a copy: read it before the next step and do not write to it
        (``x`` gives a copy).
        """
        if not math.isfinite(M_b):
            raise DataError(f"ConstrainedUKF.predict: brake torque M_b = {M_b!r} is not finite")
        has_y = y is not None
        y0 = y1 = 0.0
        if y is not None:
            try:
                y0, y1 = self._check_y(y)
            except DataError:
                self.predict(M_b)  # as predict-then-update: the filter stays at the prediction
                raise
        status = ukf_step(
            self._x,
            self._P,
            self._sigmas_propagated,
            self._sigmas_redrawn,
            self._ws,
            self._cfg,
            self._vp,
            float(M_b),
            has_y,
            y0,
            y1,
        )
        if status != OK:
            if status >= UPDATE_NOT_PD:  # the prediction went through
                self._coasting = True
                self._k += 1
            self._raise(status)
        self._coasting = not has_y
        self._k += 1
        return self._x

    # ------------------------------------------------------------------ the two UKF stages

    def predict(self, M_b: float) -> None:
        """Time update, eqs. 35-42: draw and project, propagate and project, mean and cov + Q."""
        if not math.isfinite(M_b):
            raise DataError(f"ConstrainedUKF.predict: brake torque M_b = {M_b!r} is not finite")
        status = ukf_predict(
            self._x, self._P, self._sigmas_propagated, self._ws, self._cfg, self._vp, float(M_b)
        )
        if status != OK:
            self._raise(status)
        self._coasting = True
        self._k += 1

    def update(self, y: tuple[float, float] | np.ndarray) -> None:
        """Measurement update, eqs. 43-51, on sigma points redrawn from the a-priori (x-, P-).

        A malformed ``y`` raises DataError and leaves the filter at the prediction.
        """
        y0, y1 = self._check_y(y)
        status = ukf_update(self._x, self._P, self._sigmas_redrawn, self._ws, self._cfg, y0, y1)
        if status != OK:
            self._raise(status)
        self._coasting = False

    # ------------------------------------------------------------------ helpers

    @staticmethod
    def _check_y(y: tuple[float, float] | np.ndarray) -> tuple[float, float]:
        try:
            y0, y1 = y
            y0, y1 = float(y0), float(y1)
        except (TypeError, ValueError):
            y0 = y1 = math.nan
        if not (math.isfinite(y0) and math.isfinite(y1)):
            raise DataError(
                f"ConstrainedUKF.update: measurement y = {y!r} must be two finite values "
                "[omega rad/s, v_x' m/s^2]"
            )
        return y0, y1

    def _raise(self, status: int) -> None:
        stage = f"UKF {_MESSAGES[status]} at step {self._k}"
        if status in (PREDICT_NOT_PD, UPDATE_NOT_PD):
            raise ObserverDivergedError(
                f"{stage}: covariance P is not positive definite (Cholesky failed)"
            ) from np.linalg.LinAlgError("Cholesky: a pivot of (N+beta)*P is not positive")
        if status == UPDATE_PY_NOT_PD:
            raise ObserverDivergedError(
                f"{stage}: innovation covariance P_y is not positive definite "
                f"(det = {float(self._ws[W_AUX, 0])!r})"
            )
        raise ObserverDivergedError(f"{stage}: state or covariance became non-finite")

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
