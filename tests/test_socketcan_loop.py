"""The product on a kernel vcan0: the two-process loop, candump/canplayer, kernel timestamps.

Needs SocketCAN; here it runs inside the VM (``scripts/vcan_vm.sh pytest -m socketcan``), where
the CPU is emulated and about 20x slower, so every wait is for an event with a long timeout.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import abs_bench, run_cli
from socketcan_env import CHANNEL, skip_module_without_vcan0

skip_module_without_vcan0(__name__)
pytestmark = pytest.mark.socketcan

BUS = ["--interface", "socketcan", "--channel", CHANNEL, "--ignore-can-config"]
TIMEOUT = 1500.0
FIXTURE = Path(__file__).parent / "files" / "high_mu_lockstep_candump.log"
PLANT_IDS = ("080#", "100#", "101#", "300#")


def sil(out: Path, *args: str) -> dict:
    proc = run_cli(
        "sil",
        "--mode",
        "lockstep",
        "--out",
        str(out),
        *BUS,
        "--quiet",
        "--no-plots",
        *args,
        timeout=TIMEOUT,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "summary.json").read_text())


def wait_for(path: Path, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < t_end, f"{path} never appeared"
        time.sleep(0.05)


@pytest.mark.parametrize("scenario", ["high_mu", "mu_jump_down"])
def test_lockstep_loop_on_vcan0_meets_the_quality_bars(tmp_path, scenario):
    ukf = sil(tmp_path / "ukf", "--scenario", scenario)
    oracle = sil(tmp_path / "oracle", "--scenario", scenario, "--strategy", "oracle")
    for s in (ukf, oracle):
        assert s["interface"] == "socketcan" and s["channel"] == CHANNEL
        assert s["fallback_cycles"] == 0
    ratio = ukf["stopping_distance_m"] / oracle["stopping_distance_m"]
    assert abs(ratio - 1) <= 0.015
    assert ukf["lock_fraction"] <= 0.01
    assert ukf["vx_error_rms_mps"] <= (0.1 if scenario == "high_mu" else 0.25)
    assert ukf["theta_settle_s"] is not None and ukf["theta_settle_s"] <= 0.25
    if scenario == "mu_jump_down":
        assert ukf["theta_settle_after_jump_s"] <= 0.15
    # the trace names the real interface
    first = (tmp_path / "ukf" / "trace.log").read_text().splitlines()[0]
    assert f") {CHANNEL} " in first


def test_candump_beside_a_run_replays_with_zero_differences(tmp_path):
    dump = tmp_path / "candump.log"
    # candump -l writes candump-<date>.log in the cwd; -f names the file (can-utils >= 2020)
    cd = subprocess.Popen(["candump", "-l", "-f", str(dump), CHANNEL], cwd=tmp_path)
    try:
        wait_for(dump)
        sil(tmp_path / "run", "--scenario", "high_mu")
        time.sleep(1.0)
    finally:
        cd.terminate()
        cd.wait(timeout=30)
    proc = run_cli("replay", str(dump), "--out", str(tmp_path / "replay"), timeout=TIMEOUT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    c = json.loads((tmp_path / "replay" / "report.json").read_text())["comparison"]
    assert c["verdict"] == "identical" and c["compared_total"] > 2900, c


def test_canplayer_drives_the_ecu_which_answers_as_recorded(tmp_path):
    assert shutil.which("canplayer"), "can-utils is needed"
    plant_only = tmp_path / "plant_only.log"
    plant_only.write_text(
        "".join(
            ln
            for ln in FIXTURE.read_text().splitlines(keepends=True)
            if ln.split()[2].startswith(PLANT_IDS)
        )
    )
    dump = tmp_path / "answers.log"
    cd = subprocess.Popen(["candump", "-l", "-f", str(dump), CHANNEL], cwd=tmp_path)
    ecu = subprocess.Popen(
        [abs_bench(), "ecu", *BUS, "--max-runs", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        wait_for(dump)
        t_end = time.monotonic() + 120
        # the ECU is up when it sends its first status frame
        while "701#" not in dump.read_text():
            assert time.monotonic() < t_end, "the ECU never came up"
            time.sleep(0.2)
        # -g 2: 2 ms between frames, no timing from the file; the ECU runs in lockstep
        # (the trace's BenchCtrl says so) and works by counters, not by time
        subprocess.run(["canplayer", "-g", "2", "-I", str(plant_only)], check=True, timeout=TIMEOUT)
        out, _ = ecu.communicate(timeout=120)
    finally:
        for p in (ecu, cd):
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=30)
    assert "finished after" in out, out
    proc = run_cli("replay", str(dump), "--out", str(tmp_path / "replay"), timeout=TIMEOUT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    c = json.loads((tmp_path / "replay" / "report.json").read_text())["comparison"]
    assert c["verdict"] == "identical" and c["compared_total"] > 2900, c


def test_realtime_on_vcan0_fills_the_timing_section_with_kernel_timestamps(tmp_path):
    out = tmp_path / "rt"
    proc = run_cli(
        "sil",
        "--mode",
        "realtime",
        "--scenario",
        "high_mu",
        "--duration",
        "1.0",
        "--out",
        str(out),
        *BUS,
        "--quiet",
        "--no-plots",
        timeout=TIMEOUT,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    s = json.loads((out / "summary.json").read_text())
    t = s["timing"]
    assert t["plant"]["rtt_us"]["count"] > 0
    assert t["ecu"]["compute_us"]["count"] > 0
    assert t["bus_load"]["measured_pct"] is not None and t["bus_load_time_base"] == "wall"
    assert t["ecu"]["supervision"]["ABS_WheelSpeed"]["frames"] > 0
    # kernel receive timestamps: epoch seconds, close to the run's start
    started = s["started_at_unix"]
    stamps = [float(ln.split(")")[0][1:]) for ln in (out / "trace.log").read_text().splitlines()]
    assert all(abs(ts - started) < 600 for ts in stamps)
    # reported, not asserted: the CPU is emulated
    print(
        "realtime on vcan0:",
        json.dumps(
            {
                "cycles": s["cycles"],
                "late_command_share": s["late_command_share"],
                "rtt_us": t["plant"]["rtt_us"],
                "ecu_compute_us": t["ecu"]["compute_us"],
            }
        ),
    )
