"""Which run and sensor cycle each frame of a trace belongs to, and the ECU frames keyed so.

The plant side of a trace is followed the way the ECU session follows it (handshake, sensor
alive counters); an ECU frame is keyed by the sensor cycle it answers, so a recording and a
replay (or a bus's answers) can be compared frame by frame.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any, cast

import can

from .. import dbc
from ..codec import Codec
from ..errors import FrameDecodeError
from ..protocol import BenchState

#: The ECU messages compared. ``ABS_EcuStatus`` is left out: the ECU node sends it on a 100 ms
#: wall-clock timer, so its count and position in a trace say nothing about the ECU build.
COMPARED = (dbc.BRAKE_CMD, dbc.ECU_ESTIMATE)

Position = tuple[int, int | None, int | None]
"""``CycleTracker.position()``: (run index, newest unwrapped counter, the run's first one)."""


def sides(codec: Codec) -> dict[int, str]:
    """Frame ID -> its DBC sender ('Plant' or 'ECU')."""
    return {
        s.frame_id: ("ECU" if "ECU" in (s.msg.senders or []) else "Plant")
        for s in codec.specs.values()
    }


@dataclass
class RunInfo:
    """One manoeuvre in a trace: its handshake values and how many sensor cycles it had."""

    run_id: int | None
    lockstep: bool | None
    first_cycle_counter: int | None = None
    cycles: int = 0
    ended: bool = False


class CycleTracker:
    """Which run and which sensor cycle the plant side of a trace has reached.

    It follows the plant's frames the way the ECU session does: a new run on ``ABS_BenchCtrl``
    WaitingForEcu with a new run id, and one cycle per new sensor alive counter (a jump of up to
    8 counts is frames lost). The cycle is the unwrapped counter, so an ECU frame's
    ``BrakeCmd_EchoCounter`` names the latest cycle with that counter.
    """

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.runs: list[RunInfo] = []
        self.handshake_seen = False
        self.u: int | None = None  # unwrapped alive counter of the newest sensor cycle
        self._sensor_ids = {
            codec.spec(n).frame_id for n in (dbc.WHEEL_SPEED, dbc.LONG_ACCEL, dbc.PLANT_TRUTH)
        }
        self._bench_id = codec.spec(dbc.BENCH_CTRL).frame_id

    @property
    def run(self) -> int:
        return len(self.runs) - 1

    def position(self) -> Position:
        """(run index, unwrapped counter of the newest cycle, that of the run's first cycle)."""
        if not self.runs:
            return (-1, None, None)
        return (self.run, self.u, self.runs[-1].first_cycle_counter)

    def feed(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._bench_id:
            try:
                s = self.codec.decode(msg).signals
            except FrameDecodeError:
                return
            self.handshake_seen = True
            st, rid = int(s["BenchCtrl_State"]), int(s["BenchCtrl_RunId"])
            cur = self.runs[-1] if self.runs else None
            if st == BenchState.WAITING_FOR_ECU and (cur is None or cur.ended or rid != cur.run_id):
                self.runs.append(RunInfo(rid, bool(s["BenchCtrl_Lockstep"])))
                self.u = None
            elif (
                st in (BenchState.FINISHED, BenchState.ABORTED)
                and cur is not None
                and rid == cur.run_id
            ):
                cur.ended = True
            return
        if msg.arbitration_id not in self._sensor_ids:
            return
        try:
            d = self.codec.decode(msg)
        except FrameDecodeError:
            return
        if d.counter is None or d.crc_ok is False:
            return
        if not self.runs:
            if self.handshake_seen:
                return
            self.runs.append(RunInfo(None, None))  # no handshake: replay starts the run
        run = self.runs[-1]
        if run.ended:
            return
        if self.u is None:
            self.u = d.counter
            run.first_cycle_counter = d.counter
            run.cycles = 1
            return
        delta = (d.counter - self.u) % 16
        if 0 < delta <= 8:
            self.u += delta
            run.cycles += delta


@dataclass
class EcuFrame:
    """One decoded ECU frame, keyed by the run and sensor cycle it answers."""

    name: str
    run: int
    cycle: int
    occurrence: int
    timestamp: float
    where: str
    signals: dict[str, float]
    raw: dict[str, int]
    data: bytes
    crc_ok: bool | None

    @property
    def key(self) -> tuple[int, int, int, int]:
        return (self.run, self.cycle, COMPARED.index(self.name), self.occurrence)


class FrameStream:
    """ECU frames from one source (the recording, the replay, a bus's answers), keyed.

    A command is keyed by its echo counter, unwrapped along the stream: the cycle after the
    previous command's by the counter difference. This stays right however far the ECU lags
    behind the plant (on a loaded host, or a bus's answers). A run's first command, and one
    that would answer a cycle not sent yet, take the newest cycle with that counter instead.
    An estimate is sent just before the command of the same cycle
    (``ecu_app.session.encode_outputs``), so it takes the key of the next command.
    """

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.frames: dict[tuple[int, int, int, int], EcuFrame] = {}
        self.undecodable: list[str] = []
        self._occ: Counter[tuple[int, int, str]] = Counter()
        self._pending: list[tuple[can.Message, Position, str]] = []
        self._last: dict[int, tuple[int, int]] = {}  # run -> (cycle, echo) of its last command

    @staticmethod
    def _cycle(pos: Position, echo: int | None) -> int:
        _, u, u0 = pos
        if u is None or u0 is None:
            return -1
        if echo is None:
            return u - u0
        return u - ((u - echo) % 16) - u0

    def add(self, msg: can.Message, pos: Position, where: str) -> None:
        try:
            d = self.codec.decode(msg)
        except FrameDecodeError as e:
            self.undecodable.append(f"{where}: {e}")
            return
        name = d.spec.name
        if name not in COMPARED:
            return
        if name == dbc.ECU_ESTIMATE:
            self._pending.append((msg, pos, where))
            return
        echo = int(d.signals["BrakeCmd_EchoCounter"])
        cycle = self._cycle(pos, echo)
        last = self._last.get(pos[0])
        if last is not None and pos[1] is not None and pos[2] is not None:
            along = last[0] + (echo - last[1]) % 16
            if along <= pos[1] - pos[2]:
                cycle = along
        self._last[pos[0]] = (cycle, echo)
        for m, p, w in self._pending:
            same_run = p[0] == pos[0]
            self._put(m, p[0], cycle if same_run else self._cycle(p, None), w)
        self._pending.clear()
        self._put(msg, pos[0], cycle, where)

    def finish(self) -> None:
        """Key the estimates no command followed (the trace ended between the two)."""
        for m, p, w in self._pending:
            self._put(m, p[0], self._cycle(p, None), w)
        self._pending.clear()

    def _put(self, msg: can.Message, run: int, cycle: int, where: str) -> None:
        d = self.codec.decode(msg)
        spec = d.spec
        occ = self._occ[(run, cycle, spec.name)]
        self._occ[(run, cycle, spec.name)] += 1
        raw = cast(
            dict[str, Any], spec.msg.decode(bytes(msg.data), decode_choices=False, scaling=False)
        )
        f = EcuFrame(
            spec.name,
            run,
            cycle,
            occ,
            float(msg.timestamp),
            where,
            {k: float(v) for k, v in d.signals.items()},
            {k: int(v) for k, v in raw.items()},
            bytes(msg.data),
            d.crc_ok,
        )
        self.frames[f.key] = f

    def count(self, name: str) -> int:
        return sum(1 for f in self.frames.values() if f.name == name)


def positions(frames: list[can.Message], codec: Codec) -> list[Position]:
    """CycleTracker.position() after each of ``frames``."""
    t = CycleTracker(codec)
    out = []
    for m in frames:
        t.feed(m)
        out.append(t.position())
    return out
