#!/usr/bin/env python3
"""Benchmark: ECU and plant cycle cost in process, kernel compile time, lockstep speed,
real-time lateness. Prints JSON.

    python scripts/bench.py [--cycles 3000] [--realtime-s 10] [--out bench.json]

``--realtime-s 0`` skips the real-time run. Timings on a shared 2-core machine are noisy: every
figure is a median or a percentile of one run, and the filterpy comparison is measured in the
same run on the same inputs. Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from filterpy.kalman import JulierSigmaPoints, UnscentedKalmanFilter

from abs_bench import dbc
from abs_bench.codec import Codec
from abs_bench.kernels import observer_f, observer_g, pack_vehicle
from abs_bench.params import ObserverParams
from abs_bench.scenario import BUILTIN
from ecu_app import ukf as ukf_mod
from ecu_app.core import CycleInput
from ecu_app.session import EcuSession, encode_outputs, make_core, quantisation_var
from ecu_app.ukf import ConstrainedUKF, state_bounds
from plant_emulator.core import PlantCore


def pct(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e6
    return {
        "p50_us": round(float(np.percentile(a, 50)), 1),
        "p99_us": round(float(np.percentile(a, 99)), 1),
        "max_us": round(float(a.max()), 1),
    }


class FilterpyObserver:
    """filterpy's UKF running the same constrained algorithm, with the API EcuCore uses.

    Projection in fx (eqs. 37/39) and ``sigmas_f`` redrawn from the a-priori before ``update``
    (eqs. 43/44), as tests/test_ukf.py checks to 1e-8. It propagates with the same compiled f,
    so the difference measured is filterpy's per-point Python and numpy machinery.
    """

    def __init__(self, op: ObserverParams, qvar: tuple[float, float]) -> None:
        lo, hi = state_bounds(op)
        vp = pack_vehicle(op.vehicle)

        def fx(x: np.ndarray, dt: float, M_b: float = 0.0) -> np.ndarray:
            return np.clip(observer_f(np.clip(x, lo, hi), M_b, vp, dt, op.z_substeps), lo, hi)

        self._op, self._lo, self._hi = op, lo, hi
        self._points = JulierSigmaPoints(6, kappa=op.beta)
        self._f = UnscentedKalmanFilter(6, 2, op.dt_s, observer_g, fx, self._points)
        self._f.Q = np.diag(np.square(op.q_std))
        self._f.R = np.diag(np.square(op.r_std) + np.asarray(qvar))

    def reset(self, omega_meas: float, a_meas: float, v_x0_guess: float) -> None:
        op, f = self._op, self._op.init_factor
        x = [f * omega_meas, f * v_x0_guess, f * a_meas, 0.0, op.theta0, op.sigma0_0_per_m]
        self._f.x = np.array(x)
        self._f.P = np.diag(np.square(op.p0_std))

    def step(self, M_b: float, y: tuple[float, float] | None) -> np.ndarray:
        self._f.predict(M_b=M_b)
        if y is not None:
            self._f.sigmas_f = np.clip(
                self._points.sigma_points(self._f.x, self._f.P), self._lo, self._hi
            )
            self._f.update(np.asarray(y))
        return np.asarray(self._f.x)

    @property
    def x(self) -> np.ndarray:
        return np.array(self._f.x)


def closed_loop_in_process(cycles: int, observer: str = "ours") -> dict[str, Any]:
    """The ECU cycle and the plant cycle as the nodes run them, without a bus (high_mu).

    ECU cycle: ``EcuSession.on_frame`` for the two sensor frames of a cycle in lockstep, i.e.
    decode + E2E check + supervision + observer + control + encode of the answer. Plant cycle:
    sensors + encode of the two frames + the truth row appended to a list + one
    ``PlantCore.advance`` (actuator and 10 exact-z sub-steps); ``plant_advance`` is the kernel
    call alone. The command frame is decoded outside both timings.
    """
    codec = Codec()
    sess = EcuSession(codec, "ukf")
    if observer == "filterpy":
        sess.core.ukf = FilterpyObserver(sess.core.op, quantisation_var(codec))  # type: ignore[assignment]
    cmd_id = codec.spec(dbc.BRAKE_CMD).frame_id
    run = 1
    sess.start(run, lockstep=True)
    plant = PlantCore(BUILTIN["high_mu"])
    rows: list[tuple] = []
    torque = 0.0
    st: dict[str, list[float]] = {"ecu_cycle": [], "plant_cycle": [], "plant_advance": []}
    for k in range(cycles):
        t0 = time.perf_counter()
        m = plant.sense()
        ws = codec.encode(dbc.WHEEL_SPEED, {"WheelSpeed_Omega": m.omega_radps}, counter=k % 16)
        la = codec.encode(dbc.LONG_ACCEL, {"LongAccel_Ax": m.a_mps2}, counter=k % 16)
        driver = plant.driver_demand_next()
        rows.append(plant.truth_row(torque, driver, "ecu"))
        t1 = time.perf_counter()
        plant.advance(torque)
        t2 = time.perf_counter()
        out = sess.on_frame(ws, k * 1e-3)
        out += sess.on_frame(la, k * 1e-3)
        t3 = time.perf_counter()
        for f in out:
            if f.arbitration_id == cmd_id:
                torque = float(codec.decode(f).signals["BrakeCmd_Torque"])
        st["plant_cycle"].append(t2 - t0)
        st["plant_advance"].append(t2 - t1)
        st["ecu_cycle"].append(t3 - t2)
        if plant.finished:
            plant = PlantCore(BUILTIN["high_mu"])
            run += 1
            sess.start(run, lockstep=True)
            torque = 0.0
    res: dict[str, Any] = {key: pct(v) for key, v in st.items()}
    res["cycles"] = cycles
    return res


def ecu_stages(cycles: int) -> dict[str, object]:
    """Per-cycle cost of decode, observer + control (EcuCore.cycle) and encode (high_mu)."""
    codec = Codec()
    plant = PlantCore(BUILTIN["high_mu"])
    core = make_core("ukf", codec)
    st: dict[str, list[float]] = {k: [] for k in ("decode", "observer_control", "encode")}
    for k in range(cycles):
        m = plant.sense()
        ws = codec.encode(dbc.WHEEL_SPEED, {"WheelSpeed_Omega": m.omega_radps}, counter=k % 16)
        la = codec.encode(dbc.LONG_ACCEL, {"LongAccel_Ax": m.a_mps2}, counter=k % 16)
        t0 = time.perf_counter()
        w = codec.decode(ws).signals["WheelSpeed_Omega"]
        a = codec.decode(la).signals["LongAccel_Ax"]
        t1 = time.perf_counter()
        out = core.cycle(CycleInput(float(w), float(a)))
        t2 = time.perf_counter()
        encode_outputs(codec, out, out.status, k % 16, k % 16, k % 16 if k % 20 == 0 else None)
        t3 = time.perf_counter()
        plant.advance(min(plant.driver_demand_next(), out.torque_Nm))
        for key, v in (("decode", t1 - t0), ("observer_control", t2 - t1), ("encode", t3 - t2)):
            st[key].append(v)
        if plant.finished:
            plant = PlantCore(BUILTIN["high_mu"])
            core.start()
    res: dict[str, object] = {k: pct(v) for k, v in st.items()}
    res["cycles"] = cycles
    return res


def ukf_vs_filterpy(steps: int) -> dict[str, object]:
    """One observer step alone, ours against filterpy on the same inputs (tests/test_ukf.py)."""
    op = ObserverParams()
    ours = ConstrainedUKF(op)
    ours.reset(92.0, 0.0, 27.0)
    ref = FilterpyObserver(op, (0.0, 0.0))
    ref.reset(92.0, 0.0, 27.0)
    t_ours, t_ref = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        ours.step(100.0, (90.0, -5.0))
        t1 = time.perf_counter()
        ref.step(100.0, (90.0, -5.0))
        t2 = time.perf_counter()
        t_ours.append(t1 - t0)
        t_ref.append(t2 - t1)
    o, r = pct(t_ours), pct(t_ref)
    return {
        "compiled_ukf": o,
        "filterpy_ukf": r,
        "speedup_median": round(r["p50_us"] / o["p50_us"], 1),
        "max_abs_diff_x": float(np.max(np.abs(ours.x - ref.x))),
    }


def compile_times() -> dict[str, object]:
    """Kernel compile (empty cache) vs load (warm cache) in a fresh process, twice.

    A private ``NUMBA_CACHE_DIR`` makes the first start really cold without touching the
    cache next to the sources.
    """
    code = (
        "import json, time\n"
        "t0 = time.perf_counter()\n"
        "from ecu_app import ukf\n"
        "t1 = time.perf_counter()\n"
        "w = ukf.warm_up()\n"
        "print(json.dumps({'import_s': round(t1 - t0, 3), 'warm_up_s': round(w, 3)}))\n"
    )
    res: dict[str, object] = {}
    with tempfile.TemporaryDirectory(prefix="abs-bench-numba-") as d:
        env = {**os.environ, "NUMBA_CACHE_DIR": d}
        for key in ("cold", "warm"):
            t0 = time.perf_counter()
            p = subprocess.run(
                [sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True
            )
            r = json.loads(p.stdout.strip().splitlines()[-1])
            r["process_s"] = round(time.perf_counter() - t0, 3)
            res[key] = r
    return res


def sil(mode: str, scenario: str, extra: list[str]) -> dict[str, Any]:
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


def realtime(duration_s: float) -> dict[str, object]:
    s = sil("realtime", "low_mu", ["--duration", str(duration_s)])
    t = s["timing"]
    return {
        "scenario": "low_mu",
        "cycles": s["cycles"],
        "deadline_miss_share": s["deadline_miss_share"],
        "deadline_misses": s["deadline_misses"],
        "late": s["late"],
        "missing": s["missing"],
        "rtt_us": t["plant"]["rtt_us"],
        "ecu_compute_us": t["ecu"].get("compute_us"),
        "stopping_distance_m": s["stopping_distance_m"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--realtime-s", type=float, default=10.0)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    res: dict[str, object] = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()}
    }
    print("bench: kernel compile cold/warm ...", file=sys.stderr)
    res["compile"] = compile_times()
    res["warm_up_s"] = round(ukf_mod.warm_up(), 3)
    print("bench: ECU and plant cycle in process ...", file=sys.stderr)
    ours = closed_loop_in_process(a.cycles)
    ref = closed_loop_in_process(a.cycles, observer="filterpy")
    res["in_process"] = {
        "ours": ours,
        "filterpy_observer": {"ecu_cycle": ref["ecu_cycle"], "cycles": ref["cycles"]},
        "ecu_cycle_ratio_p50": round(ref["ecu_cycle"]["p50_us"] / ours["ecu_cycle"]["p50_us"], 1),
    }
    res["ecu_stages"] = ecu_stages(a.cycles)
    print("bench: UKF step vs filterpy ...", file=sys.stderr)
    res["ukf_step"] = ukf_vs_filterpy(min(a.cycles, 2000))
    print("bench: lockstep sil high_mu ...", file=sys.stderr)
    s = sil("lockstep", "high_mu", [])
    res["lockstep"] = {
        "scenario": "high_mu",
        "cycles": s["cycles"],
        "wall_time_s": s["wall_time_s"],
        "realtime_factor": s["realtime_factor"],
    }
    if a.realtime_s > 0:
        print(f"bench: realtime sil low_mu for {a.realtime_s} s ...", file=sys.stderr)
        res["realtime"] = realtime(a.realtime_s)
    text = json.dumps(res, indent=2)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
