"""The plant's stateful shell around the pure model: actuator, road schedule, sensors, truth.

No bus and no clock here: the runner calls ``sense()`` and ``advance()`` once per bus cycle,
in lockstep or in real time, so both modes run exactly the same physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from abs_bench.model import (
    PlantState,
    Road,
    actuator_step,
    driver_demand,
    measured_accel,
    plant_substep,
)
from abs_bench.params import ActuatorParams, VehicleParams
from abs_bench.scenario import Scenario

TRUTH_COLUMNS = (
    "t_s",
    "omega_radps",
    "v_x_mps",
    "z_m",
    "mu",
    "slip",
    "theta",
    "sigma0_per_m",
    "a_x_mps2",
    "distance_m",
    "torque_applied_Nm",
    "torque_cmd_Nm",
    "torque_driver_Nm",
    "omega_meas_radps",
    "a_meas_mps2",
    "cmd_source",
)


@dataclass(frozen=True)
class Measurement:
    omega_radps: float
    a_mps2: float


class PlantCore:
    """One manoeuvre of the quarter car, advanced one bus cycle at a time."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: VehicleParams | None = None,
        actuator: ActuatorParams | None = None,
        dt_s: float = 1e-3,
        substeps: int = 10,
    ) -> None:
        self.scn = scenario
        self.vp = vehicle or VehicleParams()
        self.ap = actuator or ActuatorParams()
        self.dt = dt_s
        self.substeps = substeps
        self.rng = np.random.default_rng(scenario.seed)
        self.k = 0
        self.state = PlantState(scenario.v0_mps / self.vp.r_m, scenario.v0_mps, 0.0)
        self.torque = 0.0
        self.distance = 0.0
        self.last_meas = Measurement(self.state.omega, 0.0)

    @property
    def t_s(self) -> float:
        return self.k * self.dt

    @property
    def road(self) -> Road:
        return Road(self.scn.theta_at(self.t_s), self.scn.alpha_rad)

    @property
    def finished(self) -> bool:
        """Stopped (v_x below the stop speed) or out of time."""
        return self.state.v_x < self.scn.stop_speed_mps or self.t_s >= self.scn.duration_s - 1e-12

    @property
    def stopped(self) -> bool:
        return self.state.v_x < self.scn.stop_speed_mps

    def true_accel(self) -> float:
        return measured_accel(self.state, self.road, self.scn.sigma0, self.vp)

    def sense(self) -> Measurement:
        """Sensor values at the current instant, with seeded white noise (SPEC 2).

        Quantisation happens where a real sensor's does: in the frame encoding (the DBC scale).
        """
        a = measured_accel(
            self.state, self.road, self.scn.sigma0, self.vp, self.scn.accel_specific_force
        )
        n_w, n_a = self.rng.standard_normal(2)
        self.last_meas = Measurement(
            self.state.omega + self.scn.omega_noise_std * float(n_w),
            a + self.scn.accel_noise_std * float(n_a),
        )
        return self.last_meas

    def driver_demand_next(self) -> float:
        """The driver's demand at the end of the coming cycle."""
        return driver_demand(self.t_s + self.dt, self.ap)

    def advance(self, torque_request: float) -> None:
        """Apply a torque request over one cycle, through the actuator's limits."""
        h = self.dt / self.substeps
        road = self.road
        s = self.state
        v0 = s.v_x
        M = self.torque
        for _ in range(self.substeps):
            M = actuator_step(M, torque_request, self.ap, h)
            s = plant_substep(s, M, road, self.scn.sigma0, self.vp, h)
        self.distance += 0.5 * (v0 + s.v_x) * self.dt
        self.state = s
        self.torque = M
        self.k += 1

    def truth_row(self, torque_cmd: float, torque_driver: float, source: str) -> tuple:
        """The truth columns (``TRUTH_COLUMNS``) at the current instant."""
        s = self.state
        mu = -self.scn.sigma0 * s.z
        lam = (s.v_x - self.vp.r_m * s.omega) / max(s.v_x, 0.1)
        return (
            self.t_s,
            s.omega,
            s.v_x,
            s.z,
            mu,
            lam,
            self.road.theta,
            self.scn.sigma0,
            self.true_accel(),
            self.distance,
            self.torque,
            torque_cmd,
            torque_driver,
            self.last_meas.omega_radps,
            self.last_meas.a_mps2,
            source,
        )
