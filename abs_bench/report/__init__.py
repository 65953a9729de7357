"""The study behind ``abs-bench report``: every scenario x strategy through the real loop.

Each run is the ``sil`` subcommand in a child process, exactly as a user would start it, so the
report judges the same code path as a single run. Every number comes from the runs'
``summary.json`` files and is never recomputed here: ``results.csv`` holds them unrounded,
``report.md`` and the self-contained ``report.html`` (figures embedded as data URIs, inline CSS,
no external resources) show them rounded. This is the library; its command line is
``abs_bench.cli.report`` (``python -m abs_bench.report`` runs it too).
"""

from __future__ import annotations

import base64
import contextlib
import csv
import dataclasses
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

from .. import scenario as scn_mod
from ..bus import BusConfig
from ..dbc import STRATEGIES
from ..errors import ConfigError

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
        sys.executable,
        "-m",
        "abs_bench.cli",
        "sil",
        "--mode",
        mode,
        "--scenario",
        scenario,
        "--strategy",
        strategy,
        "--out",
        str(run_dir),
        "--quiet",
        "--no-plots",
        *cfg.to_argv(),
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
            argv,
            stdout=log_f,
            stderr=subprocess.STDOUT,
            start_new_session=True,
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


def fmt_wall(s: float) -> str:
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
            from ..plots import write_figures

            try:
                r.figures = write_figures(r.run_dir)
            except Exception as e:  # noqa: BLE001 - a figure must not cost the run's numbers
                r.figure_error = f"figures failed: {type(e).__name__}: {e}"
        results.append(r)
        done = time.monotonic() - t_start
        left = done / (i + 1) * (len(jobs) - i - 1)
        eta = f", about {fmt_wall(left)} left" if left > 0 else ""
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
        "scenario",
        "strategy",
        "mode",
        "seed",
        "interface",
        "channel",
        "port",
        *(m.key for m in METRICS),
        *LOOP_KEYS,
        *(f"ratio_to_oracle_{m.key}" for m in METRICS),
        "run_dir",
        "error",
    ]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        for r in results:
            rat = ratios(results, r.scenario) if r.strategy == "ukf" else {}
            w.writerow(
                [
                    r.scenario,
                    r.strategy,
                    r.value("mode"),
                    r.value("seed"),
                    r.value("interface"),
                    r.value("channel"),
                    _csv_value(r.port),
                    *(_csv_value(r.value(m.key)) for m in METRICS),
                    *(_csv_value(r.value(k)) for k in LOOP_KEYS),
                    *(_csv_value(rat.get(m.key)) for m in METRICS),
                    str(r.run_dir),
                    r.error or r.figure_error or "",
                ]
            )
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


def failures(results: Sequence[RunResult]) -> list[str]:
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
    fails = failures(results)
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
    fails = failures(results)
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


def validate(scenarios: Sequence[str]) -> None:
    for s in scenarios:
        scn_mod.load(s)  # raises ConfigError naming the scenario, before any run starts
    stems = [Path(s).stem for s in scenarios]
    if len(set(stems)) != len(stems):
        raise ConfigError("two --scenario values share a name; their run folders would collide")


__all__ = [
    "METRICS",
    "SCENARIOS",
    "STRATEGIES",
    "ReportMeta",
    "RunResult",
    "failures",
    "fmt_wall",
    "loop_health",
    "run_all",
    "software_versions",
    "validate",
    "write_html",
    "write_markdown",
    "write_results_csv",
]
