"""Recording every frame a node sees, through python-can's writers.

The format follows the file suffix (python-can's ``can.Logger``): ``.log`` is the candump
format that can-utils reads. Frames are flushed often, so a crash or Ctrl-C loses at most the
last fraction of a second.
"""

from __future__ import annotations

import time
from pathlib import Path

import can

from .errors import ConfigError


class TraceRecorder:
    """Write frames to a log file; ``label`` is the interface name candump would write."""

    def __init__(self, path: Path, label: str = "vcan0", flush_every_s: float = 0.25) -> None:
        try:
            self.writer = can.Logger(str(path))
        except ValueError as e:
            raise ConfigError(f"cannot record to {path}: {e}") from e
        self.path = path
        self.label = label
        self.flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.count = 0

    def log(self, msg: can.Message, is_rx: bool = True) -> None:
        msg.channel = self.label
        msg.is_rx = is_rx
        self.writer.on_message_received(msg)
        self.count += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_every_s:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        f = getattr(self.writer, "file", None)
        if f is not None and not f.closed:
            f.flush()

    def close(self) -> None:
        self.writer.stop()
