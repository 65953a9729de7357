"""Loop-timing statistics: latency percentiles and the bus load actually seen on the wire.

Pure accumulators: samples and timestamps come from the caller, so the same code measures
simulated runs, realtime runs and replayed traces. ``add`` is called once per 1 ms cycle (or per
frame) and only appends to an ``array.array``; numpy runs only in ``summary``.
"""

from __future__ import annotations

from array import array
from collections.abc import Iterable, Sequence
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from .dbc import BusLoad, frame_bits_worst
from .errors import ConfigError

# The p99.9 needs about 1000 samples to mean anything; it is reported anyway (it is then close
# to the maximum) so that short runs keep the same summary keys.
LATENCY_PERCENTILES = (50.0, 99.0, 99.9)


def percentile(samples: Sequence[float] | npt.ArrayLike, q: float) -> float | None:
    """The ``q``-th percentile (0..100) with numpy's default linear interpolation; None if empty."""
    a = np.asarray(samples, dtype=float)
    if a.size == 0:
        return None
    return float(np.percentile(a, q))


def percentiles(
    samples: Sequence[float] | npt.ArrayLike, qs: Iterable[float] = LATENCY_PERCENTILES
) -> dict[float, float | None]:
    """Several percentiles in one sort; values None when ``samples`` is empty."""
    a = np.asarray(samples, dtype=float)
    qs = tuple(qs)
    if a.size == 0:
        return dict.fromkeys(qs)
    return {q: float(v) for q, v in zip(qs, np.percentile(a, qs), strict=True)}


def _us(x: float | None) -> float | None:
    return None if x is None else x * 1e6


class LatencyStats:
    """Latency samples in seconds, reported in microseconds.

    Samples go into an ``array('d')``: appending is about as cheap as a list append, and numpy
    reads the buffer without a copy.
    """

    __slots__ = ("_buf",)

    def __init__(self) -> None:
        self._buf: array[float] = array("d")

    def add(self, seconds: float) -> None:
        self._buf.append(seconds)

    def extend(self, seconds: Iterable[float]) -> None:
        self._buf.extend(seconds)

    def clear(self) -> None:
        self._buf = array("d")

    def __len__(self) -> int:
        return len(self._buf)

    def values(self) -> npt.NDArray[np.float64]:
        """The samples (s) as a numpy view of the buffer; copy it before adding more."""
        return np.frombuffer(self._buf, dtype=np.float64) if self._buf else np.empty(0)

    def count_above(self, threshold_s: float) -> int:
        """Samples strictly above ``threshold_s``, e.g. a deadline."""
        return int(np.count_nonzero(self.values() > threshold_s))

    def summary(self) -> dict[str, Any]:
        """count, p50/p99/p999/max/mean in µs (None when empty); JSON-ready."""
        v = self.values()
        p = percentiles(v)
        empty = v.size == 0
        return {
            "count": int(v.size),
            "p50_us": _us(p[50.0]),
            "p99_us": _us(p[99.0]),
            "p999_us": _us(p[99.9]),
            "max_us": None if empty else float(v.max()) * 1e6,
            "mean_us": None if empty else float(v.mean()) * 1e6,
        }


class BusLoadMeter:
    """Bus load from the frames actually seen, worst-case bit stuffing (``dbc.frame_bits_worst``).

    The load is measured over the half-open span [first, last timestamp): the frames stamped at
    the last instant are left out, so a periodic stream measures exactly its rate instead of
    one extra cycle's worth. The same windows give the load per ``window_s`` (complete windows
    only), whose percentiles show bursts the mean hides.
    """

    __slots__ = ("bitrate", "window_s", "_t", "_bits", "_ids")

    def __init__(self, bitrate: int = 500_000, window_s: float = 0.010) -> None:
        if bitrate <= 0 or not window_s > 0.0:
            raise ConfigError(f"bitrate and window_s must be > 0 (got {bitrate}, {window_s})")
        self.bitrate = int(bitrate)
        self.window_s = float(window_s)
        self._t: array[float] = array("d")
        self._bits: array[int] = array("q")
        self._ids: array[int] = array("q")

    def add(
        self,
        frame_or_dlc: can.Message | int,
        timestamp: float | None = None,
        extended: bool = False,
        frame_id: int = -1,
    ) -> None:
        """Count one frame: a ``can.Message`` (DLC, ID type, by default its timestamp) or a DLC.

        A remote frame carries no data bytes. CAN FD frames are counted with the classical
        formula, which underestimates them; the bench uses classical CAN only.
        """
        if isinstance(frame_or_dlc, can.Message):
            f = frame_or_dlc
            dlc = 0 if f.is_remote_frame else len(f.data)
            extended = bool(f.is_extended_id)
            frame_id = int(f.arbitration_id)
            if timestamp is None:
                timestamp = float(f.timestamp)
        else:
            dlc = int(frame_or_dlc)
        if timestamp is None:
            raise ValueError("a timestamp is needed when only the DLC is given")
        self._t.append(timestamp)
        self._bits.append(frame_bits_worst(dlc, extended))
        self._ids.append(frame_id)

    def __len__(self) -> int:
        return len(self._t)

    def summary(self) -> dict[str, Any]:
        """load_pct over the observed span, frames, bits, per-ID figures and windowed load."""
        n = len(self._t)
        t = np.frombuffer(self._t, dtype=np.float64) if n else np.empty(0)
        bits = np.frombuffer(self._bits, dtype=np.int64) if n else np.empty(0, np.int64)
        ids = np.frombuffer(self._ids, dtype=np.int64) if n else np.empty(0, np.int64)
        out: dict[str, Any] = {
            "bitrate": self.bitrate,
            "frames": n,
            "bits": int(bits.sum()) if n else 0,
            "span_s": 0.0,
            "load_pct": None,
            "window_s": self.window_s,
            "window_load_pct": dict.fromkeys(("p50", "p99", "max")),
            "by_id": {},
        }
        if n < 2:
            return out
        t0, t1 = float(t.min()), float(t.max())
        span = t1 - t0
        out["span_s"] = span
        if span <= 0.0:
            return out
        inside = t < t1
        capacity = span * self.bitrate
        out["load_pct"] = 100.0 * float(bits[inside].sum()) / capacity
        by_id = {}
        for fid in np.unique(ids):
            sel = ids == fid
            key = "unknown" if fid < 0 else f"0x{int(fid):03X}"
            by_id[key] = {
                "frames": int(sel.sum()),
                "load_pct": 100.0 * float(bits[sel & inside].sum()) / capacity,
            }
        out["by_id"] = by_id
        n_win = int(span / self.window_s + 1e-6)  # complete windows only
        if n_win > 0:
            # 1e-6 of a window absorbs the rounding of k * dt timestamps at window edges
            idx = np.floor((t - t0) / self.window_s + 1e-6).astype(np.int64)
            keep = idx < n_win
            per_win = np.bincount(idx[keep], weights=bits[keep], minlength=n_win)
            loads = 100.0 * per_win / (self.window_s * self.bitrate)
            p = percentiles(loads, (50.0, 99.0))
            out["window_load_pct"] = {"p50": p[50.0], "p99": p[99.0], "max": float(loads.max())}
        return out


def bus_load_report(meter: BusLoadMeter, predicted: BusLoad) -> dict[str, Any]:
    """Measured load next to the DBC prediction (``dbc.predicted_bus_load``), JSON-ready.

    Per message: the predicted load (0 for a message not sent with the run's strategy) and the
    measured one, so a missing or extra sender shows as a row that disagrees.
    """
    if meter.bitrate != predicted.bitrate:
        raise ConfigError(
            f"measured at {meter.bitrate} bit/s but predicted at {predicted.bitrate} bit/s"
        )
    m = meter.summary()
    rows = []
    for r in predicted.rows:
        key = f"0x{r.frame_id:03X}"
        seen = m["by_id"].get(key, {"frames": 0, "load_pct": 0.0})
        rows.append(
            {
                "name": r.name,
                "frame_id": key,
                "predicted_pct": r.load_pct if r.counted else 0.0,
                "measured_pct": seen["load_pct"] if m["load_pct"] is not None else None,
                "frames": seen["frames"],
            }
        )
    return {
        "bitrate": predicted.bitrate,
        "strategy": predicted.strategy,
        "predicted_pct": predicted.total_pct,
        "measured_pct": m["load_pct"],
        "measured": m,
        "rows": rows,
    }
