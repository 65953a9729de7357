"""``abs-bench``: one CLI with a subcommand per job, python-can style bus options.

Errors reach the user as ``error: ...`` and a non-zero exit; ``--debug`` shows the traceback.
Only this module configures logging.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import os
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from . import __version__, replay, report
from . import faults as faults_mod
from .bus import BusConfig, open_bus, parse_bus_option, resolve
from .codec import Codec
from .dbc import STRATEGIES
from .errors import AbsBenchError, ConfigError
from .faults import FaultInjector

log = logging.getLogger(__name__)

MODES = ("realtime", "lockstep")


def _add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "CAN bus (python-can conventions; unset values come from python-can's config files and "
        "CAN_* variables; with none at all: udp_multicast, hop_limit=0)"
    )
    g.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan, pcan, kvaser")
    g.add_argument("-c", "--channel", help="channel, e.g. vcan0, can0, PCAN_USBBUS1")
    g.add_argument("-b", "--bitrate", type=int, help="bit rate in bit/s (default 500000)")
    g.add_argument("--can-context", dest="can_context", help="python-can config context")
    g.add_argument(
        "--ignore-can-config",
        action="store_true",
        help="ignore ~/.canrc, ~/can.conf and CAN_* variables",
    )
    g.add_argument(
        "--bus-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra keyword for can.Bus(), e.g. port=43114 (repeatable)",
    )


def _bus_config(a: argparse.Namespace) -> BusConfig:
    opts = dict(parse_bus_option(o) for o in a.bus_option)
    return BusConfig(a.interface, a.channel, a.bitrate, a.can_context, a.ignore_can_config, opts)


def _default_out(scenario: str, strategy: str | None = None) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    name = f"{stamp}-{Path(scenario).stem}" + (f"-{strategy}" if strategy else "")
    return Path("runs") / name


# ---------------------------------------------------------------------------- subcommands
def cmd_plant(a: argparse.Namespace) -> int:
    from plant_emulator.node import PlantNode, PlantOptions

    from . import scenario as scn_mod

    scn = scn_mod.load(a.scenario)
    if a.seed is not None:
        scn = scn_mod.Scenario(**{**scn.__dict__, "seed": a.seed})
    if a.duration is not None:
        scn = scn_mod.Scenario(**{**scn.__dict__, "duration_s": a.duration})
    codec = Codec()
    faults = _faults(a.fault, codec, "Plant")
    resolved = resolve(_bus_config(a))
    out = Path(a.out) if a.out else _default_out(scn.name)
    print(f"plant: {resolved.describe()}", file=sys.stderr, flush=True)
    bus = open_bus(resolved)
    try:
        node = PlantNode(
            bus,
            resolved,
            scn,
            out,
            PlantOptions(
                mode=a.mode,
                wait_ecu_s=a.wait_ecu,
                progress=not a.quiet,
                timeout_factor=a.timeout_factor,
                extra_logs=tuple(Path(x) for x in a.log),
            ),
            codec=codec,
            faults=faults,
        )
        summary = node.run()
    finally:
        bus.shutdown()
    if not a.no_table:
        _figures(out, a.no_plots)
        print(format_summary(summary, out))
    return 0 if summary.get("aborted") is None else 1


def _faults(texts: list[str], codec: Codec, side: str) -> FaultInjector | None:
    """The faults this side (DBC sender 'Plant' or 'ECU') injects; others are rejected."""
    specs = []
    for t in texts:
        spec = faults_mod.parse(t, codec)
        owner = "ECU" if spec.kind == "kill-ecu" else _sender(codec, spec.message)
        if owner != side:
            raise ConfigError(
                f"--fault {t!r}: {spec.message or 'kill-ecu'} is sent by the {owner}; "
                f"give it to `abs-bench {'ecu' if owner == 'ECU' else 'plant'}` (or to sil)"
            )
        specs.append(spec)
    return FaultInjector(tuple(specs), codec) if specs else None


def _sender(codec: Codec, message: str | None) -> str:
    senders = codec.spec(message).msg.senders if message else ["ECU"]
    return "ECU" if "ECU" in (senders or []) else "Plant"


def cmd_ecu(a: argparse.Namespace) -> int:
    from ecu_app.node import EcuNode, install_signal_handlers

    codec = Codec()
    faults = _faults(a.fault, codec, "ECU")
    resolved = resolve(_bus_config(a))
    bus = open_bus(resolved)
    try:
        node = EcuNode(
            bus,
            resolved,
            strategy=a.strategy,
            codec=codec,
            max_runs=a.max_runs,
            report_path=Path(a.report) if a.report else None,
            faults=faults,
            timeout_factor=a.timeout_factor,
        )
        install_signal_handlers(node)
        node.serve()
    finally:
        bus.shutdown()
    return 0


def cmd_sil(a: argparse.Namespace) -> int:
    from . import scenario as scn_mod

    scn = scn_mod.load(a.scenario)  # fail early, before any process starts
    codec = Codec()
    plant_faults: list[str] = []
    ecu_faults: list[str] = []
    for t in a.fault:
        spec = faults_mod.parse(t, codec)
        owner = "ECU" if spec.kind == "kill-ecu" else _sender(codec, spec.message)
        (ecu_faults if owner == "ECU" else plant_faults).append(t)
    cfg = _bus_config(a)
    resolved = resolve(cfg)
    out = Path(a.out) if a.out else _default_out(scn.name, a.strategy)
    out.mkdir(parents=True, exist_ok=True)
    print(f"sil: {resolved.describe()}", file=sys.stderr, flush=True)
    print(f"sil: run folder {out}", file=sys.stderr, flush=True)
    bus_argv = cfg.to_argv()
    py = [sys.executable, "-m"]
    ecu_report = out / "ecu_report.json"
    ecu_report.unlink(missing_ok=True)
    tf = ["--timeout-factor", str(a.timeout_factor)]
    ecu_cmd = [
        *py,
        "ecu_app",
        *bus_argv,
        "--strategy",
        a.strategy,
        "--max-runs",
        "1",
        "--report",
        str(ecu_report),
        *tf,
        *(x for f in ecu_faults for x in ("--fault", f)),
    ]
    plant_cmd = [
        *py,
        "plant_emulator",
        *bus_argv,
        "--scenario",
        a.scenario,
        "--mode",
        a.mode,
        "--out",
        str(out),
        "--wait-ecu",
        str(a.wait_ecu),
        "--no-table",
        "--no-plots",
        *tf,
        *(x for f in plant_faults for x in ("--fault", f)),
    ]
    if a.seed is not None:
        plant_cmd += ["--seed", str(a.seed)]
    if a.duration is not None:
        plant_cmd += ["--duration", str(a.duration)]
    if a.quiet:
        plant_cmd += ["--quiet"]
    for x in a.log:
        plant_cmd += ["--log", str(Path(x).resolve())]
    kill_at = next((faults_mod.parse(f).at_s for f in ecu_faults if f.startswith("kill-ecu")), None)
    if kill_at is not None:
        print(f"sil: fault injection will kill the ECU process at t = {kill_at} s", file=sys.stderr)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(out / "ecu.log", "w", encoding="utf-8") as ecu_log:
        ecu = subprocess.Popen(ecu_cmd, stdout=ecu_log, stderr=subprocess.STDOUT, env=env)
        try:
            plant = subprocess.Popen(plant_cmd, env=env)
            try:
                rc = plant.wait()
            except KeyboardInterrupt:
                plant.send_signal(signal.SIGINT)
                rc = plant.wait()
        finally:
            try:
                ecu.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                ecu.terminate()
                try:
                    ecu.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    ecu.kill()
                    ecu.wait()
    summary_path = out / "summary.json"
    if not summary_path.exists():
        raise AbsBenchError(f"the plant process failed (exit {rc}); see the messages above")
    summary = json.loads(summary_path.read_text(encoding="utf-8"))
    ecu_rep: dict[str, Any]
    if ecu_report.exists():
        ecu_rep = json.loads(ecu_report.read_text(encoding="utf-8"))
    else:
        ecu_rep = {
            "missing": True,
            "exit_code": ecu.returncode,
            "killed": ecu.returncode == -signal.SIGKILL,
        }
    summary["timing"]["ecu"] = ecu_rep
    summary["faults"]["ecu"] = ecu_rep.get("faults")
    if ecu_rep.get("killed"):
        summary["faults"]["ecu_killed"] = True
    from plant_emulator.node import write_summary

    write_summary(out, summary)
    _figures(out, a.no_plots)
    print(format_summary(summary, out))
    return rc


def _figures(out: Path, no_plots: bool) -> None:
    """The paper-style figures of a run; a plotting failure never loses the run's numbers."""
    if no_plots:
        return
    from .plots import write_figures

    try:
        paths = write_figures(out)
    except Exception as e:  # noqa: BLE001 - matplotlib raises many types; the run is kept
        print(f"sil: figures not written: {e}", file=sys.stderr)
        return
    print(f"sil: figures {', '.join(p.name for p in paths)}", file=sys.stderr)


def cmd_busload(a: argparse.Namespace) -> int:
    from .dbc import predicted_bus_load

    load = predicted_bus_load(bitrate=a.bitrate, strategy=a.strategy)
    print(load.table())
    return 0


def format_summary(s: dict[str, Any], out: Path) -> str:
    def f(key: str, unit: str = "", fmt: str = ".3f") -> str:
        v = s.get(key)
        return "n/a" if v is None else f"{v:{fmt}}{unit}"

    lines = [
        f"run: {s['scenario']}  strategy {s.get('strategy')}  mode {s['mode']}  "
        f"bus {s['interface']} {s['channel']}",
        f"  stopping distance {f('stopping_distance_m', ' m', '.2f')}  "
        f"time {f('stopping_time_s', ' s', '.3f')}",
        f"  v_x error rms {f('vx_error_rms_mps', ' m/s', '.3f')}  "
        f"max {f('vx_error_max_mps', ' m/s', '.3f')}",
        f"  theta settle {f('theta_settle_s', ' s', '.3f')}  "
        f"after jump {f('theta_settle_after_jump_s', ' s', '.3f')}  "
        f"sigma0 final error {f('sigma0_final_error_pct', ' %', '.1f')}",
        f"  lock fraction {f('lock_fraction', '', '.4f')}  peak slip {f('peak_slip', '', '.3f')}",
        f"  cycles {s['cycles']}  late/missing commands {s['late_commands']}/"
        f"{s.get('missing_commands')}  realtime factor {f('realtime_factor', 'x', '.2f')}",
        f"  run folder: {out}",
    ]
    if s.get("aborted"):
        lines.append(f"  ABORTED: {s['aborted']}")
    lines += format_timing(s)
    return "\n".join(lines)


def _us(d: dict[str, Any] | None, key: str) -> str:
    v = (d or {}).get(key)
    return "   n/a" if v is None else f"{v:6.0f}"


def format_timing(s: dict[str, Any]) -> list[str]:
    """The readable timing and supervision table printed at the end of a run."""
    tm = s.get("timing") or {}
    plant, ecu = tm.get("plant") or {}, tm.get("ecu") or {}
    lines = ["timing:                    p50 us   p99 us  p99.9 us   max us   count"]
    for label, d in (
        ("  plant RTT sensor->cmd", plant.get("rtt_us")),
        ("  ECU compute per cycle", ecu.get("compute_us")),
    ):
        if d:
            lines.append(
                f"{label:26s}{_us(d, 'p50_us')}   {_us(d, 'p99_us')}   "
                f"{_us(d, 'p999_us')}   {_us(d, 'max_us')}  {d.get('count', 0):6d}"
            )
    lines.append(
        f"  deadline misses: plant {plant.get('deadline_misses')} "
        f"(late {plant.get('late')}, missing {plant.get('missing')}), "
        f"ECU over 1 ms {ecu.get('deadline_misses')}"
    )
    bl = tm.get("bus_load") or {}
    if bl:
        meas = bl.get("measured_pct")
        lines.append(
            f"  bus load: predicted {bl.get('predicted_pct', 0):.1f} %, measured "
            f"{'n/a' if meas is None else f'{meas:.1f} %'} "
            f"({tm.get('bus_load_time_base')} time)"
        )
    lines.append("supervision:               ok  crc  repeat  lost  seq  dlc  range  timeouts")
    sup = dict(plant.get("supervision") or {})
    sup.update(ecu.get("supervision") or {})
    for name, m in sup.items():
        c = m.get("counts", {})
        lines.append(
            f"  {name:22s}{c.get('ok', 0):6d} {c.get('wrong_crc', 0):4d} "
            f"{c.get('repeated', 0):7d} {m.get('lost_frames', 0):5d} "
            f"{c.get('wrong_sequence', 0):4d} {c.get('wrong_dlc', 0):4d} "
            f"{c.get('out_of_range', 0):6d} {len(m.get('timeouts', [])):9d}"
        )
    fs = ecu.get("failsafe_events") or []
    fb = plant.get("fallback_events") or []
    if fs or fb:
        lines.append(f"  ECU fail-safe events {len(fs)}; plant driver-fallback events {len(fb)}")
    if ecu.get("killed"):
        lines.append("  the ECU process was killed (fault injection)")
    return lines


# ---------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="abs-bench",
        description="CAN hardware-in-the-loop bench emulator for anti-lock braking",
    )
    p.add_argument("--version", action="version", version=f"abs-bench {__version__}")
    p.add_argument("-d", "--debug", action="store_true", help="show tracebacks and debug logs")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def scenario_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument(
            "--scenario",
            default="high_mu",
            help="built-in name (high_mu, low_mu, inclination, sigma0_plus20, mu_jump_down, "
            "mu_jump_up) or a TOML scenario file (default high_mu)",
        )
        sp.add_argument("--mode", choices=MODES, default="realtime", help="default realtime")
        sp.add_argument("--out", help="run folder (default: a new folder under runs/)")
        sp.add_argument("--seed", type=int, help="override the scenario's noise seed")
        sp.add_argument("--duration", type=float, help="override the scenario's duration_s")
        sp.add_argument(
            "--wait-ecu", type=float, default=30.0, help="seconds to wait for the ECU (30)"
        )
        sp.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
        sp.add_argument("--no-table", action="store_true", help=argparse.SUPPRESS)
        sp.add_argument(
            "--no-plots", action="store_true", help="skip the figures (fig_left/right.png)"
        )
        sp.add_argument(
            "--log",
            action="append",
            default=[],
            metavar="FILE",
            help="also record every frame to FILE, format by suffix (.log .asc .blf .csv ...)",
        )

    def common_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument(
            "--fault",
            action="append",
            default=[],
            metavar="KIND:MESSAGE[:k=v,...]",
            help="inject a fault (repeatable), e.g. drop:ABS_WheelSpeed:share=0.05, "
            "crc:ABS_LongAccel:at=1.0, stop:ABS_WheelSpeed:at=1.5, kill-ecu:at=1.5; "
            "see the README",
        )
        sp.add_argument(
            "--timeout-factor",
            type=float,
            default=3.0,
            help="receive timeout as a multiple of the DBC cycle time (default 3)",
        )

    sp = sub.add_parser("plant", help="run the plant emulator for one manoeuvre")
    scenario_args(sp)
    common_args(sp)
    _add_bus_args(sp)
    sp.set_defaults(func=cmd_plant)

    sp = sub.add_parser("ecu", help="run the ECU application until stopped")
    sp.add_argument("--strategy", choices=STRATEGIES, default="ukf", help="default ukf")
    sp.add_argument("--max-runs", type=int, help="exit after this many manoeuvres")
    sp.add_argument("--report", help="write each run's ECU report (JSON) to this file")
    common_args(sp)
    _add_bus_args(sp)
    sp.set_defaults(func=cmd_ecu)

    sp = sub.add_parser("sil", help="plant and ECU as two processes on one bus, one manoeuvre")
    scenario_args(sp)
    common_args(sp)
    sp.add_argument("--strategy", choices=STRATEGIES, default="ukf", help="default ukf")
    _add_bus_args(sp)
    sp.set_defaults(func=cmd_sil)

    sp = sub.add_parser("busload", help="print the bus load the DBC implies")
    sp.add_argument("-b", "--bitrate", type=int, default=500_000)
    sp.add_argument("--strategy", choices=STRATEGIES, default="ukf")
    sp.set_defaults(func=cmd_busload)

    report.add_subparser(sub)
    replay.add_subparser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if a.debug else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(a.func(a))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (AbsBenchError, OSError) as e:
        if a.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 1


def entry(command: str) -> None:
    """``python -m plant_emulator`` / ``python -m ecu_app``: the same code as the subcommand."""
    sys.exit(main([command, *sys.argv[1:]]))


if __name__ == "__main__":
    sys.exit(main())
