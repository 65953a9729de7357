"""The ECU between the bus and the application: supervision, cycle assembly, fail-safe.

Frames in, frames out, time injected: ``EcuNode`` feeds it from a live bus, replay feeds it
from a trace. It runs a cycle when the sensor frames of one plant cycle (same alive counter)
are in, or, when a frame of a newer cycle arrives first, with what it has (the observer then
coasts). Its clock is the plant's cycle count in lockstep (so timeouts are deterministic) and
the frames' receive timestamps in real time (the kernel's, on SocketCAN).

Fail-safe: when wheel-speed or acceleration data times out (``timeout_factor`` x cycle, 3 by
default) or its E2E state turns INVALID, the ECU leaves ABS control and passes the driver's
demand through, as a brake system does when its ABS function is switched off, and says so in
``BrakeCmd_Status`` (FailSafeTimeout / FailSafeInvalid). ABS control resumes only after the data
has been valid for ``recover_cycles`` consecutive cycles (status Recovering meanwhile).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import can

from abs_bench import dbc
from abs_bench.codec import Codec
from abs_bench.errors import ConfigError, FrameDecodeError
from abs_bench.protocol import (
    STRATEGIES,
    BenchState,
    BrakeStatus,
    EcuStatusState,
    ManoeuvreClock,
    Periods,
    counter_step,
)
from abs_bench.supervision import DEFAULT_TIMEOUT_FACTOR, E2EState, Supervisor
from abs_bench.timing import LatencyStats

from .core import CycleInput, EcuCore

RECOVER_CYCLES = 20
MAX_RT_COAST = 2  # real time: missed cycles coasted at most, the rest skipped (clock jumps)


def quantisation_var(codec: Codec) -> tuple[float, float]:
    """LSB^2/12 of the two measured signals, from the DBC scale (SPEC 2)."""
    w = codec.spec(dbc.WHEEL_SPEED).msg.get_signal_by_name("WheelSpeed_Omega").scale
    a = codec.spec(dbc.LONG_ACCEL).msg.get_signal_by_name("LongAccel_Ax").scale
    return (float(w) ** 2 / 12.0, float(a) ** 2 / 12.0)


def make_core(strategy: str, codec: Codec) -> EcuCore:
    lsb = float(codec.spec(dbc.BRAKE_CMD).msg.get_signal_by_name("BrakeCmd_Torque").scale)
    return EcuCore(strategy, quantisation_var=quantisation_var(codec), torque_lsb=lsb)


@dataclass
class _Pending:
    counter: int
    step: int
    t_first: float
    received: set[str] = field(default_factory=set)
    values: dict[str, float] = field(default_factory=dict)


class EcuSession:
    """One ECU, serving manoeuvre after manoeuvre; ``start()`` begins a fresh one."""

    def __init__(
        self,
        codec: Codec,
        strategy: str = "ukf",
        timeout_factor: float = DEFAULT_TIMEOUT_FACTOR,
        recover_cycles: int = RECOVER_CYCLES,
    ) -> None:
        if strategy not in STRATEGIES:
            raise ConfigError(f"unknown strategy {strategy!r}; choose from {', '.join(STRATEGIES)}")
        self.codec = codec
        self.strategy = strategy
        self.timeout_factor = timeout_factor
        self.recover_cycles = recover_cycles
        self.core = make_core(strategy, codec)
        self.periods = Periods.from_db(codec.db)
        self.dt = self.periods.loop_s
        self.needed = (dbc.WHEEL_SPEED, dbc.LONG_ACCEL) + (
            (dbc.PLANT_TRUTH,) if strategy == "oracle" else ()
        )
        self.sup = Supervisor(codec, self.needed, timeout_factor)
        self.state = EcuStatusState.IDLE
        self.run_id: int | None = None
        self.lockstep = True
        self.runs_done = 0
        self.last_outcome = ""
        self._reset_run()

    # ------------------------------------------------------------------ run lifecycle
    def _reset_run(self) -> None:
        self.core.start()
        self.sup.reset()
        self.step = -1  # plant cycle of the newest sensor frame seen
        self.last_counter: int | None = None
        self.pending: _Pending | None = None
        self.cmd_counter = 0
        self.est_counter = 0
        self.mode = BrakeStatus.DRIVER_BRAKE  # or a FAILSAFE_* / RECOVERING state
        self.good_run = 0
        self.failsafe_events: list[dict[str, Any]] = []
        self.compute = LatencyStats()
        self.cycles = 0
        self.coasted = 0
        self.skipped = 0
        self.clock = ManoeuvreClock(self.lockstep, self.dt)
        self.t_last = 0.0  # manoeuvre time of the last cycle run
        self.truth: tuple[float, float] | None = None
        self._deferred: list[tuple[_Pending, float]] | None = None

    def start(self, run_id: int, lockstep: bool) -> None:
        self.lockstep = lockstep
        self._reset_run()
        self.run_id = run_id
        self.state = EcuStatusState.READY

    def end(self, how: str) -> dict[str, Any]:
        """Close the run; returns its report (supervision, timing, fail-safe, faults)."""
        self.state = EcuStatusState.IDLE
        self.runs_done += 1
        self.last_outcome = how
        return self.report()

    def report(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "strategy": self.strategy,
            "outcome": self.last_outcome,
            "cycles": self.cycles,
            "coasted_cycles": self.coasted,
            "skipped_cycles": self.skipped,
            "compute_us": self.compute.summary(),
            "deadline_misses": self.compute.count_above(self.dt),
            "supervision": self.sup.summary(),
            "timeout_factor": self.timeout_factor,
            "recover_cycles": self.recover_cycles,
            "failsafe_events": self.failsafe_events,
        }

    # ------------------------------------------------------------------ frames
    def status_frame(self) -> can.Message:
        return self.codec.encode(
            dbc.ECU_STATUS,
            {
                "EcuStatus_State": int(self.state),
                "EcuStatus_Strategy": STRATEGIES.index(self.strategy),
                "EcuStatus_RunId": self.run_id if self.run_id is not None else 0,
            },
        )

    def on_frame(self, frame: can.Message, now: float) -> list[can.Message]:
        """Handle one received frame at wall time ``now``; the frames to send in answer."""
        try:
            d = self.codec.decode(frame)
        except FrameDecodeError:
            d = None
        name = d.spec.name if d is not None else None
        if name is None:
            spec = self.codec.spec_for_id(frame.arbitration_id)
            name = spec.name if spec is not None else None
        if name == dbc.BENCH_CTRL and d is not None:
            return self._bench_ctrl(d.signals)
        if self.state == EcuStatusState.IDLE or name not in self.needed:
            return []
        ts = frame.timestamp if frame.timestamp else now
        out: list[can.Message] = []
        # a corrupted frame's counter is not trusted; it is counted, not used
        counter = d.counter if d is not None and d.crc_ok is not False else None
        known = False  # the frame belongs to the current, not yet run cycle
        if counter is not None:
            if self.last_counter is None:
                self.step = 0 if self.step < 0 else self.step + 1
                self.last_counter = counter
                known = True
            else:
                delta = counter_step(counter, self.last_counter)
                if 0 < delta <= 8:
                    out += self._flush(ts)  # the rest of the previous cycle never came
                    self.step += delta
                    self.last_counter = counter
                    known = True
                elif delta == 0:
                    # same cycle; a repeat after that cycle already ran is only counted
                    known = self.pending is not None and self.pending.counter == counter
        if self.step < 0:
            return out
        verdict = self.sup.on_frame(frame, self.clock.at(self.step, ts), d)
        self.state = EcuStatusState.RUNNING
        if not known or counter is None:
            return out
        p = self.pending
        if p is None:
            self.pending = p = _Pending(counter, self.step, ts)
        p.received.add(name)
        if verdict is not None and verdict.usable and d is not None:
            s = d.signals
            if name == dbc.WHEEL_SPEED:
                p.values["omega"] = float(s["WheelSpeed_Omega"])
            elif name == dbc.LONG_ACCEL:
                p.values["a"] = float(s["LongAccel_Ax"])
            elif name == dbc.PLANT_TRUTH:
                p.values["true_v_x"] = float(s["PlantTruth_Vx"])
                p.values["true_theta"] = float(s["PlantTruth_Theta"])
        if p.received.issuperset(self.needed):
            out += self._flush(ts)
        return out

    def on_idle(self, now: float) -> list[can.Message]:
        """Real time: run a cycle whose remaining frames are overdue (0.8 cycle), as it is.

        In lockstep an incomplete cycle runs when the next cycle's first frame arrives; a
        wall-clock timer there would make the result depend on scheduling.
        """
        p = self.pending
        if self.state != EcuStatusState.RUNNING or p is None or self.lockstep:
            return []
        if now - p.t_first > 0.8 * self.dt:
            return self._flush(now)
        return []

    def _bench_ctrl(self, s: dict[str, Any]) -> list[can.Message]:
        st, rid = int(s["BenchCtrl_State"]), int(s["BenchCtrl_RunId"])
        idle = self.state == EcuStatusState.IDLE
        if st == BenchState.WAITING_FOR_ECU and (rid != self.run_id or idle):
            if self.state == EcuStatusState.RUNNING:
                self.end("superseded")
            self.start(rid, bool(s["BenchCtrl_Lockstep"]))
            return [self.status_frame()]
        if st == BenchState.RUNNING and rid == self.run_id and self.state == EcuStatusState.READY:
            self.state = EcuStatusState.RUNNING
        elif st in (BenchState.FINISHED, BenchState.ABORTED) and rid == self.run_id and not idle:
            self.end("finished" if st == BenchState.FINISHED else "aborted by the plant")
            return [self.status_frame()]
        return []

    # ------------------------------------------------------------------ cycles
    def _flush(self, ts: float) -> list[can.Message]:
        p = self.pending
        if p is None:
            return []
        self.pending = None
        if self._deferred is not None:
            self._deferred.append((p, ts))
            return []
        return self._cycle(p, ts)

    def on_batch(self, frames: list[can.Message], now: float) -> list[can.Message]:
        """Real time, behind schedule: of the cycles in a backlog, run only the newest.

        An ECU that works through a backlog in order answers every cycle late and never
        catches up; like a real one, it uses the newest data. The cycles it skips coast on
        prediction, and ``skipped_cycles`` in the report counts them.
        """
        if len(frames) == 1 or self.lockstep:
            out: list[can.Message] = []
            for f in frames:
                out += self.on_frame(f, now)
            return out
        self._deferred = []
        out = []
        try:
            for f in frames:
                out += self.on_frame(f, now)
        finally:
            deferred, self._deferred = self._deferred, None
        if deferred:
            p, ts = deferred[-1]
            out += self._cycle(p, ts)
        return out

    def _cycle(self, p: _Pending, ts: float) -> list[can.Message]:
        t_start = time.perf_counter()
        t = self.clock.at(self.step, ts) if not self.lockstep else p.step * self.dt
        self.t_last = t
        # cycles between the last one run and this one got no frames at all: coast them
        gap = p.step - self.core.k
        if self.core.started and gap > 0:
            # cycles that got no frames at all coast on prediction, control unchanged. In real
            # time a late ECU catches up by jumping its clock instead: coasting every missed
            # cycle would cost more than it can afford and it would never catch up.
            coast = gap if self.lockstep else min(gap, MAX_RT_COAST)
            allow = self.mode == BrakeStatus.DRIVER_BRAKE
            for _ in range(coast):
                self.core.cycle(CycleInput(None, None, *(self.truth or (None, None))), allow)
            self.core.k = p.step
            self.skipped += gap
        self.sup.poll(t)
        sups = [self.sup[n] for n in (dbc.WHEEL_SPEED, dbc.LONG_ACCEL)]
        v = p.values
        have_y = "omega" in v and "a" in v
        if "true_v_x" in v:
            self.truth = (v["true_v_x"], v["true_theta"])
        if not self.core.started:
            if not have_y:
                return []
            self.core.k = p.step  # keep the ECU's manoeuvre clock on the plant's cycles
        self._update_mode(
            t,
            timed_out=any(s.timed_out for s in sups),
            invalid=any(s.state is not E2EState.VALID for s in sups),
        )
        allow_abs = self.mode == BrakeStatus.DRIVER_BRAKE
        inp = CycleInput(
            v.get("omega") if have_y else None,
            v.get("a") if have_y else None,
            *(self.truth or (None, None)),
        )
        out = self.core.cycle(inp, allow_abs)
        self.cycles += 1
        self.coasted += int(out.coasting)
        status = out.status if allow_abs else self.mode
        est_c = None
        if p.step % self.periods.estimate_every == 0:
            est_c = self.est_counter
            self.est_counter = (self.est_counter + 1) % 16
        frames = encode_outputs(self.codec, out, status, self.cmd_counter, p.counter, est_c)
        self.cmd_counter = (self.cmd_counter + 1) % 16
        self.compute.add(time.perf_counter() - t_start)
        return frames

    def _update_mode(self, t: float, timed_out: bool, invalid: bool) -> None:
        if timed_out or invalid:
            kind = BrakeStatus.FAILSAFE_TIMEOUT if timed_out else BrakeStatus.FAILSAFE_INVALID
            if self.mode in (BrakeStatus.DRIVER_BRAKE, BrakeStatus.RECOVERING):
                self.failsafe_events.append(
                    {"kind": kind.name.lower(), "t_start": round(t, 6), "t_end": None}
                )
            self.mode = kind
            self.good_run = 0
            return
        if self.mode == BrakeStatus.DRIVER_BRAKE:
            return
        self.good_run += 1
        if self.good_run >= self.recover_cycles:
            self.mode = BrakeStatus.DRIVER_BRAKE
            if self.failsafe_events:
                self.failsafe_events[-1]["t_end"] = round(t, 6)
        else:
            self.mode = BrakeStatus.RECOVERING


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
