"""``abs-bench replay``: a recorded trace against a fresh ECU in process, or onto a bus.

The replay itself is the library ``abs_bench.replay``; this module builds the ECU session it
runs against (``ecu_app.session.EcuSession``), opens the buses and prints the report.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from .. import dbc
from ..bus import open_bus, resolve
from ..codec import Codec
from ..errors import ConfigError
from ..protocol import STRATEGIES
from ..replay import (
    EXIT_DIVERGED,
    BusTarget,
    OntoBusResult,
    SessionFactory,
    Tolerance,
    parse_map,
    play_onto_bus,
    replay,
    trace_interfaces,
    write_outputs,
)
from ..trace import TraceReader
from ._common import add_bus_args, bus_config
from ._common import default_out as _run_default_out
from ._guard import add_overwrite_arg, check_out, float_arg, prepare_out
from .format import format_report


def ecu_session_factory(timeout_factor: float = 3.0) -> SessionFactory:
    """A fresh ECU as ``abs-bench ecu`` builds it (same strategy, timeout factor, no faults)."""
    from ecu_app.session import EcuSession

    def make(codec: Codec, strategy: str) -> EcuSession:
        return EcuSession(codec, strategy, timeout_factor)

    return make


def add_subparser(subparsers: Any) -> None:
    """Register ``replay`` (cantools style: each subcommand module adds itself)."""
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
    p.add_argument(
        "--out", help="folder for the report and CSVs (default: a new folder under runs/)"
    )
    add_overwrite_arg(p)
    p.add_argument(
        "--tolerance",
        action="append",
        default=[],
        metavar="X|SIGNAL=X",
        help="allowed absolute difference in the DBC unit (default 0: bit-exact); "
        "X for all continuous signals, SIGNAL=X for one (repeatable); counters, "
        "flags and states must match exactly unless named",
    )
    p.add_argument(
        "--strategy",
        choices=STRATEGIES,
        help="ECU strategy (default: the one the trace's ABS_EcuStatus announces)",
    )
    p.add_argument(
        "--timeout-factor",
        type=float_arg(0.0),
        default=3.0,
        help="the ECU's receive timeout factor; use the recording's (default 3)",
    )
    _add_onto_bus_args(p)
    add_bus_args(p)
    p.set_defaults(func=cmd_replay)


def _add_onto_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("onto a bus")
    g.add_argument(
        "--onto-bus",
        action="store_true",
        help="send the plant-side frames onto a bus instead; answers go to OUT/answers.log",
    )
    g.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="CHANNEL=TRACE_IF",
        help="canplayer's <write-if>=<log-if>: can0=vcan0 sends the frames logged "
        "on vcan0 onto channel can0 (repeatable; .asc/.blf traces name channels by "
        "python-can's 0-based number); frames of unmapped interfaces are skipped; "
        "without --map every frame goes to the one bus",
    )
    g.add_argument(
        "--linger",
        type=float_arg(0.0, strict=False),
        default=0.5,
        help="seconds to keep recording after the last frame (default 0.5)",
    )
    g.add_argument(
        "--skip",
        type=float_arg(0.0),
        default=60.0,
        help="shorten gaps longer than this many seconds (default 60)",
    )


def _default_out(trace: Path) -> Path:
    stem = trace.name.split(".")[0]
    if stem == "trace":  # runs/<run>/trace.log: name the replay after the run
        stem = trace.resolve().parent.name
    return _run_default_out(f"replay-{stem}")


def cmd_replay(a: argparse.Namespace) -> int:
    """The ``replay`` subcommand; prints the report and returns the exit status."""
    codec = Codec()
    trace = Path(a.trace)
    tol = Tolerance.parse(a.tolerance, codec)
    out = Path(a.out) if a.out else _default_out(trace)
    check_out(out, a.overwrite)  # before the replay, which can take minutes
    dt = codec.spec(dbc.WHEEL_SPEED).cycle_s
    if not a.onto_bus:
        if a.map:
            raise ConfigError("--map needs --onto-bus")
        if a.bus_option or a.interface or a.channel or a.bitrate:
            raise ConfigError("bus options (--interface, --channel, ...) need --onto-bus")
        res = replay(
            trace,
            session_factory=ecu_session_factory(a.timeout_factor),
            strategy=a.strategy,
            tolerance=tol,
            timeout_factor=a.timeout_factor,
            codec=codec,
        )
        prepare_out(out, a.overwrite)
        write_outputs(out, res.report, res.recorded, res.replayed, codec, dt, format_report)
        print(format_report(res.report))
        return EXIT_DIVERGED if res.diverged else 0
    onto = _cmd_onto_bus(a, trace, out, tol, codec)
    write_outputs(
        out, onto.report, onto.recorded, onto.answers, codec, dt, format_report, label="answered"
    )
    print(format_report(onto.report))
    comp = onto.report.get("comparison")
    return EXIT_DIVERGED if comp and comp["verdict"] == "diverged" else 0


def _check_map(trace: Path, mapping: dict[str, str]) -> None:
    """A missing file, an unknown format or a map naming no interface of the trace fails here,
    before any bus opens."""
    found = trace_interfaces(trace) if mapping else set()
    if not mapping:
        TraceReader(trace)
    for src, dst in mapping.items():
        if src not in found:
            raise ConfigError(
                f"--map {dst}={src}: the trace has no interface {src!r} (it has "
                f"{', '.join(sorted(found)) or 'none'}); the order is canplayer's, "
                "BUS_CHANNEL=TRACE_INTERFACE"
            )


def _cmd_onto_bus(
    a: argparse.Namespace, trace: Path, out: Path, tol: Tolerance, codec: Codec
) -> OntoBusResult:
    cfg = bus_config(a)
    mapping = parse_map(a.map)
    _check_map(trace, mapping)
    opened: dict[str, BusTarget] = {}
    targets: dict[str | None, BusTarget] = {}
    try:
        wanted: list[tuple[str | None, str | None]] = (
            list(mapping.items()) if mapping else [(None, cfg.channel)]
        )
        for trace_if, channel in wanted:
            key = channel or ""
            if key not in opened:
                resolved = resolve(dataclasses.replace(cfg, channel=channel) if channel else cfg)
                print(f"replay: {resolved.describe()}", file=sys.stderr, flush=True)
                label = (
                    resolved.channel if resolved.interface == "socketcan" else (trace_if or "vcan0")
                )
                opened[key] = BusTarget(
                    open_bus(resolved), label, f"{resolved.interface} {resolved.channel}"
                )
            targets[trace_if] = opened[key]
        prepare_out(out, a.overwrite)
        return play_onto_bus(
            trace, targets, out, linger_s=a.linger, skip_s=a.skip, tolerance=tol, codec=codec
        )
    finally:
        for t in opened.values():
            t.bus.shutdown()
