"""Opening a CAN bus the way python-can users expect, with one bench-specific default.

Options follow python-can: ``--interface``, ``--channel``, ``--bitrate``, its config files
(``~/.canrc``, ``~/can.conf``), its ``CAN_*`` environment variables and config contexts. Only
when none of them names an interface does the bench fall back to ``udp_multicast`` with
``hop_limit=0``: it needs no root and no kernel module, and keeps every frame on this host.
Every opening is described in one line, because ``can.Bus()`` reading user config silently is
a known surprise.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import can

from .errors import BusError, ConfigError

log = logging.getLogger(__name__)

DEFAULT_INTERFACE = "udp_multicast"
DEFAULT_BITRATE = 500_000
# python-can's UdpMulticastBus.DEFAULT_GROUP_IPv6; importing the backend just for it costs time
UDP_DEFAULT_GROUP = "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173"


@dataclass(frozen=True)
class BusConfig:
    """What the user asked for; ``None`` means 'let python-can's config decide'."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    context: str | None = None
    ignore_config: bool = False
    options: dict[str, Any] = field(default_factory=dict)

    def to_argv(self) -> list[str]:
        """The same bus as CLI arguments, so `sil` can hand it to the child processes."""
        argv: list[str] = []
        if self.interface:
            argv += ["--interface", self.interface]
        if self.channel:
            argv += ["--channel", self.channel]
        if self.bitrate:
            argv += ["--bitrate", str(self.bitrate)]
        if self.context:
            argv += ["--can-context", self.context]
        if self.ignore_config:
            argv += ["--ignore-can-config"]
        for k, v in self.options.items():
            argv += ["--bus-option", f"{k}={v}"]
        return argv


@dataclass(frozen=True)
class ResolvedBus:
    """The bus actually opened, for the run summary and the log line."""

    interface: str
    channel: str
    bitrate: int
    source: str
    kwargs: dict[str, Any]

    def describe(self) -> str:
        extra = "".join(f", {k}={v}" for k, v in self.kwargs.items())
        return (
            f"bus: interface={self.interface} channel={self.channel} "
            f"bitrate={self.bitrate}{extra} ({self.source})"
        )


def parse_bus_option(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` with VALUE read as int, float, bool or str."""
    if "=" not in text:
        raise ConfigError(f"--bus-option expects KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    value: Any = raw
    if raw.lower() in ("true", "false"):
        value = raw.lower() == "true"
    else:
        for conv in (int, float):
            try:
                value = conv(raw)
                break
            except ValueError:
                pass
    return key.strip(), value


def _unknown_interface(name: str) -> str:
    return f"unknown CAN interface {name!r}; python-can knows: " + ", ".join(
        sorted(can.VALID_INTERFACES)
    )


def resolve(cfg: BusConfig) -> ResolvedBus:
    """Merge CLI options with python-can's config sources and apply the bench default."""
    if cfg.interface and cfg.interface not in can.VALID_INTERFACES:
        raise ConfigError(_unknown_interface(cfg.interface))
    given: dict[str, Any] = dict(cfg.options)
    if cfg.interface:
        given["interface"] = cfg.interface
    if cfg.channel:
        given["channel"] = cfg.channel
    if cfg.bitrate:
        given["bitrate"] = cfg.bitrate
    if cfg.ignore_config:
        merged = dict(given)
        source = "command line, python-can config ignored"
    else:
        try:
            merged = dict(can.util.load_config(config=given, context=cfg.context))
        except can.CanInterfaceNotImplementedError as e:
            if "None" not in str(e):
                raise ConfigError(f"bad python-can configuration: {e}") from e
            # nothing names an interface: python-can gives up, the bench uses its default
            merged = dict(
                can.util.load_config(
                    config={**given, "interface": DEFAULT_INTERFACE}, context=cfg.context
                )
            )
            merged["interface"] = None
        except ValueError as e:
            raise ConfigError(f"bad python-can configuration: {e}") from e
        from_file = {k for k in merged if k not in given and merged.get(k) is not None}
        source = (
            "command line"
            if not from_file
            else "command line + python-can config/CAN_* variables ("
            + ", ".join(sorted(from_file))
            + ")"
        )
    interface = merged.pop("interface", None)
    if interface is None:
        interface = DEFAULT_INTERFACE
        source += "; default interface: udp_multicast, hop_limit=0 keeps frames on this host"
    if interface not in can.VALID_INTERFACES:
        raise ConfigError(_unknown_interface(str(interface)))
    channel = merged.pop("channel", None)
    bitrate = int(merged.pop("bitrate", None) or DEFAULT_BITRATE)
    kwargs = {k: v for k, v in merged.items() if v is not None}
    if interface == "udp_multicast":
        channel = channel or UDP_DEFAULT_GROUP
        kwargs.setdefault("hop_limit", 0)
    elif interface == "virtual":
        channel = channel or "abs-bench"
    if channel is None:
        raise ConfigError(f"interface {interface} needs --channel (e.g. vcan0, can0, PCAN_USBBUS1)")
    return ResolvedBus(str(interface), str(channel), bitrate, source, kwargs)


def open_bus(resolved: ResolvedBus) -> can.BusABC:
    """Open the resolved bus; python-can's errors become one clear BusError."""
    kwargs = dict(resolved.kwargs)
    if resolved.interface not in ("udp_multicast", "virtual"):
        kwargs["bitrate"] = resolved.bitrate
    try:
        bus = can.Bus(
            interface=resolved.interface,
            channel=resolved.channel,
            ignore_config=True,
            **kwargs,
        )
    except (can.CanError, OSError, ImportError, ValueError, TypeError) as e:
        hint = ""
        if resolved.interface == "socketcan":
            hint = " (is the interface up? try scripts/setup_vcan.sh for vcan0)"
        raise BusError(
            f"cannot open {resolved.interface} channel {resolved.channel}: {e}{hint}"
        ) from e
    log.info(resolved.describe())
    return bus


def send_frame(bus: can.BusABC, resolved: ResolvedBus, msg: can.Message) -> None:
    """``bus.send`` with hardware failures turned into one BusError that says what to check."""
    try:
        bus.send(msg)
    except (can.CanError, OSError) as e:
        raise BusError(
            f"send failed on {resolved.interface} {resolved.channel}: {e} "
            "(bus-off, no ACK from any node, or adapter unplugged?)"
        ) from e


def recv_frame(bus: can.BusABC, resolved: ResolvedBus, timeout: float) -> can.Message | None:
    """``bus.recv`` with hardware failures turned into one BusError."""
    try:
        return bus.recv(timeout=timeout)
    except (can.CanError, OSError) as e:
        raise BusError(
            f"receive failed on {resolved.interface} {resolved.channel}: {e} "
            "(adapter unplugged or bus-off?)"
        ) from e
