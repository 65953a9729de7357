"""An environment a new user would have: no python-can config, no CAN_* variables."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from cli_helpers import abs_bench


def clean_env(home: Path, **extra: str) -> dict[str, str]:
    """``os.environ`` without CAN_* and with HOME at ``home`` (so no ~/can.conf, ~/.canrc)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(HOME=str(home), PYTHONUNBUFFERED="1", **extra)
    return env


def run_clean(
    *args: str, home: Path, cwd: Path | None = None, timeout: float = 120.0, **extra: str
) -> subprocess.CompletedProcess[str]:
    """The ``abs-bench`` console script in a clean environment."""
    return subprocess.run(
        [abs_bench(), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=clean_env(home, **extra),
        cwd=cwd,
        check=False,
    )
