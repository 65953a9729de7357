"""Regenerate the replay fixture: a lockstep high_mu run, rewritten the way `candump -l` writes.

    python tests/files/make_fixtures.py [--port 47123]

It records ``abs-bench sil --mode lockstep --scenario high_mu`` and rewrites its trace.log (the
bench's python-can writer) as can-utils' candump does: ``(%010lu.%06lu) vcan0 ID#DATA``, upper
case hex, no " R"/" T" direction suffix, in timestamp order (candump prints frames as the
kernel stamped them). Rerun it when an intended ECU change makes ``test_candump_fixture_*``
report a divergence: the fixture is a recording of one ECU build.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import can

HERE = Path(__file__).resolve().parent
FIXTURE = HERE / "high_mu_lockstep_candump.log"


def candump_line(msg: can.Message, iface: str = "vcan0") -> str:
    """One line as candump -l prints it (can-utils lib.c sprint_canframe, classical CAN)."""
    us = round(float(msg.timestamp) * 1e6)
    can_id = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    data = "R" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return f"({us // 1_000_000:010d}.{us % 1_000_000:06d}) {iface} {can_id}#{data}\n"


def write_candump(frames: list[can.Message], path: Path, iface: str = "vcan0") -> None:
    """Frames in timestamp order (stable), as candump -l would have logged them."""
    ordered = sorted(frames, key=lambda m: float(m.timestamp))
    path.write_text("".join(candump_line(m, iface) for m in ordered), encoding="ascii")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=47123, help="udp_multicast port for the run")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        exe = Path(sys.executable).parent / "abs-bench"
        subprocess.run(
            [
                str(exe),
                "sil",
                "--mode",
                "lockstep",
                "--scenario",
                "high_mu",
                "--out",
                str(run),
                "--interface",
                "udp_multicast",
                "--ignore-can-config",
                "--bus-option",
                f"port={a.port}",
                "--quiet",
            ],
            check=True,
        )
        frames = list(can.LogReader(str(run / "trace.log")))
    write_candump(frames, FIXTURE)
    print(f"wrote {FIXTURE} ({FIXTURE.stat().st_size} bytes, {len(frames)} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
