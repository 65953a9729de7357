"""The ECU application on a CAN bus: handshake, per-cycle decode → observe → control → encode.

The ECU is event-driven: a cycle runs when the sensor frames of one plant cycle (same alive
counter) are in. It serves one manoeuvre after another until stopped, starting fresh whenever
the plant announces a new run.
"""

from __future__ import annotations

import logging
import signal
import sys
import time
from collections.abc import Callable
from typing import Any, TextIO

import can
import numpy as np

from abs_bench import dbc
from abs_bench.bus import ResolvedBus
from abs_bench.codec import Codec
from abs_bench.errors import BusError, FrameDecodeError

from .core import STRATEGIES, CycleInput, CycleOutput, EcuCore

log = logging.getLogger(__name__)

EST_EVERY = 20  # cycles; must match ABS_EcuEstimate's GenMsgCycleTime / loop cycle


def quantisation_var(codec: Codec) -> tuple[float, float]:
    """LSB^2/12 of the two measured signals, from the DBC scale (SPEC 2)."""
    w = codec.spec(dbc.WHEEL_SPEED).msg.get_signal_by_name("WheelSpeed_Omega").scale
    a = codec.spec(dbc.LONG_ACCEL).msg.get_signal_by_name("LongAccel_Ax").scale
    return (float(w) ** 2 / 12.0, float(a) ** 2 / 12.0)


def make_core(strategy: str, codec: Codec) -> EcuCore:
    lsb = float(codec.spec(dbc.BRAKE_CMD).msg.get_signal_by_name("BrakeCmd_Torque").scale)
    return EcuCore(strategy, quantisation_var=quantisation_var(codec), torque_lsb=lsb)


def encode_outputs(
    codec: Codec, out: CycleOutput, counter: int, echo: int, est_counter: int | None
) -> list[can.Message]:
    """The frames one ECU cycle sends: the estimate (when due) first, then the command."""
    frames = []
    if est_counter is not None:
        frames.append(
            codec.encode(
                dbc.ECU_ESTIMATE,
                {
                    "EcuEstimate_VxHat": max(out.v_x_hat, 0.0),
                    "EcuEstimate_ThetaHat": out.theta_hat,
                    "EcuEstimate_Sigma0Hat": out.sigma0_hat,
                    "EcuEstimate_Slip": out.slip,
                    "EcuEstimate_LambdaD": out.lambda_d,
                    "EcuEstimate_Coasting": int(out.coasting),
                },
                counter=est_counter,
            )
        )
    frames.append(
        codec.encode(
            dbc.BRAKE_CMD,
            {
                "BrakeCmd_EchoCounter": echo,
                "BrakeCmd_Torque": out.torque_Nm,
                "BrakeCmd_AbsActive": int(out.abs_active),
                "BrakeCmd_Status": int(out.status),
            },
            counter=counter,
        )
    )
    return frames


class EcuNode:
    """Serves manoeuvres on ``bus`` until ``stop()`` or ``max_runs`` finished runs."""

    def __init__(
        self,
        bus: can.BusABC,
        resolved: ResolvedBus,
        strategy: str = "ukf",
        codec: Codec | None = None,
        clock: Callable[[], float] = time.perf_counter,
        stream: TextIO = sys.stderr,
        max_runs: int | None = None,
    ) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(strategy)
        self.bus = bus
        self.resolved = resolved
        self.codec = codec or Codec()
        self.strategy = strategy
        self.clock = clock
        self.stream = stream
        self.max_runs = max_runs
        self.core = make_core(strategy, self.codec)
        self.own_ids = {
            s.frame_id for s in self.codec.specs.values() if "ECU" in (s.msg.senders or [])
        }
        self.run_id: int | None = None
        self.state = 0  # EcuStatus_State: 0 idle, 1 ready, 2 running
        self.runs_done = 0
        self._stop = False
        self._pending: dict[str, Any] = {}
        self._pending_counter: int | None = None
        self.cmd_counter = 0
        self.est_counter = 0
        self.compute_s: list[float] = []
        self._last_status = -1.0

    def stop(self) -> None:
        self._stop = True

    def _say(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = time.time()
        try:
            self.bus.send(msg)
        except can.CanError as e:
            raise BusError(f"ECU send failed on {self.resolved.interface}: {e}") from e

    def _status(self) -> None:
        self._send(
            self.codec.encode(
                dbc.ECU_STATUS,
                {
                    "EcuStatus_State": self.state,
                    "EcuStatus_Strategy": STRATEGIES.index(self.strategy),
                    "EcuStatus_RunId": self.run_id if self.run_id is not None else 0,
                },
            )
        )
        self._last_status = self.clock()

    def _begin(self, run_id: int) -> None:
        self.run_id = run_id
        self.core.start()
        self._pending.clear()
        self._pending_counter = None
        self.cmd_counter = 0
        self.est_counter = 0
        self.compute_s = []
        self.state = 1
        self._say(f"ecu: run {run_id}: ready ({self.strategy})")

    def _end(self, how: str) -> None:
        if self.state == 0:
            return
        c = np.array(self.compute_s) * 1e6
        stats = (
            f"compute p50 {np.percentile(c, 50):.0f} us, p99 {np.percentile(c, 99):.0f} us"
            if c.size
            else "no cycles"
        )
        self._say(f"ecu: run {self.run_id} {how} after {self.core.k} cycles; {stats}")
        self.state = 0
        self.runs_done += 1
        if self.max_runs is not None and self.runs_done >= self.max_runs:
            self._stop = True

    def _cycle(self, t_rx: float) -> None:
        p = self._pending
        counter = self._pending_counter
        assert counter is not None
        inp = CycleInput(
            p.get("omega"), p.get("a"), p.get("true_v_x"), p.get("true_theta")
        )
        out = self.core.cycle(inp)
        k = self.core.k - 1
        est_c = None
        if k % EST_EVERY == 0:
            est_c = self.est_counter
            self.est_counter = (self.est_counter + 1) % 16
        frames = encode_outputs(self.codec, out, self.cmd_counter, counter, est_c)
        self.cmd_counter = (self.cmd_counter + 1) % 16
        for f in frames:
            self._send(f)
        self.compute_s.append(self.clock() - t_rx)
        self._pending = {}
        self._pending_counter = None

    def _handle(self, msg: can.Message, t_rx: float) -> None:
        if msg.arbitration_id in self.own_ids or msg.is_error_frame:
            return
        try:
            d = self.codec.decode(msg)
        except FrameDecodeError as e:
            log.debug("ignored frame: %s", e)
            return
        name, s = d.spec.name, d.signals
        if name == dbc.BENCH_CTRL:
            st, rid = int(s["BenchCtrl_State"]), int(s["BenchCtrl_RunId"])
            if st == 1 and (rid != self.run_id or self.state == 0):
                if self.state == 2:
                    self._end("superseded")
                self._begin(rid)
                self._status()
            elif st == 2 and rid == self.run_id and self.state == 1:
                self.state = 2
            elif st in (3, 4) and rid == self.run_id and self.state != 0:
                self._end("finished" if st == 3 else "aborted by the plant")
                self._status()
            return
        if self.state == 0:
            return
        if d.crc_ok is False:
            return
        if name == dbc.WHEEL_SPEED:
            self._merge(d.counter, "omega", float(s["WheelSpeed_Omega"]))
        elif name == dbc.LONG_ACCEL:
            self._merge(d.counter, "a", float(s["LongAccel_Ax"]))
        elif name == dbc.PLANT_TRUTH:
            self._merge(d.counter, "true_v_x", float(s["PlantTruth_Vx"]))
            self._pending["true_theta"] = float(s["PlantTruth_Theta"])
        else:
            return
        self.state = 2
        need = ("omega", "a", "true_v_x") if self.strategy == "oracle" else ("omega", "a")
        if all(n in self._pending for n in need):
            self._cycle(t_rx)

    def _merge(self, counter: int | None, key: str, value: float) -> None:
        if self._pending_counter is not None and counter != self._pending_counter:
            self._pending = {}  # the rest of the previous cycle never came
        self._pending_counter = counter
        self._pending[key] = value

    def serve(self) -> int:
        """Serve until stopped; returns the number of finished runs."""
        self._say(
            f"ecu: {self.resolved.describe()}; strategy {self.strategy}; waiting for the plant"
        )
        while not self._stop:
            msg = self.bus.recv(timeout=0.05)
            t_rx = self.clock()
            if msg is not None:
                self._handle(msg, t_rx)
            if self.state != 2 and t_rx - self._last_status >= 0.1:
                self._status()
            elif self.state == 2 and t_rx - self._last_status >= 0.1:
                self._status()
        return self.runs_done


def install_signal_handlers(node: EcuNode) -> None:
    """SIGTERM/SIGINT stop the serve loop cleanly so the bus is shut down."""

    def _handler(signum: int, frame: object) -> None:
        node.stop()

    signal.signal(signal.SIGTERM, _handler)
    signal.signal(signal.SIGINT, _handler)
