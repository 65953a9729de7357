"""Replaying a recorded trace: against a fresh ECU session in process, or onto a bus.

- :mod:`.keying`: which run and sensor cycle each frame belongs to; ECU frames keyed by it
- :mod:`.compare`: two keyed streams compared within a :class:`Tolerance`
- :mod:`.regression`: :func:`replay`, the trace's plant side into a :class:`Session`
- :mod:`.stimulate`: :func:`play_onto_bus`, the trace's plant side onto a bus, answers recorded
- :mod:`.output`: report.json, report.txt and the CSVs

Reading a trace is :class:`abs_bench.trace.TraceReader`. ``abs-bench replay``
(``abs_bench.cli.replay``) builds the ECU session and prints the report.
"""

from __future__ import annotations

from .compare import CRC_NOTE, Tolerance, compare
from .keying import COMPARED, CycleTracker, EcuFrame, FrameStream, RunInfo
from .output import write_outputs
from .regression import ReplayResult, Session, SessionFactory, detect_strategy, replay
from .stimulate import BusTarget, OntoBusResult, parse_map, play_onto_bus, trace_interfaces

#: Exit code of ``replay`` when the ECU's frames differ from the recording beyond the tolerance
#: (1 stays ``error: ...``, 2 is argparse's usage error).
EXIT_DIVERGED = 3

__all__ = [
    "COMPARED",
    "CRC_NOTE",
    "EXIT_DIVERGED",
    "BusTarget",
    "CycleTracker",
    "EcuFrame",
    "FrameStream",
    "OntoBusResult",
    "ReplayResult",
    "RunInfo",
    "Session",
    "SessionFactory",
    "Tolerance",
    "compare",
    "detect_strategy",
    "parse_map",
    "play_onto_bus",
    "replay",
    "trace_interfaces",
    "write_outputs",
]
