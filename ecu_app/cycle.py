"""One ECU cycle's assembly: the frames of a plant cycle collected, the answer encoded.

The DBC gives the scales (quantisation), the signals a cycle takes and the frames it sends;
``ecu_app.session`` decides when a cycle runs and what it answers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import can

from abs_bench import dbc
from abs_bench.codec import Codec

from .core import EcuCore


def quantisation_var(codec: Codec) -> tuple[float, float]:
    """LSB^2/12 of the two measured signals, from the DBC scale (SPEC 2)."""
    w = codec.spec(dbc.WHEEL_SPEED).msg.get_signal_by_name("WheelSpeed_Omega").scale
    a = codec.spec(dbc.LONG_ACCEL).msg.get_signal_by_name("LongAccel_Ax").scale
    return (float(w) ** 2 / 12.0, float(a) ** 2 / 12.0)


def make_core(strategy: str, codec: Codec) -> EcuCore:
    lsb = float(codec.spec(dbc.BRAKE_CMD).msg.get_signal_by_name("BrakeCmd_Torque").scale)
    return EcuCore(strategy, quantisation_var=quantisation_var(codec), torque_lsb=lsb)


@dataclass(slots=True)
class PendingCycle:
    """One plant cycle's frames as they come in (same alive counter), until it runs.

    ``received`` has one bit per message the session consumes (its ``_Input.bit``).
    """

    counter: int
    step: int
    t_first: float
    received: int = 0
    values: dict[str, float] = field(default_factory=dict)


#: The values a usable frame gives a cycle: (key in ``PendingCycle.values``, DBC signal).
_VALUES: dict[str, tuple[tuple[str, str], ...]] = {
    dbc.WHEEL_SPEED: (("omega", "WheelSpeed_Omega"),),
    dbc.LONG_ACCEL: (("a", "LongAccel_Ax"),),
    dbc.PLANT_TRUTH: (("true_v_x", "PlantTruth_Vx"), ("true_theta", "PlantTruth_Theta")),
}


def take_values(p: PendingCycle, name: str, s: dict[str, Any]) -> None:
    """Store a usable frame's values in its cycle, unless one is not finite."""
    got = {}
    for key, sig in _VALUES.get(name, ()):
        x = got[key] = float(s[sig])
        if not math.isfinite(x):  # a DBC integer always is
            return
    p.values.update(got)


def encode_outputs(
    codec: Codec, out: Any, status: int, counter: int, echo: int, est_counter: int | None
) -> list[can.Message]:
    """The frames one ECU cycle sends: the estimate (when due) first, then the command."""
    frames: list[can.Message] = []
    if est_counter is not None:
        est = {
            "EcuEstimate_VxHat": max(out.v_x_hat, 0.0),
            "EcuEstimate_ThetaHat": out.theta_hat,
            "EcuEstimate_Sigma0Hat": out.sigma0_hat,
            "EcuEstimate_Slip": out.slip,
            "EcuEstimate_LambdaD": out.lambda_d,
            "EcuEstimate_Coasting": int(out.coasting),
        }
        frames.append(codec.encode(dbc.ECU_ESTIMATE, est, counter=est_counter))
    cmd = {
        "BrakeCmd_EchoCounter": echo,
        "BrakeCmd_Torque": out.torque_Nm if math.isfinite(out.torque_Nm) else 0.0,
        "BrakeCmd_AbsActive": int(out.abs_active),
        "BrakeCmd_Status": int(status),
    }
    frames.append(codec.encode(dbc.BRAKE_CMD, cmd, counter=counter))
    return frames
