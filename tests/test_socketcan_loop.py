"""The product on a kernel vcan0: the two-process loop, candump/canplayer, kernel timestamps.

Needs SocketCAN; here it runs inside the VM (``scripts/vcan_vm.sh pytest -m socketcan``), where
the CPU is emulated and about 20x slower. So every wait is for an event with a long timeout,
and each manoeuvre runs once: the high_mu run is recorded by ``candump`` beside it and serves
both the quality and the replay test. The oracle's distances come from the lockstep report of
the same build (``docs/report/results.csv``): lockstep results do not depend on the bus.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from cli_helpers import abs_bench, run_cli, sil_on
from socketcan_env import CHANNEL, skip_module_without_vcan0

skip_module_without_vcan0(__name__)
pytestmark = pytest.mark.socketcan

ROOT = Path(__file__).resolve().parent.parent
BUS = ["--interface", "socketcan", "--channel", CHANNEL, "--ignore-can-config"]
TIMEOUT = 1500.0
FIXTURE = ROOT / "tests" / "files" / "high_mu_lockstep_candump.log"
PLANT_IDS = ("080#", "100#", "101#", "300#")
STRETCH = 30.0


def oracle_distance(scenario: str) -> float:
    with open(ROOT / "docs" / "report" / "results.csv", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if row["scenario"] == scenario and row["strategy"] == "oracle":
                return float(row["stopping_distance_m"])
    raise AssertionError(f"no oracle row for {scenario}")


def sil(out: Path, *args: str, mode: str = "lockstep") -> dict[str, Any]:
    return sil_on(out, BUS, "--no-plots", "--wait-ecu", "600", *args, mode=mode, timeout=TIMEOUT)


def wait_until(cond: Callable[[], bool], what: str, timeout: float = 120.0) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < t_end, f"{what} never happened"
        time.sleep(0.05)


class Candump:
    """``candump -l vcan0`` in its own folder (it names the file candump-<date>.log there)."""

    def __init__(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self.folder = folder
        self.proc = subprocess.Popen(
            ["candump", "-l", CHANNEL],
            cwd=folder,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        # the log file appears once candump's socket is bound: the ready signal
        wait_until(lambda: any(folder.glob("candump-*.log")), "candump's log file")

    @property
    def path(self) -> Path:
        return next(self.folder.glob("candump-*.log"))

    def stop(self) -> Path:
        self.proc.terminate()  # candump closes (and flushes) its log on SIGTERM
        self.proc.wait(timeout=60)
        return self.path


def replay_is_identical(trace: Path, out: Path) -> dict[str, Any]:
    proc = run_cli("replay", str(trace), "--out", str(out), timeout=TIMEOUT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    c = json.loads((out / "report.json").read_text())["comparison"]
    assert c["verdict"] == "identical", c
    return dict(c)


@pytest.fixture(scope="module")
def high_mu_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path, Path]:
    """One lockstep high_mu run on vcan0 with candump recording beside it."""
    base = tmp_path_factory.mktemp("high_mu")
    dump = Candump(base / "candump")
    try:
        s = sil(base / "run", "--scenario", "high_mu")
        time.sleep(1.0)
    finally:
        trace = dump.stop()
    return s, base / "run", trace


def check_quality(s: dict[str, Any], scenario: str) -> None:
    assert s["interface"] == "socketcan" and s["channel"] == CHANNEL
    assert s["strategy"] == "ukf" and s["fallback_cycles"] == 0
    ratio = s["stopping_distance_m"] / oracle_distance(scenario)
    assert abs(ratio - 1) <= 0.015, (s["stopping_distance_m"], oracle_distance(scenario))
    assert s["lock_fraction"] <= 0.01
    assert s["vx_error_rms_mps"] <= (0.1 if scenario == "high_mu" else 0.25)
    assert s["theta_settle_s"] is not None and s["theta_settle_s"] <= 0.25


def test_lockstep_loop_on_vcan0_high_mu(high_mu_run):
    s, run, _ = high_mu_run
    check_quality(s, "high_mu")
    first = (run / "trace.log").read_text().splitlines()[0]
    assert f") {CHANNEL} " in first  # the trace names the real interface


def test_lockstep_loop_on_vcan0_mu_jump_down(tmp_path):
    s = sil(tmp_path / "run", "--scenario", "mu_jump_down")
    check_quality(s, "mu_jump_down")
    assert s["theta_settle_after_jump_s"] is not None and s["theta_settle_after_jump_s"] <= 0.15


def test_candump_beside_a_run_replays_with_zero_differences(high_mu_run, tmp_path):
    _, _, trace = high_mu_run
    lines = trace.read_text().splitlines()
    assert lines and all(ln.split()[1] == CHANNEL for ln in lines)
    c = replay_is_identical(trace, tmp_path / "replay")
    assert c["compared_total"] > 2900


def test_canplayer_drives_the_ecu_which_answers_as_recorded(tmp_path):
    """canplayer plays the first 0.4 s of a recorded run's plant frames; the ECU answers."""
    assert shutil.which("canplayer"), "can-utils is needed"
    lines = [
        ln
        for ln in FIXTURE.read_text().splitlines(keepends=True)
        if ln.split()[2].startswith(PLANT_IDS)
    ]
    t0 = float(lines[0].split(")")[0][1:])
    head = [ln for ln in lines if float(ln.split(")")[0][1:]) - t0 < 0.4 + 0.1]
    finished = next(ln for ln in reversed(lines) if ln.split()[2].startswith("080#0B"))
    finished = f"({t0 + 0.6:.6f}){finished.split(')', 1)[1]}"  # right after the head
    # canplayer keeps the recorded gaps; stretched 30x they suit the emulated CPU, which
    # needs ~10 ms per ECU cycle (at 1 ms gaps the socket's receive buffer would overflow)
    stretched = []
    for ln in [*head, finished]:
        ts, rest = ln.split(")", 1)
        stretched.append(f"({t0 + STRETCH * (float(ts[1:]) - t0):.6f}){rest}")
    plant_only = tmp_path / "plant_only.log"
    plant_only.write_text("".join(stretched))
    dump = Candump(tmp_path / "answers")
    ecu = subprocess.Popen(
        [abs_bench(), "ecu", *BUS, "--max-runs", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        # the ECU is up once its first status frame is on the bus
        wait_until(
            lambda: "701#" in dump.path.read_text(), "the ECU's first status frame", timeout=600
        )
        # -g 20: 20 ms between frames, no timing from the file. The trace's BenchCtrl says
        # lockstep, so the ECU works by counters, not by time, and may take its time.
        subprocess.run(
            ["canplayer", "-g", "20", "-I", str(plant_only)], check=True, timeout=TIMEOUT
        )
        out, _ = ecu.communicate(timeout=300)
    finally:
        if ecu.poll() is None:
            ecu.kill()
        trace = dump.stop()
    assert "finished after" in out, out
    c = replay_is_identical(trace, tmp_path / "replay")
    assert c["compared_total"] > 150  # ~200 cycles and 10 estimates in the first 0.4 s


def test_realtime_on_vcan0_fills_the_timing_section_with_kernel_timestamps(tmp_path):
    out = tmp_path / "rt"
    s = sil(out, "--scenario", "high_mu", "--duration", "1.0", mode="realtime")
    t = s["timing"]
    assert t["plant"]["rtt_us"]["count"] > 0
    assert t["ecu"]["compute_us"]["count"] > 0
    assert t["bus_load"]["measured_pct"] is not None and t["bus_load_time_base"] == "wall"
    assert t["ecu"]["supervision"]["ABS_WheelSpeed"]["frames"] > 0
    # SocketCAN gives kernel receive timestamps: epoch seconds, close to the run's start
    started = s["started_at_unix"]
    stamps = [float(ln.split(")")[0][1:]) for ln in (out / "trace.log").read_text().splitlines()]
    assert stamps and all(abs(ts - started) < 600 for ts in stamps)
    # reported, not asserted: the CPU is emulated
    print(
        "realtime on vcan0 (VM):",
        json.dumps(
            {
                "cycles": s["cycles"],
                "deadline_miss_share": s["deadline_miss_share"],
                "rtt_us": t["plant"]["rtt_us"],
                "ecu_compute_us": t["ecu"]["compute_us"],
            }
        ),
    )
