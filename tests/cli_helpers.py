"""Run the CLI the way a user does: the installed `abs-bench` console script."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

BIN = Path(sys.executable).parent / "abs-bench"


def abs_bench() -> str:
    exe = str(BIN) if BIN.exists() else shutil.which("abs-bench")
    assert exe, "abs-bench is not installed: pip install -e .[test]"
    return exe


def run_cli(*args: str, timeout: float = 300.0, cwd: Path | None = None):
    env = dict(os.environ)
    return subprocess.run(
        [abs_bench(), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=cwd,
        check=False,
    )


def sil_on(
    out: Path, bus: list[str], *args: str, mode: str = "lockstep", timeout: float = 300.0
) -> dict[str, Any]:
    """``abs-bench sil`` on the given bus options; its summary.json."""
    proc = run_cli(
        "sil", "--mode", mode, "--out", str(out), *bus, "--quiet", *args, timeout=timeout
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return dict(json.loads((out / "summary.json").read_text()))


def sil(out: Path, port: int, *args: str, timeout: float = 300.0) -> dict[str, Any]:
    """``abs-bench sil`` in lockstep on a private udp_multicast port."""
    bus = ["--interface", "udp_multicast", "--ignore-can-config", "--bus-option", f"port={port}"]
    return sil_on(out, bus, *args, timeout=timeout)
