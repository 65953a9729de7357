"""Comparing two keyed streams of ECU frames, signal by signal, within a tolerance."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..codec import Codec, MessageSpec
from ..errors import ConfigError
from .keying import COMPARED, EcuFrame, FrameStream

#: Why the CRC signals are not compared on their own. Counters *are* compared, exactly: in
#: lockstep they are a deterministic part of the ECU's output, and a counter that drifts means
#: the ECU sent a different number of frames.
CRC_NOTE = (
    "E2E profile 2 CRC8: a function of the frame's other bytes and the counter's data ID, so it "
    "differs exactly when another signal of the frame does; as a number its difference means "
    "nothing and no tolerance applies to it. Recorded frames with a wrong CRC are counted."
)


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
                raise ConfigError(
                    f"--tolerance {t!r}: unknown signal; compared signals are "
                    f"{', '.join(sorted(known))}"
                )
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


def _round(x: float) -> float:
    return round(x, 9)


@dataclass
class _Tally:
    """What the frame-by-frame walk over the keys has found so far."""

    codec: Codec
    tol: Tolerance
    dt: float
    rid: Callable[[int], int | None]
    compared: Counter[str] = field(default_factory=Counter)
    identical: int = 0
    missing: list[dict[str, Any]] = field(default_factory=list)
    extra: list[dict[str, Any]] = field(default_factory=list)
    n_missing: int = 0
    n_extra: int = 0
    first: dict[str, Any] | None = None
    worst: dict[str, dict[str, Any]] = field(default_factory=dict)
    exceeded: Counter[str] = field(default_factory=Counter)

    def one_sided(self, a: EcuFrame | None, b: EcuFrame | None) -> None:
        """A frame only the recording (missing in the replay) or only the replay has."""
        f = a or b
        assert f is not None
        entry = {
            "t_s": _round(f.cycle * self.dt),
            "run": self.rid(f.run),
            "cycle": f.cycle,
            "message": f.name,
            "where": f.where,
        }
        if b is None:
            self.n_missing += 1
            if len(self.missing) < 10:
                self.missing.append(entry)
        else:
            self.n_extra += 1
            if len(self.extra) < 10:
                self.extra.append(entry)
        if self.first is None:
            kind = "missing in the replay" if b is None else "extra in the replay"
            self.first = {**entry, "signal": None, "kind": kind}

    def both(self, a: EcuFrame, b: EcuFrame) -> None:
        """A frame both streams hold: every signal but the CRC, against its tolerance."""
        spec = self.codec.spec(a.name)
        self.compared[a.name] += 1
        self.identical += int(a.data == b.data)
        for sig in _compared_signals(spec):
            self._signal(spec, sig, a, b)

    def _signal(self, spec: MessageSpec, sig: str, a: EcuFrame, b: EcuFrame) -> None:
        scale = float(spec.msg.get_signal_by_name(sig).scale)
        diff_raw = abs(a.raw[sig] - b.raw[sig])
        diff = diff_raw * abs(scale)
        limit = self.tol.of(spec, sig)
        at = {"t_s": _round(a.cycle * self.dt), "run": self.rid(a.run), "cycle": a.cycle}
        w = self.worst.get(sig)
        if w is None or diff > w["max_abs_diff"]:
            self.worst[sig] = {
                "message": a.name,
                "max_abs_diff": _round(diff),
                **at,
                "recorded": a.signals[sig],
                "replayed": b.signals[sig],
                "tolerance": limit,
            }
        if diff_raw > limit / abs(scale) + 1e-9:
            self.exceeded[sig] += 1
            if self.first is None:
                self.first = {
                    **at,
                    "message": a.name,
                    "signal": sig,
                    "kind": "value",
                    "recorded": a.signals[sig],
                    "replayed": b.signals[sig],
                    "difference": _round(b.signals[sig] - a.signals[sig]),
                    "tolerance": limit,
                    "recorded_timestamp": a.timestamp,
                    "where": a.where,
                }

    def verdict(self, recorded: FrameStream) -> str:
        if not recorded.frames:
            return "not compared"
        if self.first is None:
            return (
                "identical"
                if self.identical == sum(self.compared.values())
                else ("within tolerance")
            )
        return "diverged"


def compare(
    recorded: FrameStream,
    replayed: FrameStream,
    codec: Codec,
    tol: Tolerance,
    dt: float,
    run_ids: list[int | None] | None = None,
) -> dict[str, Any]:
    """Frame-by-frame comparison of two keyed streams; JSON-ready (runs named by run id)."""

    def rid(i: int) -> int | None:
        return run_ids[i] if run_ids and 0 <= i < len(run_ids) else i

    t = _Tally(codec, tol, dt, rid)
    for k in sorted(set(recorded.frames) | set(replayed.frames)):
        a, b = recorded.frames.get(k), replayed.frames.get(k)
        if a is None or b is None:
            t.one_sided(a, b)
        else:
            t.both(a, b)
    for sig, w in t.worst.items():
        w["exceeded"] = t.exceeded[sig]
    return {
        "verdict": t.verdict(recorded),
        "compared": dict(t.compared),
        "compared_total": sum(t.compared.values()),
        "identical_frames": t.identical,
        "recorded_frames": {n: recorded.count(n) for n in COMPARED},
        "replayed_frames": {n: replayed.count(n) for n in COMPARED},
        "missing_in_replay": t.n_missing,
        "extra_in_replay": t.n_extra,
        "missing_examples": t.missing,
        "extra_examples": t.extra,
        "first_divergence": t.first,
        "max_abs_diff": t.worst,
        "recorded_crc_errors": sum(1 for f in recorded.frames.values() if f.crc_ok is False),
        "excluded_signals": _excluded(codec),
        "tolerance": _tolerance_json(tol, codec),
    }


def _excluded(codec: Codec) -> dict[str, str]:
    """The CRC signals, left out of the comparison, and why."""
    out: dict[str, str] = {}
    for n in COMPARED:
        crc = codec.spec(n).crc_signal
        if crc:
            out[crc] = CRC_NOTE
    return out


def _tolerance_json(tol: Tolerance, codec: Codec) -> dict[str, Any]:
    exact = sorted(
        s
        for n in COMPARED
        for s in _compared_signals(codec.spec(n))
        if _discrete(codec.spec(n), s) and s not in tol.per_signal
    )
    return {"default": tol.default, "per_signal": tol.per_signal, "discrete_signals_exact": exact}
