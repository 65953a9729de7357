"""``abs-bench replay``: a recorded trace against a fresh ECU in process, or onto a bus.

Regression (``replay TRACE``): the trace's plant-side frames (DBC sender ``Plant``) go, in the
trace's order and on its own timestamps, into a fresh ``ecu_app.session.EcuSession`` with no bus.
The ``ABS_BrakeCmd`` and ``ABS_EcuEstimate`` frames it produces are compared with the ones the
trace recorded, frame by frame, matched by the sensor cycle they answer. A lockstep trace must
come back bit-exact from the same ECU build, because in lockstep the ECU's clock is the plant's
cycle count (the alive counters), not the timestamps.

Stimulation (``replay TRACE --onto-bus``): the same plant-side frames go onto a bus with their
recorded timing (python-can's ``MessageSync``), and whatever other nodes send back is recorded,
so a real ECU on a bench can be driven by yesterday's plant traffic.

Any format python-can reads is accepted, chosen by suffix as ``can.LogReader`` does. Text
formats are read through a line counter, so a garbled line is reported as ``file:line``;
candump ``.log`` lines are also checked strictly, because python-can's reader silently accepts
some broken lines (an odd number of hex digits, for one).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import gzip
import json
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, cast

import can
from can.io import MESSAGE_READERS
from can.io.generic import MessageReader

from . import dbc
from .codec import Codec, MessageSpec
from .errors import AbsBenchError, BusError, ConfigError, FrameDecodeError

if TYPE_CHECKING:
    from ecu_app.session import EcuSession

#: Exit code of ``replay`` when the ECU's frames differ from the recording beyond the tolerance
#: (1 stays ``error: ...``, 2 is argparse's usage error).
EXIT_DIVERGED = 3

#: The ECU messages compared. ``ABS_EcuStatus`` is left out: the ECU node sends it on a 100 ms
#: wall-clock timer, so its count and position in a trace say nothing about the ECU build.
COMPARED = (dbc.BRAKE_CMD, dbc.ECU_ESTIMATE)

#: Why the CRC signals are not compared on their own. Counters *are* compared, exactly: in
#: lockstep they are a deterministic part of the ECU's output, and a counter that drifts means
#: the ECU sent a different number of frames.
CRC_NOTE = (
    "E2E profile 2 CRC8: a function of the frame's other bytes and the counter's data ID, so it "
    "differs exactly when another signal of the frame does; as a number its difference means "
    "nothing and no tolerance applies to it. Recorded frames with a wrong CRC are counted."
)

# python-can's readers of text and of binary files; they take an open file as well as a path
# (the class hierarchy that says so is only in recent python-can versions)
TEXT_FORMATS = (".log", ".asc", ".csv", ".trc")
BINARY_FORMATS = (".blf", ".mf4")

_CANDUMP_LINE = re.compile(
    r"\((?P<ts>\d+\.\d+)\)\s+(?P<iface>\S+)\s+(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    r"#(?P<data>R\d*|#[0-9A-Fa-f][0-9A-Fa-f]*|[0-9A-Fa-f]*)(?:\s+[RrTt])?"
)


# ---------------------------------------------------------------------------- reading traces
class _Lines:
    """A text file seen line by line, so that an error can name its line.

    python-can's text readers iterate their file object; this one counts what they took. For
    candump files it also checks each line, since ``CanutilsLogReader`` parses some garbage
    without complaint (``123#ABC`` becomes two bytes).
    """

    def __init__(self, f: IO[str], path: Path, strict_candump: bool) -> None:
        self._f = f
        self.path = path
        self.strict = strict_candump
        self.lineno = 0
        self.line = ""
        self.unterminated = False

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        try:
            line = next(self._f)
        except UnicodeDecodeError as e:
            raise FrameDecodeError(
                f"{self.path}:{self.lineno + 1}: not a text trace line ({e})"
            ) from e
        self.lineno += 1
        self.line = line
        self.unterminated = not line.endswith("\n")
        if self.strict:
            text = line.strip()
            if text and not _candump_ok(text):
                raise FrameDecodeError(
                    f"{self.path}:{self.lineno}: not a candump log line "
                    f"(expected '(SECONDS.FRACTION) IFACE ID#DATA'): {_clip(text)!r}"
                )
        return line

    def close(self) -> None:
        self._f.close()

    @property
    def closed(self) -> bool:
        return bool(self._f.closed)


def _candump_ok(text: str) -> bool:
    m = _CANDUMP_LINE.fullmatch(text)
    if m is None:
        return False
    data = m.group("data")
    if data.startswith("R"):
        return True
    hexdata = data[2:] if data.startswith("#") else data
    return len(hexdata) % 2 == 0 and len(hexdata) <= (128 if data.startswith("#") else 16)


def _clip(text: str, n: int = 80) -> str:
    return text if len(text) <= n else text[:n] + "..."


class TraceReader:
    """Frames of a trace file with where each came from (``file:line`` or ``file: frame N``)."""

    def __init__(self, path: Path, codec: Codec | None = None) -> None:
        self.path = Path(path)
        self.codec = codec
        if not self.path.is_file():
            raise ConfigError(f"trace not found: {self.path}")
        suffixes = [s.lower() for s in self.path.suffixes]
        self.gz = bool(suffixes) and suffixes[-1] == ".gz"
        self.suffix = (suffixes[-2] if len(suffixes) >= 2 else "") if self.gz else (
            suffixes[-1] if suffixes else "")
        cls = MESSAGE_READERS.get(self.suffix)
        if cls is None:
            raise ConfigError(
                f"{self.path}: unknown trace format {self.suffix or '(no suffix)'!r}; python-can "
                f"reads {', '.join(sorted(MESSAGE_READERS))} (optionally .gz)"
            )
        self.reader_cls = cls
        self.lines: _Lines | None = None
        self.count = 0

    @property
    def format_name(self) -> str:
        gz = ".gz" if self.gz else ""
        return f"{self.suffix.lstrip('.')}{gz}, python-can {self.reader_cls.__name__}"

    def where(self) -> str:
        """The location of the frame last read."""
        if self.lines is not None:
            return f"{self.path}:{self.lines.lineno}"
        return f"{self.path}: frame {self.count}"

    def _open(self) -> MessageReader:
        cls = self.reader_cls
        try:
            if self.suffix in TEXT_FORMATS:
                f: IO[str] = (
                    gzip.open(self.path, "rt", encoding="utf-8")  # noqa: SIM115
                    if self.gz
                    else open(self.path, encoding="utf-8")  # noqa: SIM115
                )
                self.lines = _Lines(f, self.path, strict_candump=self.suffix == ".log")
                return cls(file=cast(Any, self.lines))
            if self.suffix in BINARY_FORMATS and self.gz:
                return cls(file=cast(Any, gzip.open(self.path, "rb")))  # noqa: SIM115
            return cls(file=str(self.path))
        except AbsBenchError:
            raise
        except Exception as e:  # python-can raises many types for a file it cannot open
            raise FrameDecodeError(f"{self.path}: cannot read this trace: {e}") from e

    def __iter__(self) -> Iterator[can.Message]:
        reader = self._open()
        it = iter(reader)
        try:
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    return
                except AbsBenchError:
                    raise
                except Exception as e:  # garbage makes python-can raise ValueError, IndexError...
                    line = f": {_clip(self.lines.line.strip())!r}" if self.lines else ""
                    where = (f"{self.path}:{self.lines.lineno}" if self.lines
                             else f"{self.path}: frame {self.count + 1}")
                    raise FrameDecodeError(
                        f"{where}: cannot parse this trace entry ({type(e).__name__}: {e}){line}"
                    ) from e
                self.count += 1
                if self.lines is not None and self.lines.unterminated:
                    self._check_last_line(msg)
                yield msg
        finally:
            reader.stop()

    def _check_last_line(self, msg: can.Message) -> None:
        """A last line without its newline that disagrees with the DBC was cut off mid-write."""
        spec = self.codec.spec_for_id(msg.arbitration_id) if self.codec else None
        if spec is not None and not msg.is_remote_frame and len(msg.data) != spec.dlc:
            assert self.lines is not None
            raise FrameDecodeError(
                f"{self.where()}: truncated last line (no newline, {len(msg.data)} data bytes "
                f"where {spec.name} has {spec.dlc}): {_clip(self.lines.line.strip())!r}"
            )


# ---------------------------------------------------------------------------- cycle keys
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
        self._sensor_ids = {codec.spec(n).frame_id
                            for n in (dbc.WHEEL_SPEED, dbc.LONG_ACCEL, dbc.PLANT_TRUTH)}
        self._bench_id = codec.spec(dbc.BENCH_CTRL).frame_id

    @property
    def run(self) -> int:
        return len(self.runs) - 1

    def position(self) -> tuple[int, int | None, int | None]:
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
            if st == 1 and (cur is None or cur.ended or rid != cur.run_id):
                self.runs.append(RunInfo(rid, bool(s["BenchCtrl_Lockstep"])))
                self.u = None
            elif st in (3, 4) and cur is not None and rid == cur.run_id:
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
        self._pending: list[tuple[can.Message, tuple[int, int | None, int | None], str]] = []
        self._last: dict[int, tuple[int, int]] = {}  # run -> (cycle, echo) of its last command

    @staticmethod
    def _cycle(pos: tuple[int, int | None, int | None], echo: int | None) -> int:
        _, u, u0 = pos
        if u is None or u0 is None:
            return -1
        if echo is None:
            return u - u0
        return u - ((u - echo) % 16) - u0

    def add(self, msg: can.Message, pos: tuple[int, int | None, int | None], where: str) -> None:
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
        raw = cast(dict[str, Any],
                   spec.msg.decode(bytes(msg.data), decode_choices=False, scaling=False))
        f = EcuFrame(spec.name, run, cycle, occ, float(msg.timestamp), where,
                     {k: float(v) for k, v in d.signals.items()},
                     {k: int(v) for k, v in raw.items()}, bytes(msg.data), d.crc_ok)
        self.frames[f.key] = f

    def count(self, name: str) -> int:
        return sum(1 for f in self.frames.values() if f.name == name)


# ---------------------------------------------------------------------------- comparison
@dataclass(frozen=True)
class Tolerance:
    """Allowed absolute difference per signal, in the signal's DBC unit.

    ``default`` applies to continuous signals. Discrete ones (counters, flags, states: at most
    4 bits or a value table) must match exactly unless a per-signal value says otherwise.
    """

    default: float = 0.0
    per_signal: dict[str, float] = field(default_factory=dict)

    @classmethod
    def parse(cls, texts: list[str], codec: Codec) -> Tolerance:
        default, per = 0.0, {}
        known = {s.name for n in COMPARED for s in codec.spec(n).msg.signals}
        for t in texts:
            name, _, value = t.rpartition("=")
            try:
                x = float(value)
            except ValueError:
                raise ConfigError(f"--tolerance expects X or SIGNAL=X, got {t!r}") from None
            if not x >= 0.0:
                raise ConfigError(f"--tolerance {t!r}: must be >= 0")
            if not name:
                default = x
            elif name not in known:
                raise ConfigError(f"--tolerance {t!r}: unknown signal; compared signals are "
                                  f"{', '.join(sorted(known))}")
            else:
                per[name] = x
        return cls(default, per)

    def of(self, spec: MessageSpec, signal: str) -> float:
        if signal in self.per_signal:
            return self.per_signal[signal]
        return 0.0 if _discrete(spec, signal) else self.default


def _discrete(spec: MessageSpec, signal: str) -> bool:
    sig = spec.msg.get_signal_by_name(signal)
    return bool(sig.length <= 4 or sig.choices)


def _compared_signals(spec: MessageSpec) -> list[str]:
    return [s.name for s in spec.msg.signals if s.name != spec.crc_signal]


def compare(
    recorded: FrameStream, replayed: FrameStream, codec: Codec, tol: Tolerance, dt: float,
    run_ids: list[int | None] | None = None,
) -> dict[str, Any]:
    """Frame-by-frame comparison of two keyed streams; JSON-ready (runs named by run id)."""

    def rid(i: int) -> int | None:
        return run_ids[i] if run_ids and 0 <= i < len(run_ids) else i
    keys = sorted(set(recorded.frames) | set(replayed.frames))
    compared: Counter[str] = Counter()
    identical = 0
    missing: list[dict[str, Any]] = []
    extra: list[dict[str, Any]] = []
    n_missing = n_extra = 0
    first: dict[str, Any] | None = None
    worst: dict[str, dict[str, Any]] = {}
    exceeded: Counter[str] = Counter()
    for k in keys:
        a, b = recorded.frames.get(k), replayed.frames.get(k)
        if a is None or b is None:
            f = a or b
            assert f is not None
            entry = {"t_s": _round(f.cycle * dt), "run": rid(f.run), "cycle": f.cycle,
                     "message": f.name, "where": f.where}
            if b is None:
                n_missing += 1
                if len(missing) < 10:
                    missing.append(entry)
            else:
                n_extra += 1
                if len(extra) < 10:
                    extra.append(entry)
            if first is None:
                first = {**entry, "signal": None,
                         "kind": "missing in the replay" if b is None else "extra in the replay"}
            continue
        spec = codec.spec(a.name)
        compared[a.name] += 1
        identical += int(a.data == b.data)
        for sig in _compared_signals(spec):
            scale = float(spec.msg.get_signal_by_name(sig).scale)
            diff_raw = abs(a.raw[sig] - b.raw[sig])
            diff = diff_raw * abs(scale)
            limit = tol.of(spec, sig)
            w = worst.get(sig)
            if w is None or diff > w["max_abs_diff"]:
                worst[sig] = {"message": a.name, "max_abs_diff": _round(diff),
                              "t_s": _round(a.cycle * dt), "run": rid(a.run), "cycle": a.cycle,
                              "recorded": a.signals[sig], "replayed": b.signals[sig],
                              "tolerance": limit}
            if diff_raw > limit / abs(scale) + 1e-9:
                exceeded[sig] += 1
                if first is None:
                    first = {"t_s": _round(a.cycle * dt), "run": rid(a.run), "cycle": a.cycle,
                             "message": a.name, "signal": sig, "kind": "value",
                             "recorded": a.signals[sig], "replayed": b.signals[sig],
                             "difference": _round(b.signals[sig] - a.signals[sig]),
                             "tolerance": limit, "recorded_timestamp": a.timestamp,
                             "where": a.where}
    for sig, w in worst.items():
        w["exceeded"] = exceeded[sig]
    n_compared = sum(compared.values())
    if not recorded.frames:
        verdict = "not compared"
    elif first is None:
        verdict = "identical" if identical == n_compared else "within tolerance"
    else:
        verdict = "diverged"
    crc_bad = sum(1 for f in recorded.frames.values() if f.crc_ok is False)
    return {
        "verdict": verdict,
        "compared": dict(compared),
        "compared_total": n_compared,
        "identical_frames": identical,
        "recorded_frames": {n: recorded.count(n) for n in COMPARED},
        "replayed_frames": {n: replayed.count(n) for n in COMPARED},
        "missing_in_replay": n_missing,
        "extra_in_replay": n_extra,
        "missing_examples": missing,
        "extra_examples": extra,
        "first_divergence": first,
        "max_abs_diff": worst,
        "recorded_crc_errors": crc_bad,
        "excluded_signals": {codec.spec(n).crc_signal: CRC_NOTE for n in COMPARED
                             if codec.spec(n).crc_signal},
        "tolerance": {"default": tol.default, "per_signal": tol.per_signal,
                      "discrete_signals_exact": sorted(
                          s for n in COMPARED for s in _compared_signals(codec.spec(n))
                          if _discrete(codec.spec(n), s) and s not in tol.per_signal)},
    }


def _round(x: float) -> float:
    return round(x, 9)


# ---------------------------------------------------------------------------- regression
SessionFactory = Callable[[Codec, str], "EcuSession"]


def default_session_factory(timeout_factor: float = 3.0) -> SessionFactory:
    """A fresh ECU as ``abs-bench ecu`` builds it (same strategy, timeout factor, no faults)."""

    def make(codec: Codec, strategy: str) -> EcuSession:
        from ecu_app.session import EcuSession

        return EcuSession(codec, strategy, timeout_factor)

    return make


def _sides(codec: Codec) -> dict[int, str]:
    """Frame ID -> its DBC sender ('Plant' or 'ECU')."""
    return {s.frame_id: ("ECU" if "ECU" in (s.msg.senders or []) else "Plant")
            for s in codec.specs.values()}


def detect_strategy(path: Path, codec: Codec) -> str | None:
    """The strategy the recorded ECU announced in its first ``ABS_EcuStatus``, if any."""
    from .dbc import STRATEGIES

    sid = codec.spec(dbc.ECU_STATUS).frame_id
    for msg in TraceReader(path, codec):
        if msg.arbitration_id == sid:
            try:
                idx = int(codec.decode(msg).signals["EcuStatus_Strategy"])
            except FrameDecodeError:
                continue
            return STRATEGIES[idx] if idx < len(STRATEGIES) else None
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


def replay(
    trace: Path,
    *,
    strategy: str | None = None,
    tolerance: Tolerance | None = None,
    timeout_factor: float = 3.0,
    session_factory: SessionFactory | None = None,
    codec: Codec | None = None,
) -> ReplayResult:
    """Feed the trace's plant-side frames to a fresh ECU session and compare its outputs.

    ``session_factory(codec, strategy)`` builds the ECU; tests inject one with other
    parameters to check that a divergence is found.
    """
    codec = codec or Codec()
    tol = tolerance or Tolerance()
    trace = Path(trace)
    found = detect_strategy(trace, codec)
    strategy_source = "--strategy" if strategy else (
        "the trace's ABS_EcuStatus" if found else "default (no ABS_EcuStatus in the trace)")
    strategy = strategy or found or "ukf"
    session = (session_factory or default_session_factory(timeout_factor))(codec, strategy)
    dt = codec.spec(dbc.WHEEL_SPEED).cycle_s
    sides = _sides(codec)
    ids = {codec.spec(n).frame_id: n for n in COMPARED}
    tracker = CycleTracker(codec)
    recorded, replayed = FrameStream(codec), FrameStream(codec)
    reader = TraceReader(trace, codec)
    counts: Counter[str] = Counter()
    bad_frames: list[str] = []
    ecu_reports: list[dict[str, Any]] = []
    notes: list[str] = []
    t_wall = time.perf_counter()
    for msg in reader:
        counts["frames"] += 1
        if msg.is_error_frame or msg.is_remote_frame:
            counts["error_or_remote_frames"] += 1
            continue
        side = sides.get(msg.arbitration_id)
        if side is None:
            counts["unknown_id_frames"] += 1
            continue
        if side == "ECU":
            if msg.arbitration_id in ids:
                recorded.add(msg, tracker.position(), reader.where())
            else:
                counts["ecu_status_frames"] += 1
            continue
        counts["plant_frames_fed"] += 1
        spec = codec.spec_for_id(msg.arbitration_id)
        if spec is not None and len(msg.data) != spec.dlc:
            bad_frames.append(f"{reader.where()}: {spec.name} with {len(msg.data)} data bytes "
                              f"where the DBC says {spec.dlc}")
        tracker.feed(msg)
        ts = float(msg.timestamp)
        if session.state == 0 and not tracker.handshake_seen and tracker.runs:
            session.start(0, lockstep=False)
            notes.append("no ABS_BenchCtrl handshake in the trace: the replay started the run "
                         "at the first sensor frame, on the frames' timestamps (real-time base)")
        runs_before = session.runs_done
        out = session.on_idle(ts) + session.on_frame(msg, ts)
        if session.runs_done != runs_before:
            ecu_reports.append(session.report())
        for f in out:
            if f.arbitration_id in ids:
                f.timestamp = ts
                replayed.add(f, tracker.position(), f"replay, answering {reader.where()}")
    if counts["frames"] == 0:
        raise FrameDecodeError(f"{trace}: no CAN frames in this trace")
    if session.state != 0:
        ecu_reports.append(session.end("trace ended"))
    recorded.finish()
    replayed.finish()
    for r in tracker.runs:
        if r.lockstep is False:
            notes.append(f"run {r.run_id} was recorded in real time: its ECU worked on arrival "
                         "times and backlogs, which a trace does not hold, so expect differences")
    run_ids = [r.run_id for r in tracker.runs]
    comparison = compare(recorded, replayed, codec, tol, dt, run_ids)
    report: dict[str, Any] = {
        "trace": str(trace),
        "format": reader.format_name,
        "mode": "regression",
        "strategy": strategy,
        "strategy_source": strategy_source,
        "timeout_factor": timeout_factor,
        "frames_read": counts["frames"],
        "plant_frames_fed": counts["plant_frames_fed"],
        "ecu_status_frames_ignored": counts["ecu_status_frames"],
        "unknown_id_frames": counts["unknown_id_frames"],
        "error_or_remote_frames": counts["error_or_remote_frames"],
        "frames_not_matching_dbc": len(bad_frames),
        "frames_not_matching_dbc_examples": bad_frames[:10],
        "undecodable_ecu_frames": recorded.undecodable[:10],
        "runs": [dataclasses.asdict(r) for r in tracker.runs],
        "notes": notes,
        "comparison": comparison,
        "run_ids": run_ids,
        "ecu_reports": ecu_reports,
        "replay_wall_s": round(time.perf_counter() - t_wall, 3),
    }
    return ReplayResult(report, recorded, replayed)


# ---------------------------------------------------------------------------- output files
def write_outputs(
    out: Path, report: dict[str, Any], recorded: FrameStream, other: FrameStream,
    codec: Codec, dt: float, label: str = "replayed",
) -> list[Path]:
    """report.json, report.txt, commands.csv and estimates.csv; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fname in ((dbc.BRAKE_CMD, "commands.csv"), (dbc.ECU_ESTIMATE, "estimates.csv")):
        path = out / fname
        _write_csv(path, name, recorded, other, codec, dt, label, report.get("run_ids"))
        written.append(path)
    report["written"] = [str(p) for p in (out / "report.json", out / "report.txt", *written)]
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    (out / "report.txt").write_text(format_report(report) + "\n", encoding="utf-8")
    return [out / "report.json", out / "report.txt", *written]


def _write_csv(path: Path, name: str, recorded: FrameStream, other: FrameStream, codec: Codec,
               dt: float, label: str, report_run_ids: list[int | None] | None) -> None:
    sigs = [s.name for s in codec.spec(name).msg.signals]
    keys = sorted(k for k in set(recorded.frames) | set(other.frames)
                  if k[2] == COMPARED.index(name))
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["run_id", "cycle", "t_s", "recorded_timestamp", f"{label}_timestamp",
                    "bytes_equal",
                    *(f"{s}_{side}" for s in sigs for side in ("recorded", label))])
        for k in keys:
            a, b = recorded.frames.get(k), other.frames.get(k)
            runs = report_run_ids or []
            row: list[Any] = [runs[k[0]] if 0 <= k[0] < len(runs) else k[0], k[1],
                              f"{k[1] * dt:.6f}",
                              f"{a.timestamp:.6f}" if a else "", f"{b.timestamp:.6f}" if b else "",
                              int(a.data == b.data) if a and b else ""]
            for s in sigs:
                row += [f"{a.signals[s]:.10g}" if a else "", f"{b.signals[s]:.10g}" if b else ""]
            w.writerow(row)


def format_report(r: dict[str, Any]) -> str:
    """The readable report.txt (and what the command prints)."""
    c = r.get("comparison") or {}
    label = "answers" if r.get("mode") == "onto-bus" else "replay"
    lines = [f"replay: {r['trace']} ({r['format']}), {r['frames_read']} frames"]
    if r.get("mode") == "regression":
        lines.append(f"  ECU: strategy {r['strategy']} ({r['strategy_source']}), timeout factor "
                     f"{r['timeout_factor']:g}, in process, no bus")
        runs = ", ".join(f"{x['run_id']} ({'lockstep' if x['lockstep'] else 'real time'}"
                         f", {x['cycles']} cycles)" for x in r["runs"]) or "none"
        lines.append(f"  fed {r['plant_frames_fed']} plant-side frames; runs: {runs}")
    else:
        lines += _format_onto_bus(r)
    for n in r.get("notes", []):
        lines.append(f"  note: {n}")
    if r.get("frames_not_matching_dbc"):
        lines.append(f"  frames not matching the DBC (fed as they are): "
                     f"{r['frames_not_matching_dbc']}, first: "
                     f"{r['frames_not_matching_dbc_examples'][0]}")
    if c:
        rec, new = c["recorded_frames"], c["replayed_frames"]
        lines.append("  ECU frames  " + "; ".join(
            f"{n}: recorded {rec[n]}, {label} {new[n]}, compared {c['compared'].get(n, 0)}"
            for n in COMPARED))
        lines.append(f"  identical frames {c['identical_frames']} of {c['compared_total']}; "
                     f"missing in the {label} {c['missing_in_replay']}, "
                     f"extra in the {label} {c['extra_in_replay']}; recorded CRC errors "
                     f"{c['recorded_crc_errors']}")
        verdict = c["verdict"].upper() + (" (bit-exact)" if c["verdict"] == "identical" else "")
        lines.append(f"  result: {verdict}")
        fd = c.get("first_divergence")
        if fd:
            if fd["kind"] == "value":
                lines.append(
                    f"  first divergence: t = {fd['t_s']:.3f} s (run {fd['run']}, cycle "
                    f"{fd['cycle']}) {fd['message']}.{fd['signal']}: recorded {fd['recorded']:g}, "
                    f"{label} {fd['replayed']:g} (tolerance {fd['tolerance']:g}; {fd['where']})")
            else:
                lines.append(f"  first divergence: t = {fd['t_s']:.3f} s (run {fd['run']}, cycle "
                             f"{fd['cycle']}) {fd['message']} {fd['kind']} ({fd['where']})")
        if c["max_abs_diff"]:
            lines.append("  largest difference per signal:       max |diff|   at t [s]  "
                         "tolerance  exceeded")
            for sig, w in c["max_abs_diff"].items():
                lines.append(f"    {sig:32s} {w['max_abs_diff']:10.6g} {w['t_s']:10.3f} "
                             f"{w['tolerance']:10.6g} {w['exceeded']:9d}")
        for sig, why in c["excluded_signals"].items():
            lines.append(f"  not compared: {sig}: {why}")
    for p in r.get("written", []):
        lines.append(f"  wrote {p}")
    return "\n".join(lines)


def _format_onto_bus(r: dict[str, Any]) -> list[str]:
    t = r["timing_error_us"]

    def us(k: str) -> str:
        v = t.get(k)
        return "n/a" if v is None else f"{v:.0f}"

    lines = [f"  sent {r['frames_sent']} plant-side frames on "
             + "; ".join(f"{k} -> {v}" for k, v in r["routes"].items()),
             f"  skipped: unmapped interfaces {r['skipped_unmapped'] or 0}, non-plant frames "
             f"{r['non_plant_frames']}",
             f"  send timing error (actual - intended, us): min {us('min_us')}, p50 "
             f"{us('p50_us')}, p99 {us('p99_us')}, p99.9 {us('p999_us')}, max {us('max_us')} "
             f"over {t['count']} frames",
             f"  answers received {r['answers_received']} "
             f"({', '.join(f'{k} {v}' for k, v in r['answers_by_message'].items()) or 'none'});"
             f" own/plant-side frames heard and not recorded {r['plant_side_frames_heard']}"]
    if not r.get("comparison"):
        lines.append("  no ECU answered with ABS_BrakeCmd/ABS_EcuEstimate: nothing compared")
    return lines


# ---------------------------------------------------------------------------- onto a bus
@dataclass
class BusTarget:
    """A bus the replay sends on (and listens to), and its name in answers.log."""

    bus: can.BusABC
    label: str  # the interface name written to answers.log
    description: str


class _AnswerSink:
    """Receives from every target bus (one thread each) and records what other nodes send."""

    def __init__(self, path: Path, codec: Codec,
                 positions: list[tuple[int, int | None, int | None]], plant_ids: set[int]):
        from .trace import TraceRecorder

        self.rec = TraceRecorder(path)
        self.codec = codec
        self.positions = positions  # CycleTracker.position() after each sent frame
        self.sent = 0  # frames sent so far; the send loop sets it
        self.plant_ids = plant_ids
        self.stream = FrameStream(codec)
        self.lock = threading.Lock()
        self.by_message: Counter[str] = Counter()
        self.received = 0
        self.plant_heard = 0
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def start(self, targets: list[BusTarget]) -> None:
        for t in targets:
            th = threading.Thread(target=self._listen, args=(t,), daemon=True,
                                  name=f"abs-bench-replay-rx-{t.label}")
            th.start()
            self._threads.append(th)

    def _listen(self, t: BusTarget) -> None:
        while not self._stop.is_set():
            try:
                msg = t.bus.recv(timeout=0.05)
            except (can.CanError, OSError) as e:
                with self.lock:
                    self.errors.append(f"receive failed on {t.description}: {e}")
                return
            if msg is None:
                continue
            with self.lock:
                if msg.arbitration_id in self.plant_ids and not msg.is_error_frame:
                    self.plant_heard += 1  # our own frames come back on udp_multicast
                    continue
                self.received += 1
                self.rec.label = t.label
                self.rec.log(msg, is_rx=True)
                spec = self.codec.spec_for_id(msg.arbitration_id)
                self.by_message[spec.name if spec else f"0x{msg.arbitration_id:X}"] += 1
                if spec is not None and spec.name in COMPARED:
                    pos = self.positions[self.sent - 1] if self.sent else (-1, None, None)
                    self.stream.add(msg, pos,
                                    f"answers.log frame {self.rec.count}")

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self.rec.close()


def _positions(frames: list[can.Message], codec: Codec) -> list[tuple[int, int | None, int | None]]:
    """CycleTracker.position() after each of ``frames``."""
    t = CycleTracker(codec)
    out = []
    for m in frames:
        t.feed(m)
        out.append(t.position())
    return out


def parse_map(texts: list[str]) -> dict[str, str]:
    """canplayer's ``<write-if>=<log-if>`` pairs, as {trace interface: bus channel}.

    ``can0=vcan0`` sends the frames logged on vcan0 onto can0, as ``canplayer can0=vcan0``
    does, so a can-utils user's habit carries over.
    """
    out: dict[str, str] = {}
    for t in texts:
        dst, sep, src = t.partition("=")
        if not sep or not src or not dst:
            raise ConfigError(f"--map expects BUS_CHANNEL=TRACE_INTERFACE as canplayer does "
                              f"(e.g. can0=vcan0), got {t!r}")
        if src in out:
            raise ConfigError(f"--map {t!r}: trace interface {src} is mapped twice")
        out[src] = dst
    return out


def trace_interfaces(path: Path, limit: int = 100_000) -> set[str]:
    """Interface names in (the first ``limit`` frames of) a trace, as python-can reports them."""
    names: set[str] = set()
    for i, msg in enumerate(TraceReader(path)):
        names.add(str(msg.channel))
        if i >= limit:
            break
    return names


def play_onto_bus(
    trace: Path,
    targets: dict[str | None, BusTarget],
    out: Path,
    *,
    linger_s: float = 0.5,
    skip_s: float = 60.0,
    tolerance: Tolerance | None = None,
    codec: Codec | None = None,
) -> dict[str, Any]:
    """Send the trace's plant-side frames with their recorded timing and record the answers.

    ``targets`` maps a trace interface name to a bus, or ``None`` to the one bus that takes
    every frame. The timing error is the time ``bus.send`` returned minus the time
    ``MessageSync`` aimed at (its start plus the frame's recorded offset). The trace is read,
    decoded and keyed before the first frame goes out, so the send loop does nothing else (the
    whole trace is held in memory).
    """
    from .timing import LatencyStats

    codec = codec or Codec()
    sides = _sides(codec)
    plant_ids = {i for i, s in sides.items() if s == "Plant"}
    ids = {codec.spec(n).frame_id for n in COMPARED}
    trace_tracker = CycleTracker(codec)
    recorded = FrameStream(codec)
    reader = TraceReader(Path(trace), codec)
    skipped: Counter[str] = Counter()
    counts: Counter[str] = Counter()
    plan: list[tuple[can.Message, can.Message, BusTarget, str]] = []
    for msg in reader:
        counts["frames"] += 1
        side = sides.get(msg.arbitration_id)
        if side != "Plant" or msg.is_error_frame:
            counts["non_plant"] += 1
            if side == "ECU" and msg.arbitration_id in ids:
                recorded.add(msg, trace_tracker.position(), reader.where())
            continue
        trace_tracker.feed(msg)
        target = targets.get(None) or targets.get(str(msg.channel))
        if target is None:
            skipped[str(msg.channel)] += 1
            continue
        frame = can.Message(
            arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame, is_fd=msg.is_fd, dlc=msg.dlc,
            data=msg.data, bitrate_switch=msg.bitrate_switch,
        )
        plan.append((msg, frame, target, reader.where()))
    if counts["frames"] == 0:
        raise FrameDecodeError(f"{trace}: no CAN frames in this trace")
    out.mkdir(parents=True, exist_ok=True)
    # where the sent plant traffic stood after each frame, for keying the answers
    positions = _positions([m for m, *_ in plan], codec)
    sink = _AnswerSink(out / "answers.log", codec, positions, plant_ids)
    unique = list({id(t): t for t in targets.values()}.values())
    errors = LatencyStats()
    intended: list[float] = []

    def frames() -> Iterator[can.Message]:
        """The frames to send; notes the instant MessageSync aims at for each (its own rule)."""
        t_start = time.perf_counter()  # MessageSync took its start just before asking
        t_skipped = 0.0
        ts0 = float(plan[0][0].timestamp) if plan else 0.0
        for msg, *_ in plan:
            t_wake = t_start + (float(msg.timestamp) - t_skipped - ts0)
            sleep = t_wake - time.perf_counter()
            if skip_s and sleep > skip_s:
                t_skipped += sleep - skip_s
                t_wake = t_start + (float(msg.timestamp) - t_skipped - ts0)
            intended.append(t_wake)
            yield msg

    sink.start(unique)
    try:
        for i, _ in enumerate(can.MessageSync(frames(), timestamps=True, skip=skip_s)):
            _, frame, target, where = plan[i]
            sink.sent = i + 1  # before the send: an answer to it may come at once
            try:
                target.bus.send(frame)
            except (can.CanError, OSError) as e:
                raise BusError(f"send failed on {target.description} at {where}: {e}") from e
            errors.add(time.perf_counter() - intended[i])
        time.sleep(linger_s)  # answers to the last frames are still on their way
    finally:
        sink.stop()
    counts["sent"] = len(plan)
    recorded.finish()
    sink.stream.finish()
    if sink.errors:
        raise BusError("; ".join(sink.errors))
    summ = errors.summary()
    vals = errors.values()
    summ["min_us"] = float(vals.min()) * 1e6 if vals.size else None
    dt = codec.spec(dbc.WHEEL_SPEED).cycle_s
    report: dict[str, Any] = {
        "trace": str(trace),
        "format": reader.format_name,
        "mode": "onto-bus",
        "frames_read": counts["frames"],
        "frames_sent": counts["sent"],
        "routes": {("*" if k is None else k): t.description for k, t in targets.items()},
        "skipped_unmapped": dict(skipped),
        "non_plant_frames": counts["non_plant"],
        "timing_error_us": summ,
        "timing_note": "actual = when bus.send returned; intended = MessageSync's start + the "
                       "frame's recorded offset. MessageSync does not sleep below 0.1 ms, so "
                       "frames can leave up to 0.1 ms early.",
        "answers_received": sink.received,
        "answers_by_message": dict(sink.by_message),
        "plant_side_frames_heard": sink.plant_heard,
        "answers_log": str(out / "answers.log"),
        "notes": [],
        "run_ids": [r.run_id for r in trace_tracker.runs],
        "comparison": (compare(recorded, sink.stream, codec, tolerance or Tolerance(), dt,
                               [r.run_id for r in trace_tracker.runs])
                       if sink.stream.frames else None),
    }
    write_outputs(out, report, recorded, sink.stream, codec, dt, label="answered")
    return report


# ---------------------------------------------------------------------------- CLI
def add_subparser(subparsers: Any) -> None:
    """Register ``replay`` (cantools style: each subcommand module adds itself)."""
    from .cli import _add_bus_args
    from .dbc import STRATEGIES

    p = subparsers.add_parser(
        "replay",
        help="replay a trace against a fresh ECU, or onto a bus (--onto-bus)",
        description="Regression: feed the plant-side frames of TRACE (any python-can format, "
        "by suffix: .log candump, .asc, .blf, ...) into a fresh ECU in process, on the trace's "
        "own timestamps, and compare its ABS_BrakeCmd and ABS_EcuEstimate frames with the "
        "recorded ones. With --onto-bus: send those frames onto a bus with their recorded "
        "timing and record what answers.",
        epilog=f"exit status: 0 the ECU's frames match within the tolerance (or there was "
        f"nothing to compare), {EXIT_DIVERGED} they differ beyond it (the report says where), "
        "1 an error (error: ...), 2 bad usage. Bus options are used only with --onto-bus.",
    )
    p.add_argument("trace", metavar="TRACE", help="trace file, e.g. runs/<run>/trace.log")
    p.add_argument("--out", help="folder for the report and CSVs (default: a new folder under "
                   "runs/)")
    p.add_argument("--tolerance", action="append", default=[], metavar="X|SIGNAL=X",
                   help="allowed absolute difference in the DBC unit (default 0: bit-exact); "
                   "X for all continuous signals, SIGNAL=X for one (repeatable); counters, "
                   "flags and states must match exactly unless named")
    p.add_argument("--strategy", choices=STRATEGIES,
                   help="ECU strategy (default: the one the trace's ABS_EcuStatus announces)")
    p.add_argument("--timeout-factor", type=float, default=3.0,
                   help="the ECU's receive timeout factor; use the recording's (default 3)")
    g = p.add_argument_group("onto a bus")
    g.add_argument("--onto-bus", action="store_true",
                   help="send the plant-side frames onto a bus instead; answers go to "
                   "OUT/answers.log")
    g.add_argument("--map", action="append", default=[], metavar="CHANNEL=TRACE_IF",
                   help="canplayer's <write-if>=<log-if>: can0=vcan0 sends the frames logged "
                   "on vcan0 onto channel can0 (repeatable; .asc/.blf traces name channels by "
                   "python-can's 0-based number); frames of unmapped interfaces are skipped; "
                   "without --map every frame goes to the one bus")
    g.add_argument("--linger", type=float, default=0.5,
                   help="seconds to keep recording after the last frame (default 0.5)")
    g.add_argument("--skip", type=float, default=60.0,
                   help="shorten gaps longer than this many seconds (default 60)")
    _add_bus_args(p)
    p.set_defaults(func=cmd_replay)


def _default_out(trace: Path) -> Path:
    from .cli import _default_out as cli_default_out

    stem = trace.name.split(".")[0]
    if stem == "trace":  # runs/<run>/trace.log: name the replay after the run
        stem = trace.resolve().parent.name
    return cli_default_out(f"replay-{stem}")


def cmd_replay(a: argparse.Namespace) -> int:
    """The ``replay`` subcommand; prints the report and returns the exit status."""
    codec = Codec()
    trace = Path(a.trace)
    tol = Tolerance.parse(a.tolerance, codec)
    out = Path(a.out) if a.out else _default_out(trace)
    if not a.onto_bus:
        if a.map:
            raise ConfigError("--map needs --onto-bus")
        res = replay(trace, strategy=a.strategy, tolerance=tol, timeout_factor=a.timeout_factor,
                     codec=codec)
        write_outputs(out, res.report, res.recorded, res.replayed, codec,
                      codec.spec(dbc.WHEEL_SPEED).cycle_s)
        print(format_report(res.report))
        return EXIT_DIVERGED if res.diverged else 0
    report = _cmd_onto_bus(a, trace, out, tol, codec)
    print(format_report(report))
    comp = report.get("comparison")
    return EXIT_DIVERGED if comp and comp["verdict"] == "diverged" else 0


def _cmd_onto_bus(a: argparse.Namespace, trace: Path, out: Path, tol: Tolerance,
                  codec: Codec) -> dict[str, Any]:
    import sys

    from .bus import open_bus, resolve
    from .cli import _bus_config

    cfg = _bus_config(a)
    mapping = parse_map(a.map)
    # a missing file, an unknown format or a map naming no interface of the trace fails here,
    # before any bus opens
    found = trace_interfaces(trace) if mapping else set()
    if not mapping:
        TraceReader(trace)
    for src, dst in mapping.items():
        if src not in found:
            raise ConfigError(
                f"--map {dst}={src}: the trace has no interface {src!r} (it has "
                f"{', '.join(sorted(found)) or 'none'}); the order is canplayer's, "
                "BUS_CHANNEL=TRACE_INTERFACE")
    opened: dict[str, BusTarget] = {}
    targets: dict[str | None, BusTarget] = {}
    try:
        wanted: list[tuple[str | None, str | None]] = (
            list(mapping.items()) if mapping else [(None, cfg.channel)])
        for trace_if, channel in wanted:
            key = channel or ""
            if key not in opened:
                resolved = resolve(dataclasses.replace(cfg, channel=channel) if channel else cfg)
                print(f"replay: {resolved.describe()}", file=sys.stderr, flush=True)
                label = (resolved.channel if resolved.interface == "socketcan"
                         else (trace_if or "vcan0"))
                opened[key] = BusTarget(open_bus(resolved), label,
                                        f"{resolved.interface} {resolved.channel}")
            targets[trace_if] = opened[key]
        return play_onto_bus(trace, targets, out, linger_s=a.linger, skip_s=a.skip,
                             tolerance=tol, codec=codec)
    finally:
        for t in opened.values():
            t.bus.shutdown()
