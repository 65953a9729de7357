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


def sil(out: Path, port: int, *args: str, timeout: float = 300.0) -> dict[str, Any]:
    proc = run_cli(
        "sil",
        "--mode",
        "lockstep",
        "--out",
        str(out),
        "--interface",
        "udp_multicast",
        "--ignore-can-config",
        "--bus-option",
        f"port={port}",
        "--quiet",
        *args,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "summary.json").read_text())
