"""Regression: a trace's plant-side frames into a fresh ECU session, its outputs compared.

The trace's plant-side frames (DBC sender ``Plant``) go, in the trace's order and on its own
timestamps, into a fresh ECU session with no bus. The ``ABS_BrakeCmd`` and ``ABS_EcuEstimate``
frames it produces are compared with the ones the trace recorded, frame by frame, matched by the
sensor cycle they answer. A lockstep trace must come back bit-exact from the same ECU build,
because in lockstep the ECU's clock is the plant's cycle count (the alive counters), not the
timestamps.

The session is anything that speaks frames as :class:`Session` says; the caller builds it
(``abs-bench replay`` builds ``ecu_app.session.EcuSession``), so this library knows no node.
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import can

from .. import dbc
from ..codec import Codec
from ..errors import FrameDecodeError
from ..protocol import strategy_of
from ..trace import TraceReader
from .compare import Tolerance, compare
from .keying import COMPARED, CycleTracker, FrameStream, sides


class Session(Protocol):
    """What a replay needs of an ECU session: frames in, frames out, time injected."""

    @property
    def state(self) -> int:
        """``EcuStatus_State``: 0 idle (no run), otherwise in a run."""

    @property
    def runs_done(self) -> int:
        """Runs finished so far."""

    def start(self, run_id: int, lockstep: bool) -> None:
        """Begin a run without a handshake."""

    def end(self, how: str) -> dict[str, Any]:
        """End the current run; its report."""

    def report(self) -> dict[str, Any]:
        """The report of the run finished last."""

    def on_frame(self, frame: can.Message, now: float) -> list[can.Message]:
        """One received frame at ``now`` [s]; the frames to send."""

    def on_idle(self, now: float) -> list[can.Message]:
        """Time passed until ``now`` [s] with no frame; the frames to send."""


SessionFactory = Callable[[Codec, str], Session]
"""``factory(codec, strategy)``: a fresh session, as the ECU node would build it."""


def detect_strategy(path: Path, codec: Codec) -> str | None:
    """The strategy the recorded ECU announced in its first ``ABS_EcuStatus``, if any."""
    sid = codec.spec(dbc.ECU_STATUS).frame_id
    for msg in TraceReader(path, codec):
        if msg.arbitration_id == sid:
            try:
                idx = int(codec.decode(msg).signals["EcuStatus_Strategy"])
            except FrameDecodeError:
                continue
            return strategy_of(idx)
    return None


@dataclass
class ReplayResult:
    """What a regression replay found; ``report`` is what report.json holds."""

    report: dict[str, Any]
    recorded: FrameStream
    replayed: FrameStream

    @property
    def diverged(self) -> bool:
        return bool(self.report["comparison"]["verdict"] == "diverged")


@dataclass
class _Feed:
    """The trace, frame by frame: plant frames to the session, ECU frames to the recording."""

    codec: Codec
    session: Session
    reader: TraceReader
    tracker: CycleTracker
    recorded: FrameStream
    replayed: FrameStream
    counts: Counter[str] = field(default_factory=Counter)
    bad_frames: list[str] = field(default_factory=list)
    ecu_reports: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.sides = sides(self.codec)
        self.ids = {self.codec.spec(n).frame_id: n for n in COMPARED}

    def run(self) -> None:
        for msg in self.reader:
            self.counts["frames"] += 1
            if msg.is_error_frame or msg.is_remote_frame:
                self.counts["error_or_remote_frames"] += 1
                continue
            side = self.sides.get(msg.arbitration_id)
            if side is None:
                self.counts["unknown_id_frames"] += 1
            elif side == "ECU":
                self._recorded(msg)
            else:
                self._plant(msg)

    def _recorded(self, msg: can.Message) -> None:
        if msg.arbitration_id in self.ids:
            self.recorded.add(msg, self.tracker.position(), self.reader.where())
        else:
            self.counts["ecu_status_frames"] += 1

    def _plant(self, msg: can.Message) -> None:
        self.counts["plant_frames_fed"] += 1
        spec = self.codec.spec_for_id(msg.arbitration_id)
        if spec is not None and len(msg.data) != spec.dlc:
            self.bad_frames.append(
                f"{self.reader.where()}: {spec.name} with {len(msg.data)} data bytes "
                f"where the DBC says {spec.dlc}"
            )
        self.tracker.feed(msg)
        ts = float(msg.timestamp)
        session = self.session
        if session.state == 0 and not self.tracker.handshake_seen and self.tracker.runs:
            session.start(0, lockstep=False)
            self.notes.append(
                "no ABS_BenchCtrl handshake in the trace: the replay started the run "
                "at the first sensor frame, on the frames' timestamps (real-time base)"
            )
        runs_before = session.runs_done
        out = session.on_idle(ts) + session.on_frame(msg, ts)
        if session.runs_done != runs_before:
            self.ecu_reports.append(session.report())
        for f in out:
            if f.arbitration_id in self.ids:
                f.timestamp = ts
                where = f"replay, answering {self.reader.where()}"
                self.replayed.add(f, self.tracker.position(), where)

    def finish(self, trace: Path) -> None:
        if self.counts["frames"] == 0:
            raise FrameDecodeError(f"{trace}: no CAN frames in this trace")
        if self.session.state != 0:
            self.ecu_reports.append(self.session.end("trace ended"))
        self.recorded.finish()
        self.replayed.finish()
        for r in self.tracker.runs:
            if r.lockstep is False:
                self.notes.append(
                    f"run {r.run_id} was recorded in real time: its ECU worked on arrival "
                    "times and backlogs, which a trace does not hold, so expect differences"
                )


def _strategy(trace: Path, strategy: str | None, codec: Codec) -> tuple[str, str]:
    """The strategy to replay with, and where it came from."""
    found = detect_strategy(trace, codec)
    source = (
        "--strategy"
        if strategy
        else ("the trace's ABS_EcuStatus" if found else "default (no ABS_EcuStatus in the trace)")
    )
    return strategy or found or "ukf", source


def replay(
    trace: Path,
    *,
    session_factory: SessionFactory,
    strategy: str | None = None,
    tolerance: Tolerance | None = None,
    timeout_factor: float = 3.0,
    codec: Codec | None = None,
) -> ReplayResult:
    """Feed the trace's plant-side frames to a fresh ECU session and compare its outputs.

    ``session_factory(codec, strategy)`` builds the ECU (``timeout_factor`` is the one it was
    built with, for the report); tests inject one with other parameters to check that a
    divergence is found.
    """
    codec = codec or Codec()
    tol = tolerance or Tolerance()
    trace = Path(trace)
    strategy, strategy_source = _strategy(trace, strategy, codec)
    session = session_factory(codec, strategy)
    dt = codec.spec(dbc.WHEEL_SPEED).cycle_s
    feed = _Feed(
        codec,
        session,
        TraceReader(trace, codec),
        CycleTracker(codec),
        FrameStream(codec),
        FrameStream(codec),
    )
    t_wall = time.perf_counter()
    feed.run()
    feed.finish(trace)
    run_ids = [r.run_id for r in feed.tracker.runs]
    comparison = compare(feed.recorded, feed.replayed, codec, tol, dt, run_ids)
    c = feed.counts
    report: dict[str, Any] = {
        "trace": str(trace),
        "format": feed.reader.format_name,
        "mode": "regression",
        "strategy": strategy,
        "strategy_source": strategy_source,
        "timeout_factor": timeout_factor,
        "frames_read": c["frames"],
        "plant_frames_fed": c["plant_frames_fed"],
        "ecu_status_frames_ignored": c["ecu_status_frames"],
        "unknown_id_frames": c["unknown_id_frames"],
        "error_or_remote_frames": c["error_or_remote_frames"],
        "frames_not_matching_dbc": len(feed.bad_frames),
        "frames_not_matching_dbc_examples": feed.bad_frames[:10],
        "undecodable_ecu_frames": feed.recorded.undecodable[:10],
        "runs": [dataclasses.asdict(r) for r in feed.tracker.runs],
        "notes": feed.notes,
        "comparison": comparison,
        "run_ids": run_ids,
        "ecu_reports": feed.ecu_reports,
        "replay_wall_s": round(time.perf_counter() - t_wall, 3),
    }
    return ReplayResult(report, feed.recorded, feed.replayed)
