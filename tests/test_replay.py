"""Replay: a recorded run against a fresh ECU, other writers' trace formats, errors, a bus.

One short lockstep run (0.6 s, ABS active from 0.09 s) is recorded once for the module and
replayed many ways; the shipped candump fixture is a whole high_mu run.
"""

from __future__ import annotations

import importlib.util
import io
import json
import random
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path
from types import ModuleType

import can
import pytest
from cli_helpers import abs_bench, run_cli, sil

from abs_bench import dbc
from abs_bench import replay as rp
from abs_bench.bus import UDP_DEFAULT_GROUP
from abs_bench.cli.format import format_report
from abs_bench.cli.replay import ecu_session_factory
from abs_bench.codec import Codec
from abs_bench.errors import FrameDecodeError
from abs_bench.params import ControllerParams

FILES = Path(__file__).resolve().parent / "files"
FIXTURE = FILES / "high_mu_lockstep_candump.log"
CANDUMP_L = re.compile(r"\(\d{10}\.\d{6}\) vcan0 [0-9A-F]{3}#(?:[0-9A-F]{2})*")


def _make_fixtures() -> ModuleType:
    """tests/files/make_fixtures.py, the candump writer the fixture was made with."""
    spec = importlib.util.spec_from_file_location("make_fixtures", FILES / "make_fixtures.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short lockstep run recorded by the bench's own writer (python-can, ' R'/' T')."""
    out = tmp_path_factory.mktemp("replay") / "run"
    port = random.randrange(50000, 60000, 2)  # conftest's udp_port range, for a module fixture
    summary = sil(out, port, "--scenario", "high_mu", "--duration", "0.6")
    assert summary["cycles"] > 500
    return out


def _replay(trace: Path, **kw) -> rp.ReplayResult:
    """``replay`` against the ECU as ``abs-bench replay`` builds it, unless a test injects one."""
    kw.setdefault("session_factory", ecu_session_factory())
    return rp.replay(trace, **kw)


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def _assert_identical(c: dict, cycles: int) -> None:
    assert c["verdict"] == "identical", c["first_divergence"]
    assert c["compared"][dbc.BRAKE_CMD] == cycles
    assert c["compared"][dbc.ECU_ESTIMATE] == (cycles + 19) // 20
    assert c["missing_in_replay"] == c["extra_in_replay"] == 0
    assert c["identical_frames"] == c["compared_total"]
    assert all(w["max_abs_diff"] == 0 for w in c["max_abs_diff"].values())


def _cycles(run: Path) -> int:
    """Sensor cycles in the run's trace: one ABS_BrakeCmd answers each."""
    wheel = f" {Codec().spec(dbc.WHEEL_SPEED).frame_id:03X}#"
    return (run / "trace.log").read_text().count(wheel)


def _error_line(proc: subprocess.CompletedProcess[str]) -> str:
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    last = [ln for ln in proc.stderr.splitlines() if ln.strip()][-1]
    assert last.startswith("error: "), proc.stderr
    return last


# ---------------------------------------------------------------------------- regression
def test_a_lockstep_run_replays_bit_exact(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "rp"
    proc = run_cli("replay", str(run / "trace.log"), "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "result: IDENTICAL (bit-exact)" in proc.stdout
    r = _report(out)
    _assert_identical(r["comparison"], _cycles(run))
    assert r["strategy"] == "ukf" and r["strategy_source"] == "the trace's ABS_EcuStatus"
    assert r["runs"][0]["lockstep"] is True and r["runs"][0]["ended"] is True
    assert r["ecu_reports"][0]["outcome"] == "finished"
    assert "BrakeCmd_CRC" in r["comparison"]["excluded_signals"]
    # the decoded outputs, recorded next to replayed, one row per cycle
    rows = (out / "commands.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert len(rows) == 1 + _cycles(run)
    i, j = header.index("BrakeCmd_Torque_recorded"), header.index("BrakeCmd_Torque_replayed")
    torques = [row.split(",") for row in rows[1:]]
    assert all(t[i] == t[j] for t in torques) and len({t[i] for t in torques}) > 10
    assert (out / "estimates.csv").read_text().count("\n") == 1 + (_cycles(run) + 19) // 20
    assert (out / "report.txt").read_text().startswith("replay: ")


def _kp_changed(kp: float) -> rp.SessionFactory:
    from ecu_app.core import EcuCore
    from ecu_app.session import EcuSession, quantisation_var

    def make(codec: Codec, strategy: str) -> EcuSession:
        s = EcuSession(codec, strategy)
        op = s.core.op
        s.core = EcuCore(
            strategy,
            observer=op,
            controller=ControllerParams(Kp_Nms_per_rad=kp, dt_s=op.dt_s),
            quantisation_var=quantisation_var(codec),
            torque_lsb=s.core.torque_lsb,
        )
        return s

    return make


def test_a_changed_controller_gain_is_found(run: Path, tmp_path: Path) -> None:
    assert ControllerParams().Kp_Nms_per_rad != -150.0
    res = _replay(run / "trace.log", session_factory=_kp_changed(-150.0))
    assert res.diverged
    c = res.report["comparison"]
    fd = c["first_divergence"]
    # only the PI's proportional path changed: the first difference is a torque, once ABS acts
    assert fd["kind"] == "value" and fd["message"] == dbc.BRAKE_CMD
    assert fd["signal"] == "BrakeCmd_Torque", fd
    assert fd["recorded"] != fd["replayed"]
    assert 0.05 < fd["t_s"] < 0.3
    assert re.search(r"trace\.log:\d+$", fd["where"])
    assert c["max_abs_diff"]["BrakeCmd_Torque"]["max_abs_diff"] >= 1.0
    assert c["max_abs_diff"]["BrakeCmd_EchoCounter"]["max_abs_diff"] == 0
    assert c["missing_in_replay"] == c["extra_in_replay"] == 0
    text = format_report(res.report)
    assert "result: DIVERGED" in text
    assert f"first divergence: t = {fd['t_s']:.3f} s" in text and "BrakeCmd_Torque" in text
    # the same ECU build, injected the same way, is bit-exact: the factory is not the cause
    assert not _replay(
        run / "trace.log", session_factory=_kp_changed(ControllerParams().Kp_Nms_per_rad)
    ).diverged


def _with_one_torque_changed(src: Path, dst: Path, by: float) -> tuple[int, float]:
    """Copy a trace with one recorded command re-encoded (valid CRC): (its line, old torque)."""
    codec = Codec()
    lines = src.read_text().splitlines(keepends=True)
    cmd_id = f"{codec.spec(dbc.BRAKE_CMD).frame_id:03X}#"
    hits = [i for i, ln in enumerate(lines) if f" {cmd_id}" in ln]
    i = hits[len(hits) // 3]
    msg = next(iter(can.io.CanutilsLogReader(io.StringIO(lines[i]))))
    d = codec.decode(msg)
    s = dict(d.signals)
    old = float(s["BrakeCmd_Torque"])
    s["BrakeCmd_Torque"] = old + by
    new = codec.encode(dbc.BRAKE_CMD, s, counter=d.counter)
    head, _, tail = lines[i].partition(cmd_id)
    rest = tail.split(maxsplit=1)
    lines[i] = (
        head + cmd_id + bytes(new.data).hex().upper() + (" " + rest[1] if len(rest) > 1 else "\n")
    )
    dst.write_text("".join(lines))
    return i + 1, old


def test_exit_status_and_tolerance(run: Path, tmp_path: Path) -> None:
    trace = tmp_path / "edited.log"
    line, old = _with_one_torque_changed(run / "trace.log", trace, by=1.0)
    proc = run_cli("replay", str(trace), "--out", str(tmp_path / "a"))
    assert proc.returncode == rp.EXIT_DIVERGED, proc.stdout + proc.stderr
    assert "error:" not in proc.stderr
    fd = _report(tmp_path / "a")["comparison"]["first_divergence"]
    assert (fd["signal"], fd["recorded"], fd["replayed"]) == ("BrakeCmd_Torque", old + 1, old)
    assert fd["where"].endswith(f"edited.log:{line}")
    # 1 Nm allowed on the torque; counters, flags and states stay exact
    for tol in (["--tolerance", "BrakeCmd_Torque=1"], ["--tolerance", "1.5"]):
        proc = run_cli("replay", str(trace), "--out", str(tmp_path / "b"), "--overwrite", *tol)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert "result: WITHIN TOLERANCE" in proc.stdout
    assert (
        "BrakeCmd_Counter"
        in _report(tmp_path / "b")["comparison"]["tolerance"]["discrete_signals_exact"]
    )
    assert f"{rp.EXIT_DIVERGED} they differ" in run_cli("replay", "--help").stdout
    assert "unknown signal" in _error_line(run_cli("replay", str(trace), "--tolerance", "Nope=1"))


# ---------------------------------------------------------------------------- other writers
def test_the_candump_fixture_replays_bit_exact(tmp_path: Path) -> None:
    """tests/files: a whole high_mu run as `candump -l` writes it (no direction suffix).

    It is a recording of one ECU build: after an intended change of the ECU's behaviour this
    reports the divergence, and `python tests/files/make_fixtures.py` records a new one.
    """
    lines = FIXTURE.read_text().splitlines()
    assert all(CANDUMP_L.fullmatch(ln) for ln in lines)
    assert FIXTURE.stat().st_size < 500_000
    proc = run_cli("replay", str(FIXTURE), "--out", str(tmp_path / "rp"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r = _report(tmp_path / "rp")
    assert r["format"] == "log, python-can CanutilsLogReader"
    _assert_identical(r["comparison"], r["runs"][0]["cycles"])
    assert r["runs"][0]["cycles"] > 2500  # the whole manoeuvre, down to standstill


def test_a_candump_rewrite_of_the_run_replays_bit_exact(run: Path, tmp_path: Path) -> None:
    """Another writer and another order: candump's timestamp order, not the plant's."""
    frames = list(can.LogReader(str(run / "trace.log")))
    _make_fixtures().write_candump(frames, tmp_path / "candump.log")
    res = _replay(tmp_path / "candump.log")
    _assert_identical(res.report["comparison"], _cycles(run))


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_asc_and_blf_round_trips(run: Path, tmp_path: Path, suffix: str) -> None:
    frames = list(can.LogReader(str(run / "trace.log")))
    path = tmp_path / f"trace{suffix}"
    with can.Logger(str(path)) as w:
        for m in frames:
            w.on_message_received(m)
    back = list(can.LogReader(str(path)))
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [
        (m.arbitration_id, bytes(m.data)) for m in frames
    ]
    # ASC keeps 1 us relative to its first frame, BLF absolute ns; the lockstep ECU runs on
    # the counters, so neither matters to the commands
    # (ASC's writer moves a timestamp older than its predecessor up to it: those are skipped)
    newest, rel = frames[0].timestamp, []
    for a, b in zip(frames, back, strict=True):
        if a.timestamp >= newest:
            newest = a.timestamp
            rel.append(b.timestamp - back[0].timestamp - (a.timestamp - frames[0].timestamp))
    assert len(rel) > len(frames) // 2 and max(abs(x) for x in rel) <= 1.5e-6
    proc = run_cli("replay", str(path), "--out", str(tmp_path / "rp"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    _assert_identical(_report(tmp_path / "rp")["comparison"], _cycles(run))


@pytest.mark.skipif(
    shutil.which("log2asc") is None, reason="log2asc not installed: apt-get install -y can-utils"
)
def test_log2asc_accepts_the_run_trace(run: Path, tmp_path: Path) -> None:
    """can-utils reads the bench's candump file; its ASC then replays bit-exact as well."""
    asc = tmp_path / "log2asc.asc"
    proc = subprocess.run(
        ["log2asc", "-I", str(run / "trace.log"), "-O", str(asc), "vcan0"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr
    ours = list(can.LogReader(str(run / "trace.log")))
    theirs = list(can.ASCReader(str(asc)))
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in theirs] == [
        (m.arbitration_id, bytes(m.data), m.is_rx) for m in ours
    ]
    res = _replay(asc)
    _assert_identical(res.report["comparison"], _cycles(run))


# ---------------------------------------------------------------------------- bad traces
def _garble(src: Path, dst: Path, kind: str) -> int:
    """Damage one line of a copy of ``src``; returns the damaged line's number."""
    lines = src.read_text().splitlines(keepends=True)
    n = 40
    if kind == "odd_hex":  # python-can alone would read two bytes here and carry on
        lines[n - 1] = lines[n - 1].replace("#", "#A", 1)
    elif kind == "garbage":
        lines[n - 1] = "(1797248301.1x2) vcan0 1Z0#zz\n"
    elif kind == "cut_timestamp":
        lines = lines[: n - 1] + ["(17972483\n"] + lines[n - 1 :]
    elif kind == "truncated_end":  # a crash mid-write: the last line lacks bytes and newline
        n = len(lines)
        lines[-1] = lines[-1][: lines[-1].index("#") + 5]
    dst.write_text("".join(lines))
    return n


@pytest.mark.parametrize("kind", ["odd_hex", "garbage", "cut_timestamp", "truncated_end"])
def test_a_garbled_line_is_a_clear_error_naming_it(run: Path, tmp_path: Path, kind: str) -> None:
    bad = tmp_path / f"{kind}.log"
    n = _garble(run / "trace.log", bad, kind)
    line = _error_line(run_cli("replay", str(bad), "--out", str(tmp_path / "rp")))
    assert line.startswith(f"error: {bad}:{n}: "), line
    with pytest.raises(FrameDecodeError, match=rf":{n}: "):
        _replay(bad)


def test_other_bad_inputs_are_one_line_errors(tmp_path: Path) -> None:
    def replay(*args: str) -> str:
        return _error_line(run_cli("replay", *args, "--out", str(tmp_path / "rp")))

    (tmp_path / "junk.blf").write_bytes(b"LOGG" + bytes(range(256)) * 4)
    assert "junk.blf" in replay(str(tmp_path / "junk.blf"))
    (tmp_path / "random.blf").write_bytes(random.Random(1).randbytes(3000))
    assert "random.blf" in replay(str(tmp_path / "random.blf"))
    (tmp_path / "t.xyz").write_text("x\n")
    assert ".asc" in replay(str(tmp_path / "t.xyz"))
    assert "trace not found" in replay(str(tmp_path / "none.log"))
    (tmp_path / "empty.log").write_text("")
    assert "no CAN frames" in replay(str(tmp_path / "empty.log"))
    assert "--onto-bus" in replay(str(FIXTURE), "--map", "vcan0=can0")
    assert not (tmp_path / "rp").exists()


# ---------------------------------------------------------------------------- onto a bus
class _Listener:
    """A second node on the bus that records every frame, as a bench's candump would."""

    def __init__(self, port: int) -> None:
        self.bus = can.Bus(
            interface="udp_multicast",
            channel=UDP_DEFAULT_GROUP,
            port=port,
            hop_limit=0,
            ignore_config=True,
        )
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="abs-bench-test-listener")
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(timeout=0.05)
            if m is not None:
                self.frames.append(m)

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self.bus.shutdown()


def _plant_frames(path: Path) -> list[tuple[int, bytes]]:
    codec = Codec()
    plant = {s.frame_id for s in codec.specs.values() if "Plant" in (s.msg.senders or [])}
    return [
        (m.arbitration_id, bytes(m.data))
        for m in can.LogReader(str(path))
        if m.arbitration_id in plant
    ]


def _bus(port: int) -> list[str]:
    return ["--interface", "udp_multicast", "--ignore-can-config", "--bus-option", f"port={port}"]


def test_onto_bus_reproduces_the_frames_in_order(run: Path, tmp_path: Path, udp_port: int) -> None:
    short = tmp_path / "short.log"
    short.write_text("".join((run / "trace.log").read_text().splitlines(keepends=True)[:600]))
    listener = _Listener(udp_port)
    try:
        proc = run_cli(
            "replay",
            str(short),
            "--onto-bus",
            "--out",
            str(tmp_path / "rp"),
            "--linger",
            "0.3",
            *_bus(udp_port),
        )
    finally:
        listener.close()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    sent = _plant_frames(short)
    assert [(m.arbitration_id, bytes(m.data)) for m in listener.frames] == sent
    r = _report(tmp_path / "rp")
    assert r["frames_sent"] == len(sent) and r["non_plant_frames"] == 600 - len(sent)
    t = r["timing_error_us"]
    assert t["count"] == len(sent)
    assert all(isinstance(t[k], float) for k in ("p50_us", "p99_us", "max_us"))
    assert t["p50_us"] <= t["p99_us"] <= t["max_us"]
    assert "send timing error (actual - intended, us)" in proc.stdout
    assert (tmp_path / "rp" / "answers.log").exists()
    assert r["comparison"] is None  # no ECU on this bus


def test_onto_bus_maps_interfaces_like_canplayer(run: Path, tmp_path: Path, udp_port: int) -> None:
    lines = (run / "trace.log").read_text().splitlines(keepends=True)[:200]
    two = tmp_path / "two.log"  # the same traffic seen on a second interface
    two.write_text("".join(ln + ln.replace(" vcan0 ", " vcan1 ") for ln in lines))
    listener = _Listener(udp_port)
    try:
        proc = run_cli(
            "replay",
            str(two),
            "--onto-bus",
            "--map",
            f"{UDP_DEFAULT_GROUP}=vcan1",
            "--out",
            str(tmp_path / "rp"),
            "--linger",
            "0.2",
            *_bus(udp_port),
        )
    finally:
        listener.close()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    n = len(_plant_frames(two)) // 2
    r = _report(tmp_path / "rp")
    assert r["skipped_unmapped"] == {"vcan0": n} and r["frames_sent"] == n
    assert r["routes"] == {"vcan1": f"udp_multicast {UDP_DEFAULT_GROUP}"}
    assert len(listener.frames) == n
    # canplayer's order is <write-if>=<log-if>; the other way round names no trace interface
    err = _error_line(
        run_cli(
            "replay",
            str(two),
            "--onto-bus",
            "--map",
            "vcan1=can0",
            "--out",
            str(tmp_path / "rp2"),
            *_bus(udp_port),
        )
    )
    assert "no interface 'can0'" in err and "vcan0, vcan1" in err


@pytest.mark.slow
def test_onto_bus_drives_a_live_ecu_to_the_recorded_answers(
    run: Path, tmp_path: Path, udp_port: int
) -> None:
    """Recorded plant traffic on a bus, a real ECU process answering: bit-exact in lockstep."""
    log = tmp_path / "ecu.log"
    with open(log, "w") as f:
        ecu = subprocess.Popen(
            [abs_bench(), "ecu", "--max-runs", "1", *_bus(udp_port)],
            stdout=f,
            stderr=subprocess.STDOUT,
        )
    try:
        t_end = time.monotonic() + 60
        while "waiting for the plant" not in log.read_text():
            assert ecu.poll() is None and time.monotonic() < t_end, log.read_text()
            time.sleep(0.05)
        proc = run_cli(
            "replay",
            str(run / "trace.log"),
            "--onto-bus",
            "--out",
            str(tmp_path / "rp"),
            *_bus(udp_port),
        )
        assert ecu.wait(timeout=30) == 0, log.read_text()
    finally:
        if ecu.poll() is None:
            ecu.terminate()
            ecu.wait(timeout=10)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r = _report(tmp_path / "rp")
    _assert_identical(r["comparison"], _cycles(run))
    assert r["answers_by_message"][dbc.BRAKE_CMD] == _cycles(run)
    answers = list(can.LogReader(str(tmp_path / "rp" / "answers.log")))
    assert len(answers) == r["answers_received"]
