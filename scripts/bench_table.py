#!/usr/bin/env python3
"""The README's timing table from a ``scripts/bench.py`` JSON, so no number is typed by hand.

    python scripts/bench_table.py docs/bench/bench.json > table.md

Each row: the figure, the issue-10 target, the measured value and whether it is met. A figure
the JSON lacks (a step skipped) is shown as "not measured", never as met.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

Row = tuple[str, str, str, bool | None]


def get(d: Any, path: str) -> Any:
    """``d["a"]["b"]`` for ``"a.b"``; None where a key is missing."""
    for key in path.split("."):
        if not isinstance(d, dict) or key not in d:
            return None
        d = d[key]
    return d


def _num(v: Any, fmt: str = ".0f", unit: str = "") -> str:
    return "n/a" if v is None else f"{v:{fmt}}{unit}"


def _all(*xs: Any) -> bool:
    return all(x is not None for x in xs)


_SCHEDULE_LABEL = {
    "one_core_spin": "plant and ECU on one core, the plant spinning (--cpu C,C --wait spin)",
    "one_core_spin_ecu_other": "the same, with the ECU under the normal scheduler "
    "(--no-sched-batch)",
    "two_cores_sleep": "one core each, sleeping until each deadline (--wait sleep, SCHED_FIFO)",
}


def _median_run(runs: Any, key: str, q: str) -> float | None:
    """The median over a soak's runs of ``run[key][q]`` (a stalled host spoils single runs)."""
    xs = sorted(r[key][q] for r in runs or [] if (r.get(key) or {}).get(q) is not None)
    if not xs:
        return None
    n = len(xs)
    return float(xs[n // 2]) if n % 2 else (xs[n // 2 - 1] + xs[n // 2]) / 2


def _soaks(b: dict[str, Any]) -> list[tuple[str, str]]:
    """The soak entries of the JSON: the headline one first, then the other schedules."""
    out = []
    if "realtime" in b:
        name = get(b, "realtime.schedule")
        out.append(("realtime", _SCHEDULE_LABEL.get(name, name or "as given")))
    for name in get(b, "realtime_other_schedules") or {}:
        out.append((f"realtime_other_schedules.{name}", _SCHEDULE_LABEL.get(name, name)))
    return out or [("realtime", "not run")]


def rows(b: dict[str, Any]) -> list[Row]:
    """The figures of issue 10, in its order."""
    out: list[Row] = []

    def row(figure: str, target: str, need: list[Any], text: Callable[[], str], ok: Any) -> None:
        if not _all(*need):
            out.append((figure, target, "not measured", None))
        else:
            out.append((figure, target, text(), bool(ok())))

    p50, p99 = (
        get(b, "in_process.ours.ecu_cycle.p50_us"),
        get(b, "in_process.ours.ecu_cycle.p99_us"),
    )
    row(
        "ECU cycle in process (decode + E2E + supervision + UKF + control + encode), p50 / p99",
        "≤ 40 / ≤ 100 µs",
        [p50, p99],
        lambda: f"{p50:.0f} / {p99:.0f} µs",
        lambda: p50 <= 40 and p99 <= 100,
    )
    ratio = get(b, "in_process.ecu_cycle_ratio_p50")
    row(
        "the same cycle with filterpy's UKF, same run (p50 ratio)",
        "≥ 10× slower",
        [ratio],
        lambda: f"{ratio:.1f}× slower",
        lambda: ratio >= 10,
    )
    plant = get(b, "in_process.ours.plant_cycle.p50_us")
    row(
        "plant cycle (10 sub-steps + sensors + encode + record), p50",
        "≤ 40 µs",
        [plant],
        lambda: f"{plant:.0f} µs",
        lambda: plant <= 40,
    )
    for key, label in _soaks(b):
        share, fs = get(b, f"{key}.late_missing_share"), get(b, f"{key}.failsafe_events")
        fb, rtt99 = get(b, f"{key}.fallback_events"), get(b, f"{key}.rtt_p99_us_worst")
        secs = _num(get(b, f"{key}.seconds"))
        row(
            f"real time over udp_multicast, {secs} s of 50 m/s stops on ice, {label}: "
            "late+missing, fail-safe, fallback, RTT p99 (worst run)",
            "≤ 0.1 %, 0, 0, ≤ 400 µs",
            [share, fs, fb, rtt99],
            lambda s=share, f=fs, b_=fb, r=rtt99: f"{100 * s:.3f} %, {f}, {b_}, {r:.0f} µs",
            lambda s=share, f=fs, b_=fb, r=rtt99: s <= 0.001 and f == 0 and b_ == 0 and r <= 400,
        )
    sl = get(b, "platform.sleep_1ms_one_core")
    sp = get(b, "platform.spin_one_core")
    sp2 = get(b, "platform.spin_two_cores_at_once")
    out.append(
        (
            "the platform alone (no bench code): a sleeping 1 ms loop woken > 0.5 ms / > 2 ms "
            "late; stalls > 2 ms of a spinning loop on one core / on two at once",
            "—",
            f"{100 * sl['share_late_over_500us']:.2f} % / {100 * sl['share_late_over_2ms']:.2f} %"
            f"; {sp['stalls_over_2ms']} / {sp2['stalls_over_2ms']} in {sp['seconds']:.0f} s"
            if _all(sl, sp, sp2)
            else "not measured",
            None,
        )
    )
    g_b = _median_run(get(b, "realtime.per_run"), "sensor_pair_gap_us", "share_over_50us")
    g_o = _median_run(
        get(b, "realtime_other_schedules.one_core_spin_ecu_other.per_run"),
        "sensor_pair_gap_us",
        "share_over_50us",
    )
    out.append(
        (
            "one core: cycles whose second sensor frame went out > 50 µs after the first (the "
            "ECU, woken by the first, took the core; median of the soak's runs), ECU under "
            "SCHED_BATCH / normal scheduler",
            "—",
            f"{100 * g_b:.1f} % / {100 * g_o:.1f} %" if _all(g_b, g_o) else "not measured",
            None,
        )
    )
    c50 = get(b, "realtime.ecu_compute_p50_us_weighted")
    c99 = get(b, "realtime.ecu_compute_p99_us_worst")
    out.append(
        (
            "ECU compute in that soak, p50 (weighted) / p99 (worst run)",
            "—",
            f"{_num(c50)} / {_num(c99)} µs" if _all(c50, c99) else "not measured",
            None,
        )
    )
    diff, n = get(b, "modes.max_abs_diff_pct"), len(get(b, "modes.scenarios") or [])
    row(
        f"real-time vs lockstep stopping distance, {n} scenarios (largest difference)",
        "within 0.5 %",
        [diff],
        lambda: f"{diff:.2f} %",
        lambda: diff <= 0.5,
    )
    fmin = get(b, "modes.lockstep_realtime_factor_min")
    fmed = get(b, "modes.lockstep_realtime_factor_median")
    row(
        "lockstep over udp_multicast, as a multiple of real time (slowest / median scenario)",
        "≥ 5×",
        [fmin, fmed],
        lambda: f"{fmin:.1f}× / {fmed:.1f}×",
        lambda: fmin >= 5,
    )
    e_edge, e_lib = get(b, "own_echo.mean_us"), get(b, "own_echo.bus_recv_mean_us")
    out.append(
        (
            "a dropped own echo on udp_multicast: the port's receive / through python-can's "
            "bus.recv (same run)",
            "—",
            f"{e_edge:.1f} / {e_lib:.1f} µs" if _all(e_edge, e_lib) else "not measured",
            None,
        )
    )
    fps, same, rec = (
        get(b, "replay.frames_per_cpu_s"),
        get(b, "replay.identical_frames"),
        get(b, "replay.recorded_frames"),
    )
    out.append(
        (
            "abs-bench replay of a lockstep recording: frames per CPU-second, ECU frames "
            "reproduced bit for bit",
            "—",
            f"{fps / 1000:.1f}k; {same} of {rec}" if _all(fps, same, rec) else "not measured",
            None,
        )
    )
    cold, warm = get(b, "compile.cold.warm_up_s"), get(b, "compile.warm.warm_up_s")
    out.append(
        (
            "kernel compile at start-up: first start / warm numba cache",
            "—",
            f"{cold:.2f} / {warm:.2f} s" if _all(cold, warm) else "not measured",
            None,
        )
    )
    ready = get(b, "ecu_start.ready_after_start_s")
    row(
        "ECU ready after start, warm cache",
        "≤ 3 s",
        [ready],
        lambda: f"{ready:.2f} s",
        lambda: ready <= 3,
    )
    return out


def header(b: dict[str, Any]) -> list[str]:
    m = b.get("machine") or {}
    load = b.get("load_average_before") or []
    vers = ", ".join(f"{k} {v}" for k, v in (b.get("versions") or {}).items() if v)
    return [
        f"Measured by `{b.get('command', 'scripts/bench.py')}` on {m.get('cpu_model')}, "
        f"{m.get('cores')} cores, kernel {m.get('kernel', '?').split()[0]} "
        f"(preemption {', '.join(m.get('kernel_preemption') or ['unknown'])}); load average "
        f"before the run {', '.join(f'{x:.2f}' for x in load) or 'n/a'}; {vers}.",
    ]


def markdown(b: dict[str, Any]) -> str:
    lines = [*header(b), "", "| figure | target | measured | met |", "|---|---|---|---|"]
    for fig, target, measured, ok in rows(b):
        met = "—" if ok is None else ("yes" if ok else "**no**")
        lines.append(f"| {fig} | {target} | {measured} | {met} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("json", type=Path, help="the output of scripts/bench.py --out")
    a = ap.parse_args()
    sys.stdout.write(markdown(json.loads(a.json.read_text(encoding="utf-8"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
