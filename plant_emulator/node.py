"""The plant emulator on a CAN bus: handshake, lockstep or real-time loop, run folder.

The bus and the clock are injected; the physics is ``PlantCore``. Lockstep advances to step
k+1 only when the command answering step k has arrived (or a timeout passed), so a run is
deterministic. Real time ticks on absolute 1 ms deadlines and uses the newest command, as a
hardware rig would, counting the ticks whose answer was late or missing.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import random
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import can
import numpy as np
from tqdm import tqdm

from abs_bench import __version__, dbc, metrics
from abs_bench.bus import ResolvedBus, recv_frame, send_frame
from abs_bench.codec import Codec
from abs_bench.errors import BusError, BusTimeoutError, FrameDecodeError
from abs_bench.faults import FaultInjector
from abs_bench.scenario import Scenario
from abs_bench.supervision import DEFAULT_TIMEOUT_FACTOR, Outcome, Supervisor
from abs_bench.timing import BusLoadMeter, LatencyStats, bus_load_report
from abs_bench.trace import TraceRecorder

from .core import TRUTH_COLUMNS, PlantCore

log = logging.getLogger(__name__)

EST_COLUMNS = (
    "est_fresh",
    "vx_hat_mps",
    "theta_hat",
    "sigma0_hat_per_m",
    "slip_hat",
    "lambda_d",
    "est_coasting",
    "abs_active",
    "ecu_status",
)


@dataclass
class PlantOptions:
    mode: str = "realtime"
    wait_ecu_s: float = 30.0
    lockstep_timeout_s: float = 2.0  # wall; generous, a loaded machine can stall a process
    timeout_factor: float = DEFAULT_TIMEOUT_FACTOR
    progress: bool = True
    run_id: int | None = None
    extra_logs: tuple[Path, ...] = ()


@dataclass
class _Cmd:
    torque: float = 0.0
    abs_active: int = 0
    status: int = 0
    echo: int = -1
    k_received: int = -1


@dataclass
class _Timing:
    rtt: LatencyStats = field(default_factory=LatencyStats)
    late: int = 0
    missing: int = 0
    fallback_cycles: int = 0
    fallback_events: list[dict[str, float | None]] = field(default_factory=list)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.9g}"
    return str(v)


class PlantNode:
    """Runs one manoeuvre of ``scenario`` against whatever ECU answers on ``bus``."""

    def __init__(
        self,
        bus: can.BusABC,
        resolved: ResolvedBus,
        scenario: Scenario,
        out_dir: Path,
        options: PlantOptions | None = None,
        codec: Codec | None = None,
        clock: Callable[[], float] = time.perf_counter,
        wall: Callable[[], float] = time.time,
        stream: TextIO = sys.stderr,
        faults: FaultInjector | None = None,
    ) -> None:
        self.bus = bus
        self.resolved = resolved
        self.scn = scenario
        self.out = out_dir
        self.opt = options or PlantOptions()
        self.codec = codec or Codec()
        self.clock = clock
        self.wall = wall
        self.stream = stream
        self.dt = self.codec.spec(dbc.WHEEL_SPEED).cycle_s  # the loop period is the DBC's
        self.core = PlantCore(scenario, dt_s=self.dt)
        self.own_ids = {
            s.frame_id for s in self.codec.specs.values() if "Plant" in (s.msg.senders or [])
        }
        self.run_id = self.opt.run_id if self.opt.run_id is not None else random.randrange(256)
        self.cmd = _Cmd()
        self.timing = _Timing()
        self.ecu_ready = False
        self.ecu_strategy: str | None = None
        self.est: dict[str, float] = {}
        self.est_fresh = False
        self.send_time: dict[int, float] = {}
        self.trace: TraceRecorder | None = None
        self.frames_rx = 0
        self.decode_errors = 0
        self.error_frames = 0
        self.faults = faults
        self.sup = Supervisor(self.codec, [dbc.BRAKE_CMD], self.opt.timeout_factor)
        self.load = BusLoadMeter(resolved.bitrate)
        self.t0_epoch: float | None = None
        self.running = False
        self._bar: tqdm | None = None
        self._next_line = 0.0

    def now_s(self, epoch: float | None = None) -> float:
        """Manoeuvre time: simulated in lockstep, wall clock (frame timestamps) in real time."""
        if self.opt.mode == "lockstep" or self.t0_epoch is None:
            return self.core.t_s
        return (epoch if epoch else self.wall()) - self.t0_epoch

    def _meter(self, msg: can.Message) -> None:
        if self.running:
            t = self.core.t_s if self.opt.mode == "lockstep" else msg.timestamp
            self.load.add(msg, timestamp=t)

    # ------------------------------------------------------------------ bus edge
    def _send(self, name: str, signals: dict[str, Any], counter: int | None = None) -> bool:
        """Encode and send; False when fault injection dropped or held the frame back."""
        msg: can.Message | None = self.codec.encode(
            name, signals, counter=counter, timestamp=self.wall()
        )
        if self.faults is not None and self.running:
            assert msg is not None
            msg = self.faults.apply(name, msg, self.core.t_s)
        if msg is None:
            return False
        self._put(msg)
        return True

    def _put(self, msg: can.Message) -> None:
        msg.timestamp = self.wall()
        send_frame(self.bus, self.resolved, msg)
        if self.trace is not None:
            self.trace.log(msg, is_rx=False)
        self._meter(msg)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.error_frames += 1
            if self.trace is not None:
                self.trace.log(msg)
            return
        if msg.arbitration_id in self.own_ids:
            return  # our own frames come back on udp_multicast; they are logged at send
        self.frames_rx += 1
        if self.trace is not None:
            self.trace.log(msg)
        self._meter(msg)
        try:
            d = self.codec.decode(msg)
        except FrameDecodeError as e:
            self.decode_errors += 1
            log.debug("ignored frame: %s", e)
            return
        name, s = d.spec.name, d.signals
        if name == dbc.BRAKE_CMD:
            if not self.running:
                return
            verdict = self.sup.on_frame(msg, self.now_s(msg.timestamp), d)
            if verdict is None or verdict.outcome not in (Outcome.OK, Outcome.LOST):
                return
            echo = int(s["BrakeCmd_EchoCounter"])
            # a frame that passed its checks has a round trip even while the E2E state
            # recovers. The echo is 4 bits: the cycle answered is the latest one with that
            # counter, so an ECU lagging by 16 cycles or more reads as 16 cycles less late.
            k_now = self.core.k
            t_sent = self.send_time.pop(k_now - (k_now - echo) % 16, None)
            if t_sent is not None:
                self.timing.rtt.add(self.clock() - t_sent)
            if not verdict.usable:
                return  # E2E state not VALID yet: do not act on it
            self.cmd = _Cmd(
                float(s["BrakeCmd_Torque"]),
                int(s["BrakeCmd_AbsActive"]),
                int(s["BrakeCmd_Status"]),
                echo,
                self.core.k,
            )
        elif name == dbc.ECU_ESTIMATE:
            self.est = {
                "vx_hat_mps": float(s["EcuEstimate_VxHat"]),
                "theta_hat": float(s["EcuEstimate_ThetaHat"]),
                "sigma0_hat_per_m": float(s["EcuEstimate_Sigma0Hat"]),
                "slip_hat": float(s["EcuEstimate_Slip"]),
                "lambda_d": float(s["EcuEstimate_LambdaD"]),
                "est_coasting": float(s["EcuEstimate_Coasting"]),
            }
            self.est_fresh = True
        elif (
            name == dbc.ECU_STATUS
            and int(s["EcuStatus_RunId"]) == self.run_id
            and int(s["EcuStatus_State"]) >= 1
        ):
            self.ecu_ready = True
            idx = int(s["EcuStatus_Strategy"])
            self.ecu_strategy = dbc.STRATEGIES[idx] if idx < len(dbc.STRATEGIES) else None

    def _recv_until(self, deadline: float, stop: Callable[[], bool] | None = None) -> None:
        while True:
            if stop is not None and stop():
                return
            remaining = deadline - self.clock()
            # with no time left, still take what is already queued, without blocking
            msg = recv_frame(self.bus, self.resolved, max(remaining, 0.0))
            if msg is None:
                return
            self._handle(msg)

    def _bench_ctrl(self, state: int, step: int = 0) -> None:
        self._send(
            dbc.BENCH_CTRL,
            {
                "BenchCtrl_State": state,
                "BenchCtrl_Lockstep": int(self.opt.mode == "lockstep"),
                "BenchCtrl_RunId": self.run_id,
                "BenchCtrl_Step": step % 65536,
            },
        )

    # ------------------------------------------------------------------ handshake
    def wait_for_ecu(self) -> None:
        self._say(
            f"plant: waiting up to {self.opt.wait_ecu_s:.0f} s for an ECU "
            f"(run {self.run_id}; start `abs-bench ecu` with the same bus options)"
        )
        t_end = self.clock() + self.opt.wait_ecu_s
        while not self.ecu_ready:
            if self.clock() >= t_end:
                self._bench_ctrl(4)
                raise BusTimeoutError(
                    f"no ECU answered within {self.opt.wait_ecu_s:.0f} s on "
                    f"{self.resolved.interface} {self.resolved.channel}"
                )
            self._bench_ctrl(1)
            self._recv_until(self.clock() + 0.1, stop=lambda: self.ecu_ready)
        self._say(f"plant: ECU ready, strategy {self.ecu_strategy}")

    # ------------------------------------------------------------------ main loop
    def run(self) -> dict[str, Any]:
        self.out.mkdir(parents=True, exist_ok=True)
        label = self.resolved.channel if self.resolved.interface == "socketcan" else "vcan0"
        self.trace = TraceRecorder([self.out / "trace.log", *self.opt.extra_logs], label=label)
        truth_f = open(self.out / "truth.csv", "w", newline="", encoding="utf-8")  # noqa: SIM115
        writer = csv.writer(truth_f, lineterminator="\n")
        writer.writerow((*TRUTH_COLUMNS, *EST_COLUMNS))
        rows: list[tuple[Any, ...]] = []
        t_start_wall = self.wall()
        aborted: str | None = None
        wall_s = math.nan
        try:
            self.wait_for_ecu()
            send_truth = self.ecu_strategy == "oracle"
            self._bench_ctrl(2)
            lockstep = self.opt.mode == "lockstep"
            self.running = True
            t0 = self.clock()
            self.t0_epoch = self.wall()
            self.sup.arm(0.0)
            next_progress = 0.0
            self._next_line = 0.0
            if self.opt.progress and self.stream.isatty():
                self._bar = tqdm(
                    total=round(self.scn.v0_mps - self.scn.stop_speed_mps, 2),
                    unit="m/s",
                    desc="braking",
                    file=self.stream,
                    bar_format="{desc} {bar} {n:.1f}/{total:.1f} m/s shed{postfix}",
                    # a pty may report 0 columns, which makes tqdm print nothing at all
                    ncols=max(shutil.get_terminal_size().columns, 80),
                )
            core = self.core
            cmd_sup = self.sup[dbc.BRAKE_CMD]
            while not core.finished:
                k = core.k
                c = k % 16
                meas = core.sense()
                self.send_time[k] = self.clock()
                self.send_time.pop(k - 64, None)
                # sensor frames; the ECU can answer at once only a cycle whose frames all went out
                sent = self._send(dbc.LONG_ACCEL, {"LongAccel_Ax": meas.a_mps2}, counter=c)
                if send_truth:
                    sent &= self._send(
                        dbc.PLANT_TRUTH,
                        {"PlantTruth_Vx": core.state.v_x, "PlantTruth_Theta": core.road.theta},
                        counter=c,
                    )
                sent &= self._send(
                    dbc.WHEEL_SPEED, {"WheelSpeed_Omega": meas.omega_radps}, counter=c
                )
                if self.faults is not None:
                    for held in self.faults.due(core.t_s):
                        self._put(held)
                if k % 100 == 0 and k:
                    self._bench_ctrl(2, k)

                def answered(c: int = c, k: int = k) -> bool:
                    return self.cmd.echo == c and self.cmd.k_received >= k

                if lockstep:
                    # wait for the answer unless none can come: frames lost, or ECU silent
                    # (then pace at real time, so a live ECU is not flooded into a backlog)
                    if sent and not cmd_sup.timed_out:
                        self._recv_until(self.clock() + self.opt.lockstep_timeout_s, answered)
                    else:
                        self._recv_until(self.clock() + self.dt, answered)
                else:
                    self._recv_until(t0 + (k + 1) * self.dt)
                if not answered():
                    if self.cmd.k_received == k:
                        self.timing.late += 1  # an older cycle's answer came instead
                    else:
                        self.timing.missing += 1
                t_now = core.t_s if lockstep else self.now_s()
                self.sup.poll(t_now)
                driver = core.driver_demand_next()
                if cmd_sup.timed_out or self.cmd.k_received < 0:
                    request, source = driver, "driver_fallback"
                    self.timing.fallback_cycles += 1
                    if not self.timing.fallback_events or (
                        self.timing.fallback_events[-1]["t_end"] is not None
                    ):
                        self.timing.fallback_events.append(
                            {"t_start": round(core.t_s, 6), "t_end": None}
                        )
                else:
                    request, source = min(driver, self.cmd.torque), "ecu"
                    ev = self.timing.fallback_events
                    if ev and ev[-1]["t_end"] is None:
                        ev[-1]["t_end"] = round(core.t_s, 6)
                row = (
                    *core.truth_row(self.cmd.torque, driver, source),
                    int(self.est_fresh),
                    *(self.est.get(c, math.nan) for c in EST_COLUMNS[1:7]),
                    self.cmd.abs_active,
                    self.cmd.status,
                )
                self.est_fresh = False
                rows.append(row)
                writer.writerow([_fmt(v) for v in row])
                if k % 200 == 0:
                    truth_f.flush()
                core.advance(request)
                if self.opt.progress and core.t_s >= next_progress:
                    next_progress += 0.05
                    self._progress()
            # the final state (v_x below the stop speed) closes the record
            final = (
                *core.truth_row(self.cmd.torque, core.driver_demand_next(), "end"),
                int(self.est_fresh),
                *(self.est.get(c, math.nan) for c in EST_COLUMNS[1:7]),
                self.cmd.abs_active,
                self.cmd.status,
            )
            rows.append(final)
            writer.writerow([_fmt(v) for v in final])
            self.running = False
            self._bench_ctrl(3, core.k)
            self._bench_ctrl(3, core.k)
            wall_s = self.clock() - t0
        except KeyboardInterrupt:
            aborted = "interrupted"
            self._try_abort()
        except BusError as e:
            aborted = str(e)
            self._say(f"plant: {e}; the trace and summary are kept")
            self._try_abort()
            raise
        finally:
            self.running = False
            if self._bar is not None:
                self._bar.close()
            truth_f.close()
            if self.trace is not None:
                self.trace.close()
            summary = self._summary(rows, wall_s, t_start_wall, aborted)
            write_summary(self.out, summary)
        return summary

    def _try_abort(self) -> None:
        with contextlib.suppress(Exception):  # best effort on the way out
            self._bench_ctrl(4, self.core.k)

    # ------------------------------------------------------------------ reporting
    def _say(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def _progress(self) -> None:
        """A live bar on a terminal (tqdm), plain lines twice per simulated second otherwise."""
        s = self.core.state
        lam = (s.v_x - self.core.vp.r_m * s.omega) / max(s.v_x, 0.1)
        state = "ABS" if self.cmd.abs_active else "driver"
        if self._bar is not None:
            self._bar.n = round(self.scn.v0_mps - s.v_x, 2)
            self._bar.set_postfix_str(
                f"t={self.core.t_s:5.2f} s v_x={s.v_x:5.2f} m/s slip={lam:5.3f} {state}",
                refresh=True,
            )
        elif self.core.t_s >= self._next_line:
            self._next_line += 0.5
            self._say(
                f"plant: t={self.core.t_s:5.2f} s  v_x={s.v_x:6.2f} m/s  slip={lam:5.3f}  {state}"
            )

    def _summary(
        self, rows: list[tuple[Any, ...]], wall_s: float, t_start_wall: float, aborted: str | None
    ) -> dict[str, Any]:
        col = {n: i for i, n in enumerate((*TRUTH_COLUMNS, *EST_COLUMNS))}
        res: dict[str, Any] = {
            "scenario": self.scn.name,
            "mode": self.opt.mode,
            "strategy": self.ecu_strategy,
            "interface": self.resolved.interface,
            "channel": self.resolved.channel,
            "bitrate": self.resolved.bitrate,
            "seed": self.scn.seed,
            "run_id": self.run_id,
            "aborted": aborted,
        }
        m: dict[str, Any] = {}
        if rows:
            arr = np.array([r[: col["cmd_source"]] for r in rows], dtype=float)
            fresh = np.array([r[col["est_fresh"]] for r in rows], dtype=bool)
            est = np.array(
                [
                    [r[col["vx_hat_mps"]], r[col["theta_hat"]], r[col["sigma0_hat_per_m"]]]
                    for r in rows
                ],
                dtype=float,
            )
            t = arr[:, col["t_s"]]
            rm = metrics.compute(
                t,
                arr[:, col["v_x_mps"]],
                arr[:, col["distance_m"]],
                arr[:, col["slip"]],
                arr[:, col["theta"]],
                self.scn.sigma0,
                t[fresh],
                est[fresh, 0],
                est[fresh, 1],
                est[fresh, 2],
                [st.t_s for st in self.scn.theta_steps],
                self.scn.stop_speed_mps,
            )
            m = rm.to_dict()
        res.update(m)
        cycles = len(rows)
        tm = self.timing
        res.update(
            {
                "cycles": cycles,
                "late_commands": tm.late + tm.missing,
                "missing_commands": tm.missing,
                "late_command_share": (tm.late + tm.missing) / cycles if cycles else None,
                "fallback_cycles": tm.fallback_cycles,
                "wall_time_s": None if not math.isfinite(wall_s) else round(wall_s, 3),
                "realtime_factor": (
                    round(cycles * self.dt / wall_s, 3)
                    if math.isfinite(wall_s) and wall_s > 0
                    else None
                ),
                "timing": {
                    "plant": {
                        "rtt_us": tm.rtt.summary(),
                        "deadline_misses": tm.late + tm.missing,
                        "late": tm.late,
                        "missing": tm.missing,
                        "fallback_cycles": tm.fallback_cycles,
                        "fallback_events": tm.fallback_events,
                        "supervision": self.sup.summary(),
                        "timeout_factor": self.opt.timeout_factor,
                    },
                    "bus_load": bus_load_report(
                        self.load,
                        dbc.predicted_bus_load(
                            self.codec.db, self.resolved.bitrate, self.ecu_strategy or "ukf"
                        ),
                    ),
                    "bus_load_time_base": "simulated" if self.opt.mode == "lockstep" else "wall",
                },
                "faults": {"plant": self.faults.summary() if self.faults else None},
                "frames_received": self.frames_rx,
                "error_frames": self.error_frames,
                "decode_errors": self.decode_errors,
                "started_at_unix": round(t_start_wall, 3),
                "software": {"abs_bench": __version__, "python-can": can.__version__},
                "scenario_definition": self.scn.to_dict(),
            }
        )
        return res


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    """Write summary.json atomically, so a crash never leaves half a file."""
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    tmp.replace(out / "summary.json")
