"""Two ``sil`` runs at once on the default settings never meet: each gets a udp port of its own.

Before, both used python-can's default port, one plant's handshake took over the other run's
ECU and both results were wrong (issue 11). Lockstep runs are deterministic, so each of two
simultaneous runs must write the very truth.csv a solo run writes.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

from clean_env import clean_env
from cli_helpers import abs_bench

ARGS = ("sil", "--mode", "lockstep", "--duration", "1.0", "--quiet", "--no-plots")
PORT = re.compile(r"^sil: bus: .*\bport=(\d+)", re.M)


def _start(out: Path, home: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [abs_bench(), *ARGS, "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=clean_env(home),  # no CAN_* variables, no python-can config: the defaults
        cwd=home,
    )


def _finish(proc: subprocess.Popen[str]) -> str:
    try:
        _, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    return err


def test_two_sil_runs_at_once_match_a_solo_run(tmp_path: Path) -> None:
    solo_err = _finish(_start(tmp_path / "solo", tmp_path))
    a, b = _start(tmp_path / "a", tmp_path), _start(tmp_path / "b", tmp_path)
    err_a, err_b = _finish(a), _finish(b)
    ports = [PORT.search(e) for e in (solo_err, err_a, err_b)]
    assert all(ports), (solo_err, err_a, err_b)
    assert ports[1] and ports[2] and ports[1].group(1) != ports[2].group(1)  # the bus is printed
    solo = (tmp_path / "solo" / "truth.csv").read_bytes()
    for name in ("a", "b"):
        assert (tmp_path / name / "truth.csv").read_bytes() == solo, name
        s = json.loads((tmp_path / name / "summary.json").read_text())
        assert s["aborted"] is None and s["deadline_misses"] == 0
        assert s["timing"]["ecu"]["cycles"] == s["cycles"] - 1  # one ECU served this plant
