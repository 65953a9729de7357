"""``abs-bench sil``: plant and ECU as two processes on one bus, one manoeuvre.

Everything is resolved once, here: the bus (described in one line), the scenario with its
overrides, and the faults, split by the side that injects them. The children get the results,
not the user's arguments again. The plant child writes ``summary.json``; the ECU's report is
merged into it once, when both have ended.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import rundir
from ..bus import ResolvedBus
from ..codec import Codec
from ..errors import AbsBenchError
from ..faults import FaultSpec
from ..protocol import STRATEGIES
from ..scenario import Scenario
from ._common import (
    add_bus_args,
    add_fault_args,
    add_realtime_args,
    add_scenario_args,
    default_out,
    fault_argv,
    figures,
    load_scenario,
    realtime_pair,
    resolved_bus,
    resolved_bus_argv,
    resolved_scenario_argv,
    split_faults,
)
from .format import format_summary


def add_subparser(subparsers: Any) -> None:
    sp = subparsers.add_parser(
        "sil", help="plant and ECU as two processes on one bus, one manoeuvre"
    )
    add_scenario_args(sp)
    add_fault_args(sp)
    sp.add_argument("--strategy", choices=STRATEGIES, default="ukf", help="default ukf")
    add_realtime_args(sp, pair=True)
    add_bus_args(sp)
    sp.add_argument(
        "--observability",
        action="store_true",
        help="after the run, analyse where the observer can know v_x (observability.csv, "
        "fig_observability.png, an entry in summary.json)",
    )
    sp.set_defaults(func=cmd_sil)


@dataclass(frozen=True)
class _Plan:
    """What both children run, resolved once in the parent."""

    scenario: Scenario
    bus: ResolvedBus
    faults: dict[str, list[FaultSpec]]
    out: Path
    sched: tuple[list[str], list[str]] = ([], [])  # plant's, ECU's scheduling arguments


def _resolve(a: argparse.Namespace) -> _Plan:
    scn = load_scenario(a)  # fail early, before any process starts
    faults = split_faults(a.fault, Codec())
    sched = realtime_pair(a)
    bus = resolved_bus(a)
    out = Path(a.out) if a.out else default_out(scn.name, a.strategy)
    out.mkdir(parents=True, exist_ok=True)
    print(f"sil: {bus.describe()}", file=sys.stderr, flush=True)
    print(f"sil: run folder {out}", file=sys.stderr, flush=True)
    return _Plan(scn, bus, faults, out, sched)


def _ecu_cmd(a: argparse.Namespace, p: _Plan) -> list[str]:
    return [
        sys.executable,
        "-m",
        "ecu_app",
        *resolved_bus_argv(p.bus),
        "--strategy",
        a.strategy,
        "--max-runs",
        "1",
        "--report",
        str(p.out / rundir.ECU_REPORT_JSON),
        "--timeout-factor",
        str(a.timeout_factor),
        *fault_argv(p.faults["ECU"]),
        *p.sched[1],
    ]


def _plant_cmd(a: argparse.Namespace, p: _Plan) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "plant_emulator",
        *resolved_bus_argv(p.bus),
        *resolved_scenario_argv(p.scenario),
        "--mode",
        a.mode,
        "--out",
        str(p.out),
        "--wait-ecu",
        str(a.wait_ecu),
        "--no-table",
        "--no-plots",
        "--timeout-factor",
        str(a.timeout_factor),
        *fault_argv(p.faults["Plant"]),
        *p.sched[0],
    ]
    if a.quiet:
        cmd += ["--quiet"]
    for x in a.log:
        cmd += ["--log", str(Path(x).resolve())]
    return cmd


def _run_children(ecu_cmd: list[str], plant_cmd: list[str], out: Path) -> tuple[int, int]:
    """Start the ECU, then the plant; wait for both. Their exit codes (plant, ECU)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(out / rundir.ECU_LOG, "w", encoding="utf-8") as ecu_log:
        ecu = subprocess.Popen(ecu_cmd, stdout=ecu_log, stderr=subprocess.STDOUT, env=env)
        try:
            plant = subprocess.Popen(plant_cmd, env=env)
            try:
                rc = plant.wait()
            except KeyboardInterrupt:
                plant.send_signal(signal.SIGINT)
                rc = plant.wait()
        finally:
            _wait_or_stop(ecu)
    return rc, ecu.returncode


def _wait_or_stop(proc: subprocess.Popen[bytes]) -> None:
    """Give the ECU time to write its report, then terminate it, then kill it."""
    try:
        proc.wait(timeout=10.0)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def cmd_sil(a: argparse.Namespace) -> int:
    p = _resolve(a)
    (p.out / rundir.ECU_REPORT_JSON).unlink(missing_ok=True)
    kill_at = next((s.at_s for s in p.faults["ECU"] if s.kind == "kill-ecu"), None)
    if kill_at is not None:
        print(f"sil: fault injection will kill the ECU process at t = {kill_at} s", file=sys.stderr)
    rc, ecu_rc = _run_children(_ecu_cmd(a, p), _plant_cmd(a, p), p.out)
    if not (p.out / rundir.SUMMARY_JSON).exists():
        raise AbsBenchError(f"the plant process failed (exit {rc}); see the messages above")
    summary = rundir.merge_ecu_report(
        rundir.read_summary(p.out), rundir.read_ecu_report(p.out), ecu_rc
    )
    rundir.write_summary(p.out, summary)
    figures(p.out, a.no_plots)
    if a.observability:
        from .. import observability as obs

        obs.write_outputs(p.out, obs.analyse_run(p.out), plot=not a.no_plots)
        summary = rundir.read_summary(p.out)
    print(format_summary(summary, p.out))
    return rc
