"""SIGTERM and SIGHUP end a run like Ctrl-C: a complete run folder and no process left behind.

``plant`` turns the signal into the same path as Ctrl-C (summary marked ``interrupted``,
truth.csv with one row per counted cycle); ``ecu`` stops its loop and writes its report;
``sil`` passes the signal on to both, waits for them and still merges, tabulates and exits
130. A ``sil`` killed outright takes its children with it (they get SIGTERM from the kernel).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

from clean_env import clean_env
from cli_helpers import abs_bench

try:
    import psutil
except ImportError:  # pragma: no cover - psutil is in the test extras
    psutil = None


def _alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie counts as gone)."""
    if psutil is not None:
        try:
            return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _children(pid: int) -> list[int]:
    if psutil is not None:
        return [p.pid for p in psutil.Process(pid).children(recursive=True)]
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return [int(k) for k in kids] + [g for k in kids for g in _children(int(k))]


class _Reader:
    """Collects a child's stderr lines in a thread; ``wait_for`` blocks until one appears."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stderr is not None
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._t = threading.Thread(target=self._run, args=(proc.stderr,), daemon=True)
        self._t.start()

    def _run(self, stream) -> None:  # type: ignore[no-untyped-def]
        for line in stream:
            with self._cv:
                self.lines.append(line)
                self._cv.notify_all()

    def wait_for(self, text: str, timeout: float = 120.0) -> None:
        with self._cv:
            ok = self._cv.wait_for(lambda: any(text in ln for ln in self.lines), timeout)
        assert ok, f"{text!r} never appeared in:\n{''.join(self.lines)}"

    def text(self) -> str:
        self._t.join(timeout=10)
        return "".join(self.lines)


def _popen(args: list[str], home: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [abs_bench(), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(home),
        cwd=home,
    )


def _wait(proc: subprocess.Popen[str], timeout: float = 120.0) -> int:
    try:
        return proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _complete(out: Path) -> dict:
    """The run folder is consistent: summary marked, one truth row per cycle, a trace."""
    s = json.loads((out / "summary.json").read_text())
    assert s["aborted"] == "interrupted"
    rows = (out / "truth.csv").read_text().splitlines()
    assert s["cycles"] > 0 and len(rows) - 1 == s["cycles"]  # header + one row per cycle
    assert (out / "trace.log").stat().st_size > 0
    assert not list(out.glob("*.tmp"))  # written atomically
    return s


# realtime on ice: the stop takes several seconds, time enough to interrupt it; the progress
# lines (twice per simulated second) say when the manoeuvre is under way
RUN = ["--mode", "realtime", "--scenario", "low_mu", "--no-plots"]
UNDER_WAY = "plant: t= 0.50 s"


def test_sigterm_to_plant_and_sighup_to_ecu_started_by_hand(tmp_path: Path, udp_port: int):
    bus = ["--interface", "udp_multicast", "--bus-option", f"port={udp_port}"]
    report = tmp_path / "ecu_report.json"
    ecu = _popen(["ecu", *bus, "--report", str(report)], tmp_path)
    plant = _popen(["plant", *RUN, *bus, "--out", str(tmp_path / "run")], tmp_path)
    try:
        _Reader(ecu)
        plant_err = _Reader(plant)
        plant_err.wait_for(UNDER_WAY)
        plant.send_signal(signal.SIGTERM)
        assert _wait(plant) == 130, plant_err.text()
        ecu.send_signal(signal.SIGHUP)
        assert _wait(ecu, 30) == 0
    finally:
        for p in (plant, ecu):
            if p.poll() is None:
                p.kill()
                p.wait()
    _complete(tmp_path / "run")
    rep = json.loads(report.read_text())
    assert rep["cycles"] > 0
    assert "interrupted" in plant_err.text()


def test_sigterm_to_sil_is_passed_on_and_the_folder_completed(tmp_path: Path):
    out = tmp_path / "run"
    sil = _popen(["sil", *RUN, "--out", str(out)], tmp_path)
    try:
        err = _Reader(sil)
        err.wait_for(UNDER_WAY)
        kids = _children(sil.pid)
        assert len(kids) == 2, kids  # the plant and the ECU
        sil.send_signal(signal.SIGTERM)
        assert _wait(sil) == 130, err.text()
        stdout = sil.stdout.read() if sil.stdout else ""
    finally:
        if sil.poll() is None:
            sil.kill()
            sil.wait()
    assert not [k for k in kids if _alive(k)], "orphans left running"
    s = _complete(out)
    assert s["timing"]["ecu"].get("missing") is None  # the ECU wrote its report
    assert s["timing"]["ecu"]["cycles"] > 0
    assert "stopping distance" in stdout and "ABORTED: interrupted" in stdout


def test_a_killed_sil_takes_its_children_with_it(tmp_path: Path):
    out = tmp_path / "run"
    sil = _popen(["sil", *RUN, "--out", str(out)], tmp_path)
    try:
        err = _Reader(sil)
        err.wait_for(UNDER_WAY)
        kids = _children(sil.pid)
        assert len(kids) == 2, kids
        os.kill(sil.pid, signal.SIGKILL)
        sil.wait()
        deadline = time.monotonic() + 30
        while [k for k in kids if _alive(k)] and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [k for k in kids if _alive(k)], "orphans left running"
    finally:
        if sil.poll() is None:
            sil.kill()
            sil.wait()
    _complete(out)  # the plant got SIGTERM from the kernel and finished its folder


def test_sigterm_to_report_stops_the_run_and_still_writes_the_report(tmp_path: Path):
    out = tmp_path / "rep"
    args = ["report", "--scenario", "low_mu", "--strategy", "ukf", "--strategy", "locked"]
    rep = _popen([*args, "--mode", "realtime", "--no-plots", "--out", str(out)], tmp_path)
    try:
        _Reader(rep)
        # report runs sil --quiet: wait for truth rows instead (the header comes first)
        truth = out / "runs" / "low_mu-ukf" / "truth.csv"
        deadline = time.monotonic() + 120
        while len(truth.read_text().splitlines() if truth.exists() else []) < 2:
            assert time.monotonic() < deadline and rep.poll() is None, "the first run never began"
            time.sleep(0.1)
        kids = _children(rep.pid)
        assert len(kids) == 3, kids  # sil, its plant and its ECU
        rep.send_signal(signal.SIGTERM)
        assert _wait(rep) == 130
    finally:
        if rep.poll() is None:
            rep.kill()
            rep.wait()
    assert not [k for k in kids if _alive(k)], "orphans left running"
    _complete(out / "runs" / "low_mu-ukf")
    assert "ECU ready" in (out / "runs" / "low_mu-ukf" / "sil.log").read_text()
    assert not (out / "runs" / "low_mu-locked").exists()  # the second run never started
    assert (out / "results.csv").exists()
    assert "INTERRUPTED after 0 of 2 runs" in (out / "report.md").read_text()
