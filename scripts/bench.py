#!/usr/bin/env python3
"""Benchmark: ECU cycle cost by stage, lockstep speed, real-time lateness. Prints JSON.

    python scripts/bench.py [--cycles 3000] [--realtime-s 10] [--out bench.json]

Timings on a shared 2-core machine are noisy: every figure is a median or a percentile of
one run, and the filterpy/numpy ratio is measured in the same run. Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import json
import platform
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from abs_bench import dbc
from abs_bench.codec import Codec
from abs_bench.scenario import BUILTIN
from ecu_app.core import CycleInput
from ecu_app.session import encode_outputs, make_core
from plant_emulator.core import PlantCore


def pct(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e6
    return {
        "p50_us": round(float(np.percentile(a, 50)), 1),
        "p99_us": round(float(np.percentile(a, 99)), 1),
        "max_us": round(float(a.max()), 1),
    }


def ecu_stages(cycles: int) -> dict[str, object]:
    """Per-cycle cost of decode, observer, control and encode on the high_mu manoeuvre."""
    codec = Codec()
    plant = PlantCore(BUILTIN["high_mu"])
    core = make_core("ukf", codec)
    st: dict[str, list[float]] = {
        k: [] for k in ("decode", "observer_control", "encode", "total", "plant_step")
    }
    for k in range(cycles):
        m = plant.sense()
        ws = codec.encode(dbc.WHEEL_SPEED, {"WheelSpeed_Omega": m.omega_radps}, counter=k)
        la = codec.encode(dbc.LONG_ACCEL, {"LongAccel_Ax": m.a_mps2}, counter=k)
        t0 = time.perf_counter()
        w = codec.decode(ws).signals["WheelSpeed_Omega"]
        a = codec.decode(la).signals["LongAccel_Ax"]
        t1 = time.perf_counter()
        out = core.cycle(CycleInput(w, a))
        t2 = time.perf_counter()
        encode_outputs(codec, out, out.status, k % 16, k % 16, k % 16 if k % 20 == 0 else None)
        t3 = time.perf_counter()
        plant.advance(min(plant.driver_demand_next(), out.torque_Nm))
        t4 = time.perf_counter()
        for key, v in (
            ("decode", t1 - t0),
            ("observer_control", t2 - t1),
            ("encode", t3 - t2),
            ("total", t3 - t0),
            ("plant_step", t4 - t3),
        ):
            st[key].append(v)
        if plant.finished:
            plant = PlantCore(BUILTIN["high_mu"])
            core.start()
    res: dict[str, object] = {k: pct(v) for k, v in st.items()}
    res["cycles"] = cycles
    return res


def ukf_vs_filterpy(steps: int) -> dict[str, object]:
    """The vectorised UKF against filterpy on the same step (same math, see tests/test_ukf.py)."""
    from filterpy.kalman import JulierSigmaPoints, UnscentedKalmanFilter

    from abs_bench.params import ObserverParams
    from ecu_app.ukf import ConstrainedUKF, measurement_model, process_model

    op = ObserverParams()
    ours = ConstrainedUKF(op)
    ours.reset(92.0, 0.0, 27.0)
    pts = JulierSigmaPoints(6, kappa=op.beta)

    def fx(x: np.ndarray, dt: float, M_b: float = 0.0) -> np.ndarray:
        return process_model(x[None, :], M_b, op)[0]

    def hx(x: np.ndarray) -> np.ndarray:
        return measurement_model(x[None, :])[0]

    ref = UnscentedKalmanFilter(6, 2, op.dt_s, hx, fx, pts)
    ref.x, ref.P = ours.x, ours.P
    ref.Q = np.diag(np.square(op.q_std))
    ref.R = np.diag(np.square(op.r_std))
    t_ours, t_ref = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        ours.step(100.0, (90.0, -5.0))
        t1 = time.perf_counter()
        ref.predict(M_b=100.0)
        ref.update(np.array([90.0, -5.0]))
        t2 = time.perf_counter()
        t_ours.append(t1 - t0)
        t_ref.append(t2 - t1)
    o, r = pct(t_ours), pct(t_ref)
    return {
        "numpy_ukf": o,
        "filterpy_ukf": r,
        "speedup_median": round(r["p50_us"] / o["p50_us"], 2),
    }


def sil(mode: str, scenario: str, extra: list[str]) -> dict[str, object]:
    out = Path(tempfile.mkdtemp(prefix="abs-bench-"))
    port = random.randrange(46000, 47000)
    cmd = [
        sys.executable,
        "-m",
        "abs_bench.cli",
        "sil",
        "--mode",
        mode,
        "--scenario",
        scenario,
        "--out",
        str(out),
        "--quiet",
        "--bus-option",
        f"port={port}",
        *extra,
    ]
    subprocess.run(cmd, check=True, capture_output=True)
    return dict(json.loads((out / "summary.json").read_text()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--realtime-s", type=float, default=10.0)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    print("bench: ECU stages ...", file=sys.stderr)
    res: dict[str, object] = {
        "machine": {"python": platform.python_version(), "cpus": __import__("os").cpu_count()}
    }
    res["ecu_cycle"] = ecu_stages(a.cycles)
    print("bench: UKF vs filterpy ...", file=sys.stderr)
    res["ukf_step"] = ukf_vs_filterpy(min(a.cycles, 2000))
    print("bench: lockstep sil high_mu ...", file=sys.stderr)
    s = sil("lockstep", "high_mu", [])
    res["lockstep"] = {
        "scenario": "high_mu",
        "cycles": s["cycles"],
        "wall_time_s": s["wall_time_s"],
        "realtime_factor": s["realtime_factor"],
    }
    print(f"bench: realtime sil low_mu for {a.realtime_s} s ...", file=sys.stderr)
    s = sil("realtime", "low_mu", ["--duration", str(a.realtime_s)])
    t = s["timing"]
    res["realtime"] = {
        "scenario": "low_mu",
        "cycles": s["cycles"],
        "late_command_share": s["late_command_share"],
        "late": s["late_commands"],
        "missing": s["missing_commands"],
        "rtt_us": t["plant"]["rtt_us"],
        "ecu_compute_us": t["ecu"].get("compute_us"),
        "stopping_distance_m": s["stopping_distance_m"],
    }
    text = json.dumps(res, indent=2)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
