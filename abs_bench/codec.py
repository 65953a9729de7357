"""Encode and decode bench frames through the DBC, with AUTOSAR E2E profile 2 protection.

cantools does the signal packing and the CRC (``cantools.autosar``); this module only adds what
cantools leaves to the user: which signal is the counter, and the per-counter data ID.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import can
from cantools.autosar import compute_profile2_crc
from cantools.database.can import Database, Message

from . import dbc
from .errors import DbcError, FrameDecodeError


@dataclass(frozen=True)
class MessageSpec:
    """What the bench needs to know about one DBC message, resolved once at start-up."""

    msg: Message
    counter_signal: str | None
    crc_signal: str | None
    data_id_base: int | None
    cycle_s: float

    @property
    def name(self) -> str:
        return str(self.msg.name)

    @property
    def frame_id(self) -> int:
        return int(self.msg.frame_id)

    @property
    def dlc(self) -> int:
        return int(self.msg.length)

    def crc_of(self, data: bytes | bytearray) -> int:
        """Profile 2 CRC8 of a payload, data ID chosen by its alive counter."""
        assert self.data_id_base is not None
        data_id = (self.data_id_base + (data[1] & 0x0F)) % 256
        crc = compute_profile2_crc(bytes(data), data_id)
        assert crc is not None
        return int(crc)


def _spec(msg: Message) -> MessageSpec:
    names = [s.name for s in msg.signals]
    counter = next((n for n in names if n.endswith("_Counter")), None)
    crc = next((n for n in names if n.endswith("_CRC")), None)
    base = dbc.e2e_data_id_base(msg)
    if base is not None:
        # profile 2: CRC in byte 0, counter in the low nibble of byte 1 (little-endian bits)
        ok = (
            crc is not None
            and counter is not None
            and msg.get_signal_by_name(crc).start == 0
            and msg.get_signal_by_name(crc).length == 8
            and msg.get_signal_by_name(counter).start == 8
            and msg.get_signal_by_name(counter).length == 4
        )
        if not ok:
            raise DbcError(f"{msg.name} is marked E2E profile 2 but lacks its CRC/counter layout")
    return MessageSpec(msg, counter, crc, base, dbc.cycle_time_s(msg))


@dataclass(frozen=True)
class Decoded:
    """A frame decoded against the DBC. ``crc_ok`` is None for unprotected messages."""

    spec: MessageSpec
    signals: dict[str, Any]
    counter: int | None
    crc_ok: bool | None
    timestamp: float


class Codec:
    """DBC-driven codec shared by the plant and the ECU."""

    def __init__(self, db: Database | None = None) -> None:
        self.db = db or dbc.load_database()
        self.specs = {m.name: _spec(m) for m in self.db.messages}
        self._by_id = {s.frame_id: s for s in self.specs.values()}

    def spec(self, name: str) -> MessageSpec:
        return self.specs[name]

    def spec_for_id(self, frame_id: int) -> MessageSpec | None:
        return self._by_id.get(frame_id)

    def encode(
        self,
        name: str,
        signals: dict[str, Any],
        counter: int | None = None,
        timestamp: float = 0.0,
        corrupt_crc: bool = False,
    ) -> can.Message:
        """Pack signals (physical values) into a frame; counter and CRC are filled in here.

        Values are clipped to the DBC range: quantisation to the DBC scale is part of the
        sensor model, saturation at the signal's range is what a real sender does.
        """
        spec = self.specs[name]
        values = dict(signals)
        if spec.counter_signal is not None:
            values[spec.counter_signal] = (counter or 0) % 16
        if spec.crc_signal is not None:
            values[spec.crc_signal] = 0
        for sig in spec.msg.signals:
            v = values.get(sig.name)
            if v is None or isinstance(v, str):
                continue
            lo = sig.minimum if sig.minimum is not None else v
            hi = sig.maximum if sig.maximum is not None else v
            values[sig.name] = min(max(v, lo), hi)
        missing = [sig.name for sig in spec.msg.signals if sig.name not in values]
        if missing:
            raise FrameDecodeError(f"cannot encode {name}: missing signals {', '.join(missing)}")
        try:
            data = bytearray(spec.msg.encode(values, scaling=True, strict=False))
        except Exception as e:
            raise FrameDecodeError(f"cannot encode {name}: {e}") from e
        if spec.data_id_base is not None:
            data[0] = spec.crc_of(data) ^ (0xFF if corrupt_crc else 0)
        return can.Message(
            arbitration_id=spec.frame_id,
            is_extended_id=bool(spec.msg.is_extended_frame),
            data=data,
            timestamp=timestamp,
        )

    def decode(self, frame: can.Message) -> Decoded:
        """Decode a frame; raise FrameDecodeError for an unknown ID or a wrong length.

        E2E results (CRC) are reported, not raised, so the receiver's supervision decides.
        """
        spec = self._by_id.get(frame.arbitration_id)
        if spec is None:
            raise FrameDecodeError(f"unknown frame ID 0x{frame.arbitration_id:X}")
        data = bytes(frame.data)
        if len(data) != spec.dlc:
            raise FrameDecodeError(f"{spec.name}: DLC {len(data)} where the DBC says {spec.dlc}")
        try:
            # one plain message decodes to a flat signal dict (cantools' type is wider)
            signals = cast(
                dict[str, Any], spec.msg.decode(data, decode_choices=False, scaling=True)
            )
        except Exception as e:
            raise FrameDecodeError(f"{spec.name}: cannot decode {data.hex()}: {e}") from e
        crc_ok = None
        if spec.data_id_base is not None:
            crc_ok = data[0] == spec.crc_of(data)
        counter = None if spec.counter_signal is None else int(signals[spec.counter_signal])
        return Decoded(spec, dict(signals), counter, crc_ok, float(frame.timestamp))
