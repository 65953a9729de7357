"""One node's edge to the bus: timestamps, fault injection, own-echo filter, trace, load meter.

Both nodes send and receive through a ``Port``, so these rules exist once. The port knows the
node's side by the DBC's senders: frames of the node's own messages that come back (as
``udp_multicast`` loops every frame back to its sender) are dropped at receive, before they
cost a decode. Faults are applied here, at the send edge, on the manoeuvre time the node's
session gives, so both sides inject them at the same layer.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from .bus import ResolvedBus, recv_frame, send_frame
from .codec import Codec
from .faults import FaultInjector
from .timing import BusLoadMeter
from .trace import TraceRecorder


def own_frame_ids(codec: Codec, side: str) -> frozenset[int]:
    """IDs of the messages the DBC lists ``side`` (``Plant`` or ``ECU``) as sender of."""
    return frozenset(s.frame_id for s in codec.specs.values() if side in (s.msg.senders or []))


class Port:
    """Send and receive for one node (``side`` is its DBC node name)."""

    def __init__(
        self,
        bus: can.BusABC,
        resolved: ResolvedBus,
        codec: Codec,
        side: str,
        *,
        faults: FaultInjector | None = None,
        trace: TraceRecorder | None = None,
        meter: BusLoadMeter | None = None,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.bus = bus
        self.resolved = resolved
        self.codec = codec
        self.side = side
        self.faults = faults
        self.trace = trace
        self.meter = meter
        self.wall = wall
        self.own_ids = own_frame_ids(codec, side)
        self.metering = False  # the node turns metering on for the manoeuvre only
        self.meter_time: Callable[[can.Message], float] = lambda m: float(m.timestamp)
        self.faults_on = False
        self.fault_time: Callable[[], float] = lambda: 0.0
        self.own_echoes = 0
        self.error_frames = 0
        self.received = 0

    # ------------------------------------------------------------------ send
    def put(self, msg: can.Message) -> None:
        """Send one frame now, as it is (no faults): stamped, recorded, metered."""
        msg.timestamp = self.wall()
        send_frame(self.bus, self.resolved, msg)
        if self.trace is not None:
            self.trace.log(msg, is_rx=False)
        if self.metering and self.meter is not None:
            self.meter.add(msg, timestamp=self.meter_time(msg))

    def send(self, msg: can.Message) -> bool:
        """Send a frame through the faults; False if a fault dropped or held it back."""
        out: can.Message | None = msg
        if self.faults is not None and self.faults_on:
            spec = self.codec.spec_for_id(msg.arbitration_id)
            if spec is not None:
                out = self.faults.apply(spec.name, msg, self.fault_time())
        if out is None:
            return False
        self.put(out)
        return True

    def send_all(self, frames: list[can.Message]) -> bool:
        """Send frames in order; True if every one went out."""
        ok = True
        for msg in frames:
            ok = self.send(msg) and ok
        return ok

    def release_held(self) -> None:
        """Send the frames a delay fault held back whose time has come."""
        if self.faults is not None and self.faults_on:
            for held in self.faults.due(self.fault_time()):
                self.put(held)

    # ------------------------------------------------------------------ receive
    def recv(self, timeout: float) -> can.Message | None:
        """The next frame from another node (error frames included), or None on timeout.

        Own echoes are dropped here; ``timeout`` bounds the whole call.
        """
        deadline = time.perf_counter() + timeout
        while True:
            msg = recv_frame(self.bus, self.resolved, timeout)
            if msg is None:
                return None
            if msg.is_error_frame:
                self.error_frames += 1
                if self.trace is not None:
                    self.trace.log(msg)
                return msg
            if msg.arbitration_id in self.own_ids:
                self.own_echoes += 1
                timeout = max(0.0, deadline - time.perf_counter())
                continue
            self.received += 1
            if self.trace is not None:
                self.trace.log(msg)
            if self.metering and self.meter is not None:
                self.meter.add(msg, timestamp=self.meter_time(msg))
            return msg

    def drain(self) -> list[can.Message]:
        """Every frame already queued, without blocking (a real-time backlog)."""
        out: list[can.Message] = []
        while (m := self.recv(0.0)) is not None:
            out.append(m)
        return out
