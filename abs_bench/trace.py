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
    """Write frames to one or more log files; ``label`` is the interface name candump writes.

    The first path is the run's candump ``trace.log``; ``--log FILE`` adds another in any
    format python-can writes (by suffix: .log, .asc, .blf, .csv, .trc, ...).
    """

    def __init__(
        self, paths: Path | list[Path], label: str = "vcan0", flush_every_s: float = 0.25
    ) -> None:
        self.paths = [paths] if isinstance(paths, Path) else list(paths)
        self.writers = []
        for path in self.paths:
            try:
                self.writers.append(can.Logger(str(path)))
            except (ValueError, OSError) as e:
                raise ConfigError(f"cannot record to {path}: {e}") from e
        self.label = label
        self.flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self.count = 0
        self.error_frames = 0

    def log(self, msg: can.Message, is_rx: bool = True) -> None:
        msg.channel = self.label
        msg.is_rx = is_rx
        self.error_frames += int(msg.is_error_frame)
        for w in self.writers:
            w.on_message_received(msg)
        self.count += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_every_s:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Push text formats to disk; binary BLF is complete only after ``close()``."""
        for w in self.writers:
            f = getattr(w, "file", None)
            if f is not None and not f.closed and hasattr(f, "flush"):
                f.flush()

    def close(self) -> None:
        for w in self.writers:
            w.stop()
