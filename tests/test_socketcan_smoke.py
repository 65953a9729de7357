"""Smoke tests of the real SocketCAN path: a kernel vcan0, python-can's
``socketcan`` interface and can-utils' ``candump`` / ``canplayer``.

They need a kernel with CAN support. On a host without one (no AF_CAN, or no
vcan0 interface) they are skipped, loudly; run them inside the VM instead::

    scripts/vcan_vm.sh pytest -m socketcan

Under the VM the CPU is emulated and slow, so every wait here is for an event
(a frame, a ready file) with a generous timeout, never a fixed sleep, and
receivers are always set up before anything is sent.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from socketcan_env import CHANNEL, skip_module_without_vcan0

# Slow emulated CPUs need long timeouts; a healthy run never waits this long.
RECV_TIMEOUT_S = 10.0
PROC_TIMEOUT_S = 60.0

# candump -l: "(1436509052.249713) vcan0 123#DEADBEEF", six fraction digits.
CANDUMP_LINE = re.compile(
    r"^\((?P<sec>\d{10,})\.(?P<usec>\d{6})\) (?P<iface>\S+) "
    r"(?P<id>[0-9A-F]{3}|[0-9A-F]{8})#(?P<data>(?:[0-9A-F]{2})*)$"
)


skip_module_without_vcan0(__name__)
pytestmark = pytest.mark.socketcan


def _bus(**kwargs: Any) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True, **kwargs)


@pytest.fixture
def rx_bus() -> Iterator[can.BusABC]:
    bus = _bus()
    yield bus
    bus.shutdown()


@pytest.fixture
def tx_bus() -> Iterator[can.BusABC]:
    bus = _bus()
    yield bus
    bus.shutdown()


def _drain(bus: can.BusABC) -> None:
    """Drop frames other tests may have left queued for this socket."""
    while bus.recv(timeout=0) is not None:
        pass


def _need_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found: install can-utils (apt-get install can-utils)")
    return path


def _wait_for(predicate: Callable[[], bool], what: str, timeout: float = PROC_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.02)


FRAMES = [
    can.Message(arbitration_id=0x123, data=bytes.fromhex("DEADBEEF"), is_extended_id=False),
    can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDE12, data=bytes(range(8)), is_extended_id=True),
    can.Message(arbitration_id=0x010, data=b"\x01\x02\x03", is_extended_id=False),
]


def _same_frame(got: can.Message, want: can.Message) -> bool:
    return (
        got.arbitration_id == want.arbitration_id
        and got.is_extended_id == want.is_extended_id
        and bytes(got.data) == bytes(want.data)
        and not got.is_error_frame
        and not got.is_remote_frame
    )


def test_python_can_send_receive_with_kernel_timestamps(
    rx_bus: can.BusABC, tx_bus: can.BusABC
) -> None:
    _drain(rx_bus)
    t_before = time.time()
    for msg in FRAMES:
        tx_bus.send(msg, timeout=RECV_TIMEOUT_S)
    got = [rx_bus.recv(timeout=RECV_TIMEOUT_S) for _ in FRAMES]
    t_after = time.time()

    assert all(m is not None for m in got), f"lost frames: {got}"
    for want, rcv in zip(FRAMES, got, strict=True):
        assert rcv is not None
        assert _same_frame(rcv, want), f"sent {want}, received {rcv}"
        assert rcv.channel == CHANNEL
        # The timestamp is the kernel's (SO_TIMESTAMP), on the wall clock:
        # set, inside the send/receive window, never running backwards.
        assert rcv.timestamp > 1_000_000_000, f"timestamp not set: {rcv.timestamp}"
        assert t_before - 0.01 <= rcv.timestamp <= t_after + 0.01, (
            f"kernel timestamp {rcv.timestamp:.6f} outside [{t_before:.6f}, {t_after:.6f}]"
        )
    stamps = [m.timestamp for m in got if m is not None]
    assert stamps == sorted(stamps), f"timestamps go backwards: {stamps}"

    # Without receive_own_messages the sender's socket does not see its frames.
    assert tx_bus.recv(timeout=0.2) is None


def test_kernel_filters_apply(tx_bus: can.BusABC) -> None:
    filtered = _bus(can_filters=[{"can_id": 0x010, "can_mask": 0x7FF, "extended": False}])
    try:
        _drain(filtered)
        for msg in FRAMES:
            tx_bus.send(msg, timeout=RECV_TIMEOUT_S)
        passed = filtered.recv(timeout=RECV_TIMEOUT_S)
        assert passed is not None and passed.arbitration_id == 0x010
        assert filtered.recv(timeout=0.3) is None, "a frame passed the kernel filter"
    finally:
        filtered.shutdown()


def _record_with_candump(folder: Path, send: list[can.Message], bus: can.BusABC) -> Path:
    """Send ``send`` on ``bus`` while ``candump -l`` records vcan0; return its log."""
    candump = _need_tool("candump")
    # -l writes candump-<date>.log into its working directory, after it has
    # bound its socket: the file's appearance is the ready signal.
    # -n makes it exit (and flush the log) after exactly that many frames.
    proc = subprocess.Popen(
        [candump, "-l", "-n", str(len(send)), CHANNEL],
        cwd=folder,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_for(
            lambda: any(folder.glob("candump-*.log")) or proc.poll() is not None,
            "candump's log file",
        )
        assert proc.poll() is None, f"candump exited early: {proc.communicate()[1]!r}"
        for msg in send:
            bus.send(msg, timeout=RECV_TIMEOUT_S)
        _, err = proc.communicate(timeout=PROC_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, f"candump failed: {err!r}"
    (log,) = folder.glob("candump-*.log")
    return log


def test_candump_records_frames_sent_by_python_can(tmp_path: Path, tx_bus: can.BusABC) -> None:
    t_before = time.time()
    log = _record_with_candump(tmp_path, FRAMES, tx_bus)
    t_after = time.time()

    lines = log.read_text().splitlines()
    assert len(lines) == len(FRAMES), lines
    stamps = []
    for line, want in zip(lines, FRAMES, strict=True):
        m = CANDUMP_LINE.match(line)
        assert m, f"not candump log format: {line!r}"
        assert m["iface"] == CHANNEL
        assert int(m["id"], 16) == want.arbitration_id
        assert len(m["id"]) == (8 if want.is_extended_id else 3)
        assert bytes.fromhex(m["data"]) == bytes(want.data)
        stamps.append(float(f"{m['sec']}.{m['usec']}"))
    assert stamps == sorted(stamps)
    assert t_before - 0.01 <= stamps[0], (stamps, t_before)
    assert stamps[-1] <= t_after + 0.01, (stamps, t_after)


@pytest.mark.parametrize(
    "timing",
    [["-t"], ["-t", "-g", "0"]],
    ids=["ignore-timestamps", "ignore-timestamps-no-gap"],
)
def test_canplayer_replays_file_onto_vcan0(
    tmp_path: Path, rx_bus: can.BusABC, timing: list[str]
) -> None:
    canplayer = _need_tool("canplayer")
    # Recorded a minute apart: with -t the gaps must not be replayed.
    lines = []
    for i, msg in enumerate(FRAMES):
        ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        data = bytes(msg.data).hex().upper()
        lines.append(f"({1436509052 + 60 * i}.249713) {CHANNEL} {ident}#{data}")
    trace = tmp_path / f"trace-{os.getpid()}.log"
    trace.write_text("\n".join(lines) + "\n")

    _drain(rx_bus)
    t0 = time.monotonic()
    done = subprocess.run(
        [canplayer, *timing, "-I", str(trace)],
        capture_output=True,
        text=True,
        timeout=PROC_TIMEOUT_S,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    got = [rx_bus.recv(timeout=RECV_TIMEOUT_S) for _ in FRAMES]
    elapsed = time.monotonic() - t0
    for want, rcv in zip(FRAMES, got, strict=True):
        assert rcv is not None, f"canplayer frame {want} not received"
        assert _same_frame(rcv, want), f"replayed {want}, received {rcv}"
        assert rcv.channel == CHANNEL
    assert rx_bus.recv(timeout=0.3) is None, "more frames than the trace holds"
    assert elapsed < 60, f"replay took {elapsed:.1f} s: the recorded gaps were replayed"


def test_candump_log_replays_through_canplayer(tmp_path: Path, tx_bus: can.BusABC) -> None:
    """The round trip the bench relies on: record with candump, replay with canplayer."""
    canplayer = _need_tool("canplayer")
    log = _record_with_candump(tmp_path, FRAMES, tx_bus)

    rx = _bus()
    try:
        _drain(rx)
        done = subprocess.run(
            [canplayer, "-t", "-I", str(log)],
            capture_output=True,
            text=True,
            timeout=PROC_TIMEOUT_S,
            check=False,
        )
        assert done.returncode == 0, done.stderr
        got = [rx.recv(timeout=RECV_TIMEOUT_S) for _ in FRAMES]
    finally:
        rx.shutdown()
    for want, rcv in zip(FRAMES, got, strict=True):
        assert rcv is not None and _same_frame(rcv, want), f"replayed {want}, received {rcv}"
