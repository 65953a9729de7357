"""``abs-bench report``: every scenario x strategy through the real two-process loop, one report.

Each run is the ``sil`` subcommand in a child process, exactly as a user would start it, so the
report judges the same code path as a single run. Every number comes from the runs'
``summary.json`` files and is never recomputed here: ``results.csv`` holds them unrounded,
``report.md`` and the self-contained ``report.html`` (figures embedded as data URIs, inline CSS,
no external resources) show them rounded. The module registers its own subparser, cantools style.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import csv
import dataclasses
import datetime as _dt
import html
import importlib.metadata
import json
import math
import os
import platform
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import scenario as scn_mod
from .bus import BusConfig, resolve
from .dbc import STRATEGIES
from .errors import ConfigError

MODES = ("realtime", "lockstep")
SCENARIOS = tuple(scn_mod.BUILTIN)


@dataclass(frozen=True)
class Metric:
    """One column of the tables: the summary.json key, its header and its display format."""

    key: str
    header: str
    fmt: str


METRICS = (
    Metric("stopping_distance_m", "stopping distance [m]", ".2f"),
    Metric("stopping_time_s", "stopping time [s]", ".3f"),
    Metric("vx_error_rms_mps", "v_x error rms [m/s]", ".3f"),
    Metric("vx_error_max_mps", "v_x error max [m/s]", ".3f"),
    Metric("theta_settle_s", "theta settle [s]", ".3f"),
    Metric("theta_settle_after_jump_s", "theta settle after jump [s]", ".3f"),
    Metric("sigma0_final_error_pct", "sigma0 final error [%]", ".1f"),
    Metric("lock_fraction", "lock fraction [-]", ".4f"),
    Metric("peak_slip", "peak slip [-]", ".3f"),
)
# loop health, copied to results.csv so a reader can see a number came from a clean run
LOOP_KEYS = ("cycles", "late_commands", "missing_commands", "fallback_cycles")
VERSIONED = ("abs-bench", "python-can", "cantools", "numpy", "filterpy", "matplotlib")
RUN_TIMEOUT_S = 600.0


@dataclass
class RunResult:
    """One scenario x strategy: where it ran, what it reported, or why it did not."""

    scenario: str
    strategy: str
    run_dir: Path
    port: int | None = None
    summary: dict[str, Any] | None = None
    error: str | None = None
    wall_s: float = 0.0
    figures: list[Path] = field(default_factory=list)
    figure_error: str | None = None

    @property
    def ok(self) -> bool:
        """A clean run whose numbers count; an aborted run's numbers would mislead."""
        return self.summary is not None and self.error is None

    def value(self, key: str) -> Any:
        return None if self.summary is None else self.summary.get(key)


@dataclass(frozen=True)
class ReportMeta:
    """What the header states: when, how (mode, bus, seed) and with which software."""

    created: str
    mode: str
    bus: str
    interfaces: str  # empty when every run used the bus described in ``bus``
    versions: dict[str, str]
    command: str
    seed: int | None
    loop: str = ""


# ---------------------------------------------------------------------------- parser
def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``report`` on the CLI's subparsers (cantools' one-module-per-subcommand)."""
    from .cli import _add_bus_args

    sp: argparse.ArgumentParser = subparsers.add_parser(
        "report",
        help="run scenarios x strategies over the bus and write report.html/.md/results.csv",
        description="Run every given scenario with every given strategy through `sil` (plant "
        "and ECU as two processes on one bus) and write a self-contained report.html, "
        "report.md and results.csv into --out.",
    )
    sp.add_argument(
        "--scenario",
        action="append",
        metavar="NAME",
        help="built-in name or TOML file (repeatable; default: all six built-ins)",
    )
    sp.add_argument(
        "--strategy",
        action="append",
        choices=STRATEGIES,
        help="repeatable; default: all four (ukf, oracle, locked, vref)",
    )
    sp.add_argument("--mode", choices=MODES, default="lockstep", help="default lockstep")
    sp.add_argument("--out", help="report folder (default: runs/report-<stamp>)")
    sp.add_argument("--seed", type=int, help="override every scenario's noise seed")
    sp.add_argument("--no-plots", action="store_true", help="numbers only, no figures")
    sp.add_argument(
        "--run-timeout",
        type=float,
        default=RUN_TIMEOUT_S,
        help=f"seconds one run may take before it is stopped ({RUN_TIMEOUT_S:.0f})",
    )
    _add_bus_args(sp)
    sp.set_defaults(func=cmd_report)
    return sp


# ---------------------------------------------------------------------------- running
def _port_for(cfg: BusConfig, i: int) -> tuple[BusConfig, int | None]:
    """A fresh udp port per run, so a run never hears the frames of a previous one."""
    port = cfg.options.get("port")
    if not isinstance(port, int) or isinstance(port, bool):
        return cfg, None
    return dataclasses.replace(cfg, options={**cfg.options, "port": port + i}), port + i


def _sil_argv(
    scenario: str, strategy: str, mode: str, run_dir: Path, cfg: BusConfig, seed: int | None
) -> list[str]:
    argv = [
        sys.executable, "-m", "abs_bench.cli", "sil", "--mode", mode, "--scenario", scenario,
        "--strategy", strategy, "--out", str(run_dir), "--quiet", "--no-plots", *cfg.to_argv(),
    ]  # the report draws the figures itself, once the numbers are in
    if seed is not None:
        argv += ["--seed", str(seed)]
    return argv


def _stop_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    """Signal the run's own process group (sil, its plant and its ECU), nothing else."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


def _run_one(r: RunResult, argv: list[str], timeout_s: float) -> None:
    """Run one ``sil`` child; its output goes to ``sil.log`` next to the run's files."""
    r.run_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "truth.csv"):
        (r.run_dir / stale).unlink(missing_ok=True)
    t0 = time.monotonic()
    with open(r.run_dir / "sil.log", "wb") as log_f:
        log_f.write(("$ " + shlex.join(argv) + "\n").encode())
        log_f.flush()
        proc = subprocess.Popen(
            argv, stdout=log_f, stderr=subprocess.STDOUT, start_new_session=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _stop_group(proc, signal.SIGINT)
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                _stop_group(proc, signal.SIGKILL)
                proc.wait()
            r.error = f"timed out after {timeout_s:.0f} s"
            rc = None
        except KeyboardInterrupt:
            _stop_group(proc, signal.SIGINT)
            proc.wait()
            raise
    r.wall_s = time.monotonic() - t0
    path = r.run_dir / "summary.json"
    if path.exists():
        r.summary = json.loads(path.read_text(encoding="utf-8"))
    if r.error is None:
        if r.summary is None:
            r.error = f"sil exited with {rc} and wrote no summary.json (see {r.run_dir}/sil.log)"
        elif r.summary.get("aborted"):
            r.error = f"aborted: {r.summary['aborted']}"
        elif r.summary.get("strategy") != r.strategy:
            r.error = f"an ECU with strategy {r.summary.get('strategy')} answered"
        elif rc != 0:
            r.error = f"sil exited with {rc} (see {r.run_dir}/sil.log)"


def _fmt_wall(s: float) -> str:
    return f"{s:.0f} s" if s < 90 else f"{s / 60:.1f} min"


def run_all(
    scenarios: Sequence[str],
    strategies: Sequence[str],
    mode: str,
    cfg: BusConfig,
    out: Path,
    seed: int | None = None,
    plots: bool = True,
    timeout_s: float = RUN_TIMEOUT_S,
    stream: Any = sys.stdout,
) -> list[RunResult]:
    """Every scenario x strategy, one after the other, with one progress line per run.

    Ctrl-C stops the current run and returns the finished ones, so they still get a report.
    """
    jobs = [(s, st) for s in scenarios for st in strategies]
    results: list[RunResult] = []
    t_start = time.monotonic()
    for i, (scenario, strategy) in enumerate(jobs):
        run_cfg, port = _port_for(cfg, i)
        r = RunResult(scenario, strategy, out / "runs" / f"{Path(scenario).stem}-{strategy}", port)
        print(f"[{i + 1}/{len(jobs)}] {scenario} {strategy} ...", end="", file=stream, flush=True)
        try:
            _run_one(r, _sil_argv(scenario, strategy, mode, r.run_dir, run_cfg, seed), timeout_s)
        except KeyboardInterrupt:
            print(" interrupted", file=stream, flush=True)
            break
        if plots and r.summary is not None and (r.run_dir / "truth.csv").exists():
            from .plots import write_figures

            try:
                r.figures = write_figures(r.run_dir)
            except Exception as e:  # noqa: BLE001 - a figure must not cost the run's numbers
                r.figure_error = f"figures failed: {type(e).__name__}: {e}"
        results.append(r)
        done = time.monotonic() - t_start
        left = done / (i + 1) * (len(jobs) - i - 1)
        eta = f", about {_fmt_wall(left)} left" if left > 0 else ""
        if r.error is None:
            d = r.value("stopping_distance_m")
            t = r.value("stopping_time_s")
            what = "no stop" if d is None else f"{d:.1f} m in {t:.2f} s"
            what += f"  lock {r.value('lock_fraction'):.3f}"
        else:
            what = f"FAILED: {r.error}"
        if r.figure_error:
            what += f"  ({r.figure_error})"
        print(f" {what}  (wall {r.wall_s:.1f} s{eta})", file=stream, flush=True)
    return results


# ---------------------------------------------------------------------------- numbers
def _ratio(ukf: Any, oracle: Any) -> float | None:
    """UKF / oracle, where both exist and the oracle's value is not zero."""
    if ukf is None or oracle is None:
        return None
    u, o = float(ukf), float(oracle)
    if o == 0.0 or not (math.isfinite(u) and math.isfinite(o)):
        return None
    return u / o


def _by_key(results: Sequence[RunResult]) -> dict[tuple[str, str], RunResult]:
    return {(r.scenario, r.strategy): r for r in results}


def _ordered(results: Sequence[RunResult]) -> tuple[list[str], list[str]]:
    scenarios = list(dict.fromkeys(r.scenario for r in results))
    strategies = list(dict.fromkeys(r.strategy for r in results))
    return scenarios, strategies


def ratios(results: Sequence[RunResult], scenario: str) -> dict[str, float | None]:
    """Each UKF metric of one scenario divided by the oracle's (``None`` where undefined)."""
    by = _by_key(results)
    ukf, oracle = by.get((scenario, "ukf")), by.get((scenario, "oracle"))
    if ukf is None or oracle is None or not (ukf.ok and oracle.ok):
        return {m.key: None for m in METRICS}
    return {m.key: _ratio(ukf.value(m.key), oracle.value(m.key)) for m in METRICS}


def _csv_value(v: Any) -> str:
    """repr() of a float round-trips exactly, so the CSV holds summary.json's own numbers."""
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_results_csv(results: Sequence[RunResult], path: Path) -> Path:
    """One row per run, the metrics unrounded as in summary.json; ratios on the UKF rows."""
    header = [
        "scenario", "strategy", "mode", "seed", "interface", "channel", "port",
        *(m.key for m in METRICS), *LOOP_KEYS,
        *(f"ratio_to_oracle_{m.key}" for m in METRICS), "run_dir", "error",
    ]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for r in results:
            rat = ratios(results, r.scenario) if r.strategy == "ukf" else {}
            w.writerow([
                r.scenario, r.strategy, r.value("mode"), r.value("seed"), r.value("interface"),
                r.value("channel"), _csv_value(r.port),
                *(_csv_value(r.value(m.key)) for m in METRICS),
                *(_csv_value(r.value(k)) for k in LOOP_KEYS),
                *(_csv_value(rat.get(m.key)) for m in METRICS),
                str(r.run_dir), r.error or r.figure_error or "",
            ])
    return path


def _show(v: Any, fmt: str) -> str:
    return "n/a" if v is None else format(float(v), fmt)


def _cell(r: RunResult | None, m: Metric) -> str:
    if r is None:
        return "-"
    if not r.ok:
        return "failed"
    return _show(r.value(m.key), m.fmt)


def _overview_rows(results: Sequence[RunResult]) -> tuple[list[str], list[list[str]]]:
    """Stopping distance [m]: a scenario per row, a strategy per column, then UKF / oracle."""
    scenarios, strategies = _ordered(results)
    by = _by_key(results)
    dist = METRICS[0]
    both = "ukf" in strategies and "oracle" in strategies
    head = ["scenario", *strategies] + (["ukf / oracle"] if both else [])
    rows = []
    for s in scenarios:
        row = [s, *(_cell(by.get((s, st)), dist) for st in strategies)]
        if both:
            row.append(_show(ratios(results, s)[dist.key], ".4f"))
        rows.append(row)
    return head, rows


def _scenario_rows(
    results: Sequence[RunResult], scenario: str
) -> tuple[list[str], list[list[str]]]:
    """All metrics of one scenario, a strategy per row, then the UKF / oracle ratios."""
    _, strategies = _ordered(results)
    by = _by_key(results)
    head = ["strategy", *(m.header for m in METRICS)]
    rows = []
    for st in strategies:
        r = by.get((scenario, st))
        rows.append([st, *(_cell(r, m) for m in METRICS)])
    if "ukf" in strategies and "oracle" in strategies:
        rat = ratios(results, scenario)
        rows.append(["ukf / oracle", *(_show(rat[m.key], ".3f") for m in METRICS)])
    return head, rows


def _md_table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _failures(results: Sequence[RunResult]) -> list[str]:
    return [
        f"{r.scenario} {r.strategy}: {r.error or r.figure_error}"
        for r in results
        if r.error or r.figure_error
    ]


def _header_lines(meta: ReportMeta) -> list[str]:
    versions = ", ".join(f"{k} {v}" for k, v in meta.versions.items())
    reported = f"; the runs reported {meta.interfaces}" if meta.interfaces else ""
    return [
        f"created {meta.created}",
        f"mode {meta.mode}" + ("" if meta.seed is None else f", seed {meta.seed}"),
        f"bus {meta.bus}{reported}",
        f"software: {versions}",
        f"command: `{meta.command}`",
    ] + ([f"loop health: {meta.loop}"] if meta.loop else [])


def loop_health(results: Sequence[RunResult]) -> str:
    """Late/missing commands and driver-fallback cycles summed over the runs."""
    ok = [r.summary for r in results if r.summary is not None and r.ok]
    if not ok:
        return ""
    tot = {k: sum(int(s.get(k) or 0) for s in ok) for k in LOOP_KEYS}
    return (
        f"{len(ok)} run{'s' * (len(ok) != 1)}, {tot['cycles']} cycles, late/missing commands "
        f"{tot['late_commands']}/{tot['missing_commands']}, "
        f"driver-fallback cycles {tot['fallback_cycles']}"
    )


def write_markdown(results: Sequence[RunResult], meta: ReportMeta, path: Path) -> Path:
    """The same numbers as report.html, as Markdown tables a README can include."""
    scenarios, _ = _ordered(results)
    parts = ["# abs-bench report", "", *(f"- {line}" for line in _header_lines(meta)), ""]
    parts += ["## Stopping distance [m]", "", _md_table(*_overview_rows(results)), ""]
    for s in scenarios:
        parts += [f"## {s}", "", _md_table(*_scenario_rows(results, s)), ""]
    fails = _failures(results)
    if fails:
        parts += ["## Failed runs", "", *(f"- {f}" for f in fails), ""]
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


# ---------------------------------------------------------------------------- html
_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 24px auto;
       max-width: 1360px; color: #1b1f24; background: #fff; line-height: 1.4; }
h1 { margin-bottom: 4px; } h2 { margin-top: 36px; border-bottom: 2px solid #d0d7de; }
.meta { color: #3d444d; font-size: 14px; margin: 0; padding-left: 18px; }
.meta code { font-size: 12px; }
table { border-collapse: collapse; margin: 12px 0; font-size: 14px; }
th, td { border: 1px solid #d0d7de; padding: 4px 10px; text-align: right; }
th { background: #f3f5f7; } td:first-child, th:first-child { text-align: left; }
tr.ratio td { background: #eef6ff; font-style: italic; }
img { width: 100%; height: auto; border: 1px solid #e1e4e8; margin: 6px 0; }
.fail { color: #b00020; } .note { color: #57606a; font-size: 13px; }
"""


def _html_table(head: list[str], rows: list[list[str]]) -> str:
    e = html.escape
    out = ["<table>", "<tr>" + "".join(f"<th>{e(h)}</th>" for h in head) + "</tr>"]
    for row in rows:
        cls = ' class="ratio"' if row[0] == "ukf / oracle" else ""
        out.append(f"<tr{cls}>" + "".join(f"<td>{e(c)}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def write_html(
    results: Sequence[RunResult],
    meta: ReportMeta,
    overlays: dict[str, Path],
    path: Path,
) -> Path:
    """One file with everything inline: a reader can mail it or open it offline."""
    e = html.escape
    scenarios, strategies = _ordered(results)
    by = _by_key(results)
    body = ["<h1>abs-bench report</h1>", '<ul class="meta">']
    body += [f"<li>{e(line).replace('`', '')}</li>" for line in _header_lines(meta)]
    links = " ".join(f'<a href="#{e(s)}">{e(s)}</a>' for s in scenarios)
    body += ["</ul>", f'<p class="meta">scenarios: {links}</p>']
    body += ["<h2>Stopping distance [m]</h2>", _html_table(*_overview_rows(results))]
    body.append(
        '<p class="note">Every number is read from the run\'s summary.json; results.csv holds '
        "them unrounded. Ratios are the UKF's value divided by the oracle's (same controller, "
        "fed the true v_x and theta).</p>"
    )
    fails = _failures(results)
    if fails:
        body.append('<p class="fail">Failed runs: ' + e("; ".join(fails)) + "</p>")
    for s in scenarios:
        desc = scn_mod.BUILTIN[s].description if s in scn_mod.BUILTIN else ""
        body.append(f'<h2 id="{e(s)}">{e(s)}' + (f" - {e(desc)}" if desc else "") + "</h2>")
        body.append(_html_table(*_scenario_rows(results, s)))
        if s in overlays:
            body.append(_img(overlays[s], f"{s}: v_x(t) of the strategies"))
        shown = "ukf" if "ukf" in strategies else strategies[0]
        r = by.get((s, shown))
        if r is not None and r.figures:
            body.append(
                f'<p class="note">Figures of the {e(shown)} run ({e(str(r.run_dir))}); the other '
                "strategies' figures are in their own run folders.</p>"
            )
            body += [_img(p, f"{s} {shown} {p.stem}") for p in r.figures]
    doc = (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>abs-bench report {e(meta.created)}</title>\n<style>{_CSS}</style>\n</head>\n"
        "<body>\n" + "\n".join(body) + "\n</body>\n</html>\n"
    )
    path.write_text(doc, encoding="utf-8")
    return path


# ---------------------------------------------------------------------------- command
def software_versions() -> dict[str, str]:
    """The versions of this environment, which is the one every run's child process uses."""
    out: dict[str, str] = {}
    for dist in VERSIONED:
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    out["Python"] = platform.python_version()
    return out


def _validate(scenarios: Sequence[str]) -> None:
    for s in scenarios:
        scn_mod.load(s)  # raises ConfigError naming the scenario, before any run starts
    stems = [Path(s).stem for s in scenarios]
    if len(set(stems)) != len(stems):
        raise ConfigError("two --scenario values share a name; their run folders would collide")


def cmd_report(a: argparse.Namespace) -> int:
    """Run, then write results.csv, report.md and report.html; exit 1 if any run failed."""
    from .cli import _bus_config

    scenarios = list(dict.fromkeys(a.scenario or SCENARIOS))
    strategies = list(dict.fromkeys(a.strategy or STRATEGIES))
    _validate(scenarios)
    cfg = _bus_config(a)
    resolved = resolve(cfg)  # fail early on a bad bus, and say which one it is
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(a.out) if a.out else Path("runs") / f"report-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    n = len(scenarios) * len(strategies)
    port_note = ""
    if "port" in cfg.options:
        port_note = f"; a fresh port per run: {cfg.options['port']}..{cfg.options['port'] + n - 1}"
    print(f"report: {resolved.describe()}{port_note}", file=sys.stderr, flush=True)
    print(
        f"report: {n} run{'s' * (n != 1)} ({len(scenarios)} scenario"
        f"{'s' * (len(scenarios) != 1)} x {len(strategies)} strateg"
        f"{'ies' if len(strategies) != 1 else 'y'}), "
        f"mode {a.mode}, into {out}",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.monotonic()
    results = run_all(
        scenarios, strategies, a.mode, cfg, out, a.seed, not a.no_plots, a.run_timeout
    )
    interrupted = len(results) < n
    overlays: dict[str, Path] = {}
    if not a.no_plots:
        from .plots import write_overlay

        for s in scenarios:
            runs = {
                r.strategy: r.run_dir for r in results if r.scenario == s and r.ok
            }
            if runs:
                overlays[s] = write_overlay(runs, out / f"overlay_{Path(s).stem}.png")
    # the runs' own summaries say which bus they used; name it only if it differs from ours
    used = sorted({f"{r.value('interface')} {r.value('channel')}" for r in results if r.summary})
    if used == [f"{resolved.interface} {resolved.channel}"]:
        used = []
    meta = ReportMeta(
        created=_dt.datetime.now().isoformat(timespec="seconds"),
        mode=a.mode,
        bus=resolved.describe().removeprefix("bus: ") + port_note,
        interfaces=", ".join(used),
        versions=software_versions(),
        command="abs-bench report " + shlex.join(_argv_echo(a)),
        seed=a.seed,
        loop=loop_health(results) + (f"; INTERRUPTED after {len(results)} of {n} runs"
                                      if interrupted else ""),
    )
    write_results_csv(results, out / "results.csv")
    write_markdown(results, meta, out / "report.md")
    write_html(results, meta, overlays, out / "report.html")
    print(f"report: {out / 'report.html'}, report.md, results.csv", flush=True)
    done = len(results)
    took = _fmt_wall(time.monotonic() - t0)
    print(f"report: {done} run{'s' * (done != 1)} in {took}", flush=True)
    fails = _failures(results)
    for f in fails:
        print(f"error: {f}", file=sys.stderr)
    if interrupted:
        print(f"interrupted: the report holds {len(results)} of {n} runs", file=sys.stderr)
        return 130
    return 1 if fails else 0


def _argv_echo(a: argparse.Namespace) -> list[str]:
    """The options this report was made with, for its header (reproducibility)."""
    argv: list[str] = []
    for s in a.scenario or []:
        argv += ["--scenario", s]
    for st in a.strategy or []:
        argv += ["--strategy", st]
    argv += ["--mode", a.mode]
    if a.seed is not None:
        argv += ["--seed", str(a.seed)]
    if a.no_plots:
        argv += ["--no-plots"]
    return argv + _bus_argv(a)


def _bus_argv(a: argparse.Namespace) -> list[str]:
    from .cli import _bus_config

    return _bus_config(a).to_argv()


def main(argv: list[str] | None = None) -> int:
    """``python -m abs_bench.report``: the same as ``abs-bench report``."""
    from .cli import main as cli_main

    return cli_main(["report", *(sys.argv[1:] if argv is None else argv)])


__all__ = ["RunResult", "add_subparser", "cmd_report", "run_all", "write_results_csv"]

if __name__ == "__main__":
    sys.exit(main())
