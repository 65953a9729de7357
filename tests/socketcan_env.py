"""Whether a real SocketCAN vcan0 is here; the socketcan tests skip loudly when it is not."""

from __future__ import annotations

import contextlib
import socket
import sys
import warnings
from pathlib import Path

import pytest

CHANNEL = "vcan0"
SKIP_HINT = "run them with scripts/vcan_vm.sh pytest -m socketcan"


def no_vcan0_reason(channel: str = CHANNEL) -> str | None:
    """Why this host has no usable vcan0, or None when it has one."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel refuses AF_CAN sockets ({exc})"
    sock.close()
    if not Path(f"/sys/class/net/{channel}").exists():
        return f"no /sys/class/net/{channel} (ip link add dev {channel} type vcan)"
    return None


def skip_module_without_vcan0(module: str) -> None:
    """Skip the calling test module, saying so on stderr, as a warning and as the reason."""
    why = no_vcan0_reason()
    if why is None:
        return
    reason = f"no SocketCAN vcan0 on this host: {SKIP_HINT} ({why})"
    print(f"SKIP {module}: {reason}", file=sys.stderr)
    with contextlib.suppress(UserWarning):  # -W error must not turn the skip into a failure
        warnings.warn(reason, stacklevel=2)
    pytest.skip(reason, allow_module_level=True)
