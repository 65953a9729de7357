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

The ECU never dies on data. When the observer cannot run (it diverged, the wheel is too slow to
start it, the oracle has no truth yet, the core rejects its input), the ECU goes to the same
driver-demand pass-through with ``BrakeCmd_Status`` ERROR (observer trouble) or
FailSafeTimeout / FailSafeInvalid (missing or unusable data), records a fail-safe event with its
reason, and keeps answering every cycle. The observer re-initialises from the next valid
measurement of a rolling wheel (:func:`rolling_omega`), then recovers like the data does.
Non-finite or absurd receive timestamps are replaced by the session's own clock and counted.

An ECU serving a run is not taken over by another plant's announcement: while it runs, an
``ABS_BenchCtrl`` of another run id is counted and reported (``bus_conflicts``), and only a
run silent for ``STALE_RUN_S`` may be abandoned for a new one.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import can

from abs_bench import dbc
from abs_bench.codec import Codec
from abs_bench.errors import (
    AbsBenchError,
    BusError,
    ConfigError,
    DataError,
    FrameDecodeError,
    ObserverDivergedError,
)
from abs_bench.params import ObserverParams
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

from .core import CycleInput, CycleOutput, EcuCore

log = logging.getLogger(__name__)

RECOVER_CYCLES = 20
MAX_RT_COAST = 2  # real time: missed cycles coasted at most, the rest skipped (clock jumps)
#: A receive timestamp further than this from the session's ``now`` is not the frame's own.
MAX_STAMP_SKEW_S = 60.0
#: Larger times are absurd (year ~5100); it also keeps ``(t - t0) / cycle`` a sane integer.
MAX_TIME_S = 1e11
#: A running run whose plant has sent nothing for this long (of ``now``) may be abandoned for a
#: new announcement; longer than the plant's lockstep wait (2 s) so a slow plant keeps its ECU.
STALE_RUN_S = 3.0
RX_KINDS = (
    "bench_ctrl",
    "undecodable_bench_ctrl",
    "unknown_id",
    "not_consumed",
    "no_run",
    "before_first_counter",
    "supervised",
)


def rolling_omega(op: ObserverParams) -> float:
    """Lowest measured wheel speed [rad/s] the observer may be (re)started from.

    ``ConstrainedUKF.reset`` puts ``x = f*[omega, r*omega, ...]`` and ``P = P0`` (diagonal), so
    the sigma points (eq. 35) reach ``f*omega - sqrt(N+beta)*p0_omega`` and
    ``f*r*omega - sqrt(N+beta)*p0_vx``. Both must stay inside the box ``omega, v_x >= 0``
    (eq. 37): a clipped point no longer matches P-, ``P- - K P_y K^T`` turns indefinite and the
    filter dies within a few steps (it does below ~6.5-15 rad/s with sensor noise). With the
    default tuning this is ``sqrt(6)*max(2.0, 3.0/0.3)/1.1 = 22.3 rad/s`` (v_x = 6.7 m/s); a
    filter started above it survives braking to standstill.
    """
    spread = math.sqrt(len(op.p0_std) + op.beta)
    return spread * max(op.p0_std[0], op.p0_std[1] / op.vehicle.r_m) / op.init_factor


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
        self.omega_rolling = rolling_omega(self.core.op)
        self.state = EcuStatusState.IDLE
        self.run_id: int | None = None
        self.lockstep = True
        self.runs_done = 0
        self.last_outcome = ""
        self.now = 0.0  # the newest sane ``now``: stands in for a non-finite one
        # every frame ever given to on_frame, by what became of it (the sum is the frames)
        self.rx: dict[str, int] = dict.fromkeys(RX_KINDS, 0)
        self.unexpected_errors = 0  # caught by the last-resort guard, every run: a bug if > 0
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
        self.observer_losses: dict[str, int] = {}  # observer restarts needed, by cause
        self.stamps_replaced = 0  # receive timestamps non-finite or absurd: ``now`` used
        self.times_replaced = 0  # ``now`` arguments non-finite or absurd: the last sane used
        self.foreign_bench_ctrl = 0  # ABS_BenchCtrl of another run while this one runs
        self.foreign_run_ids: set[int] = set()
        self.t_seen = self.now  # ``now`` of the newest frame of this run
        self.last_out: CycleOutput | None = None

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
            "observer_restarts": dict(self.observer_losses),
            "omega_rolling_radps": round(self.omega_rolling, 3),
            "timestamps_replaced": self.stamps_replaced + self.times_replaced,
            "unexpected_errors_since_start": self.unexpected_errors,
            "frames_in_since_start": dict(self.rx),  # every run of this process so far
            "bus_conflicts": {
                "foreign_bench_ctrl_frames": self.foreign_bench_ctrl,
                "foreign_run_ids": sorted(self.foreign_run_ids),
            },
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
        """Handle one received frame at wall time ``now``; the frames to send in answer.

        Never raises on data: whatever a frame holds ends as a verdict, a count or fail-safe.
        """
        now = self._sane_now(now)
        try:
            return self._on_frame(frame, now)
        except BusError:
            raise
        except (AbsBenchError, ArithmeticError, ValueError, KeyError, TypeError) as e:
            return self._unexpected(e, "a received frame")

    def _unexpected(self, e: Exception, where: str) -> list[can.Message]:
        """Last resort: an error no check foresaw is logged and counted, never fatal."""
        self.unexpected_errors += 1
        log.error("ecu: run %s: %s raised %s: %s", self.run_id, where, type(e).__name__, e)
        self.pending = None
        self.core.started = False  # its state may be half-updated: restart it from data
        return []

    def _sane_now(self, now: float) -> float:
        if isinstance(now, int | float) and math.isfinite(now) and abs(now) < MAX_TIME_S:
            self.now = float(now)
        else:
            self.times_replaced += 1
        return self.now

    def _stamp(self, frame: can.Message, now: float) -> float:
        """The frame's receive time; ``now`` for an unset, non-finite or absurd stamp."""
        ts = frame.timestamp
        if not ts:
            return now
        if isinstance(ts, int | float) and abs(ts - now) <= MAX_STAMP_SKEW_S:
            return float(ts)  # NaN fails the comparison, inf is too far
        self.stamps_replaced += 1
        return now

    def _on_frame(self, frame: can.Message, now: float) -> list[can.Message]:
        try:
            d = self.codec.decode(frame)
        except FrameDecodeError:
            d = None
        name = d.spec.name if d is not None else None
        if name is None:
            spec = self.codec.spec_for_id(frame.arbitration_id)
            name = spec.name if spec is not None else None
        rx = self.rx
        if name == dbc.BENCH_CTRL:
            if d is None:
                rx["undecodable_bench_ctrl"] += 1
                return []
            rx["bench_ctrl"] += 1
            return self._bench_ctrl(d.signals, now)
        if name not in self.needed:
            rx["unknown_id" if name is None else "not_consumed"] += 1
            return []
        if self.state == EcuStatusState.IDLE:
            rx["no_run"] += 1
            return []
        self.t_seen = now
        ts = self._stamp(frame, now)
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
            rx["before_first_counter"] += 1  # a corrupted frame before any cycle: no clock yet
            return out
        rx["supervised"] += 1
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
            vals: tuple[tuple[str, str], ...] = ()
            if name == dbc.WHEEL_SPEED:
                vals = (("omega", "WheelSpeed_Omega"),)
            elif name == dbc.LONG_ACCEL:
                vals = (("a", "LongAccel_Ax"),)
            elif name == dbc.PLANT_TRUTH:
                vals = (("true_v_x", "PlantTruth_Vx"), ("true_theta", "PlantTruth_Theta"))
            got = {key: float(s[sig]) for key, sig in vals}
            if all(math.isfinite(x) for x in got.values()):  # a DBC integer always is
                p.values.update(got)
        if p.received.issuperset(self.needed):
            out += self._flush(ts)
        return out

    def on_idle(self, now: float) -> list[can.Message]:
        """Real time: run a cycle whose remaining frames are overdue (0.8 cycle), as it is.

        In lockstep an incomplete cycle runs when the next cycle's first frame arrives; a
        wall-clock timer there would make the result depend on scheduling.
        """
        now = self._sane_now(now)
        p = self.pending
        if self.state != EcuStatusState.RUNNING or p is None or self.lockstep:
            return []
        if now - p.t_first > 0.8 * self.dt:
            try:
                return self._flush(now)
            except (AbsBenchError, ArithmeticError, ValueError, KeyError, TypeError) as e:
                return self._unexpected(e, "an overdue cycle")
        return []

    def _bench_ctrl(self, s: dict[str, Any], now: float) -> list[can.Message]:
        st, rid = int(s["BenchCtrl_State"]), int(s["BenchCtrl_RunId"])
        idle = self.state == EcuStatusState.IDLE
        running = self.state == EcuStatusState.RUNNING
        if running and rid != self.run_id:
            # another plant on this bus: our run goes on; a plant gone silent may be replaced
            if not (st == BenchState.WAITING_FOR_ECU and now - self.t_seen > STALE_RUN_S):
                self._foreign_plant(rid, st)
                return []
            self.end(f"abandoned: the plant went silent, then run {rid} was announced")
            idle = True
        if st == BenchState.WAITING_FOR_ECU and (rid != self.run_id or idle):
            self.start(rid, bool(s["BenchCtrl_Lockstep"]))
            self.t_seen = now
            return [self.status_frame()]
        if rid == self.run_id:
            self.t_seen = now
        if st == BenchState.RUNNING and rid == self.run_id and self.state == EcuStatusState.READY:
            self.state = EcuStatusState.RUNNING
        elif st in (BenchState.FINISHED, BenchState.ABORTED) and rid == self.run_id and not idle:
            self.end("finished" if st == BenchState.FINISHED else "aborted by the plant")
            return [self.status_frame()]
        return []

    def _foreign_plant(self, rid: int, st: int) -> None:
        """Count an ``ABS_BenchCtrl`` of another run id while this run runs: a second plant."""
        self.foreign_bench_ctrl += 1
        if rid not in self.foreign_run_ids:
            self.foreign_run_ids.add(rid)
            try:
                state = BenchState(st).name
            except ValueError:
                state = f"state {st}"
            log.error(
                "ecu: run %s: a second plant on this bus announced run %d (%s) while this run "
                "is running; it is ignored, and this run goes on",
                self.run_id,
                rid,
                state,
            )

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
            try:
                out += self._cycle(p, ts)
            except (AbsBenchError, ArithmeticError, ValueError, KeyError, TypeError) as e:
                out += self._unexpected(e, "the newest cycle of a backlog")
        return out

    def _cycle(self, p: _Pending, ts: float) -> list[can.Message]:
        t_start = time.perf_counter()
        core = self.core
        t = self.clock.at(self.step, ts) if not self.lockstep else p.step * self.dt
        self.t_last = t
        # cycles between the last one run and this one got no frames at all: coast them
        gap = p.step - core.k
        blocked: tuple[BrakeStatus, str] | None = None
        if core.started and gap > 0:
            # cycles that got no frames at all coast on prediction, control unchanged. In real
            # time a late ECU catches up by jumping its clock instead: coasting every missed
            # cycle would cost more than it can afford and it would never catch up.
            coast = gap if self.lockstep else min(gap, MAX_RT_COAST)
            allow = self.mode == BrakeStatus.DRIVER_BRAKE
            for _ in range(coast):
                blocked = self._core_cycle(CycleInput(None, None, *(self.truth or ())), allow)
                if blocked is not None:
                    break  # the observer died coasting: this cycle passes through
            core.k = p.step
            self.skipped += gap
        self.sup.poll(t)
        sups = [self.sup[n] for n in self.needed]
        v = p.values
        have_y = "omega" in v and "a" in v
        if "true_v_x" in v:
            self.truth = (v["true_v_x"], v["true_theta"])
        if not core.started:
            core.k = p.step  # keep the ECU's manoeuvre clock on the plant's cycles
        blocked = blocked or self._observer_blocked(v, have_y)
        self._update_mode(
            t,
            timed_out=[s.name for s in sups if s.timed_out],
            invalid=[s for s in sups if s.state is not E2EState.VALID],
            blocked=blocked,
        )
        allow_abs = self.mode == BrakeStatus.DRIVER_BRAKE
        out: CycleOutput | None = None
        if blocked is None:
            inp = CycleInput(
                v.get("omega") if have_y else None,
                v.get("a") if have_y else None,
                *(self.truth or (None, None)),
            )
            fault = self._core_cycle(inp, allow_abs)
            if fault is None:
                out = self.last_out
            else:
                self._update_mode(t, [], [], fault)
        if out is None:
            out = self._pass_through(v.get("omega") if have_y else None)
        self.cycles += 1
        self.coasted += int(out.coasting)
        status = out.status if self.mode == BrakeStatus.DRIVER_BRAKE else self.mode
        est_c = None
        if p.step % self.periods.estimate_every == 0:
            est_c = self.est_counter
            self.est_counter = (self.est_counter + 1) % 16
        frames = encode_outputs(self.codec, out, status, self.cmd_counter, p.counter, est_c)
        self.cmd_counter = (self.cmd_counter + 1) % 16
        self.compute.add(time.perf_counter() - t_start)
        return frames

    # ------------------------------------------------------------------ observer trouble
    def _core_cycle(self, inp: CycleInput, allow_abs: bool) -> tuple[BrakeStatus, str] | None:
        """One ``EcuCore.cycle`` (output in ``last_out``); on failure why, and a restart due.

        The core may fail half-way (the UKF stepped, k not counted), so after any failure its
        clock is put back and the observer restarts from the next rolling measurement; the
        controller keeps its torque, so the pass-through stays rate-limited.
        """
        core = self.core
        k = core.k
        try:
            self.last_out = core.cycle(inp, allow_abs)
            return None
        except ObserverDivergedError as e:
            return self._lost("diverged", BrakeStatus.ERROR, f"observer diverged: {e}", k)
        except (DataError, ConfigError) as e:
            # run-time data the core refused (core.py raises ConfigError for some today)
            return self._lost("data_error", BrakeStatus.FAILSAFE_INVALID, f"data: {e}", k)
        except (ArithmeticError, ValueError) as e:  # numpy/linalg trouble: the observer's
            msg = f"observer failed: {type(e).__name__}: {e}"
            return self._lost("diverged", BrakeStatus.ERROR, msg, k)

    def _lost(
        self, cause: str, status: BrakeStatus, reason: str, k: int
    ) -> tuple[BrakeStatus, str]:
        self.core.k = k
        self.core.started = False
        self.observer_losses[cause] = self.observer_losses.get(cause, 0) + 1
        log.warning("ecu: run %s: %s; driver pass-through until it restarts", self.run_id, reason)
        return status, reason

    def _observer_blocked(
        self, v: dict[str, float], have_y: bool
    ) -> tuple[BrakeStatus, str] | None:
        """Why the core cannot run this cycle (status, reason), or None if it can."""
        if self.strategy == "oracle" and self.truth is None:
            return BrakeStatus.FAILSAFE_TIMEOUT, "no ABS_PlantTruth received yet (oracle)"
        if self.core.started:
            return None
        if not have_y:
            return BrakeStatus.FAILSAFE_TIMEOUT, "the observer waits for both sensor values"
        if not v["omega"] >= self.omega_rolling:
            return BrakeStatus.ERROR, (
                f"wheel not rolling (omega {v['omega']:.2f} < {self.omega_rolling:.2f} rad/s): "
                "the observer cannot start"
            )
        return None

    def _pass_through(self, omega: float | None) -> CycleOutput:
        """The driver's demand, rate-limited by the controller, while the observer is down."""
        core = self.core
        vp, op = core.op.vehicle, core.op
        prev = self.last_out
        if omega is None:
            omega = prev.omega_hat if prev is not None else 0.0
        v_guess = vp.r_m * omega  # what the observer would start from (free rolling)
        v_ctrl = prev.v_x_hat if prev is not None else v_guess  # only ends an ABS phase
        lambda_d = prev.lambda_d if prev is not None else 0.0
        ctrl = core.ctrl.step(core.t_s, omega, v_ctrl, lambda_d, allow_abs=False)
        core.last_torque = round(ctrl.torque_Nm / core.torque_lsb) * core.torque_lsb
        core.k += 1
        return CycleOutput(
            core.last_torque,
            False,
            BrakeStatus.DRIVER_BRAKE,
            v_guess,
            op.theta0,
            op.sigma0_0_per_m,
            0.0,
            lambda_d,
            True,
            omega,
            0.0,
            0.0,
        )

    def _update_mode(
        self,
        t: float,
        timed_out: list[str],
        invalid: list[Any],
        blocked: tuple[BrakeStatus, str] | None,
    ) -> None:
        if timed_out or invalid or blocked is not None:
            if timed_out:
                kind, reason = BrakeStatus.FAILSAFE_TIMEOUT, f"{', '.join(timed_out)} timed out"
            elif invalid:
                kind, reason = BrakeStatus.FAILSAFE_INVALID, _invalid_reason(invalid)
            else:
                assert blocked is not None
                kind, reason = blocked
            ev = self.failsafe_events
            entering = self.mode in (BrakeStatus.DRIVER_BRAKE, BrakeStatus.RECOVERING)
            # observer trouble and data trouble are separate episodes, each with its reason
            switching = kind != self.mode and BrakeStatus.ERROR in (kind, self.mode)
            if not entering and switching and ev and ev[-1]["t_end"] is None:
                ev[-1]["t_end"] = round(t, 6)
            if entering or switching:
                ev.append(
                    {
                        "kind": kind.name.lower(),
                        "reason": reason,
                        "t_start": round(t, 6),
                        "t_end": None,
                    }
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


def _invalid_reason(sups: list[Any]) -> str:
    parts = []
    for s in sups:
        last = s.last.outcome.value if s.last is not None else "no frame yet"
        parts.append(f"{s.name} {s.state.value} (last frame: {last})")
    return "; ".join(parts)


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
