"""A replay's files: report.json, report.txt and the decoded frames side by side as CSV."""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .. import dbc
from ..codec import Codec
from .keying import COMPARED, FrameStream


def write_outputs(
    out: Path,
    report: dict[str, Any],
    recorded: FrameStream,
    other: FrameStream,
    codec: Codec,
    dt: float,
    render: Callable[[dict[str, Any]], str],
    label: str = "replayed",
) -> list[Path]:
    """report.json, report.txt, commands.csv and estimates.csv; returns the paths written.

    ``render(report)`` is the readable text of report.txt (the CLI's ``format_report``).
    """
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fname in ((dbc.BRAKE_CMD, "commands.csv"), (dbc.ECU_ESTIMATE, "estimates.csv")):
        path = out / fname
        _write_csv(path, name, recorded, other, codec, dt, label, report.get("run_ids"))
        written.append(path)
    report["written"] = [str(p) for p in (out / "report.json", out / "report.txt", *written)]
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    (out / "report.txt").write_text(render(report) + "\n", encoding="utf-8")
    return [out / "report.json", out / "report.txt", *written]


def _write_csv(
    path: Path,
    name: str,
    recorded: FrameStream,
    other: FrameStream,
    codec: Codec,
    dt: float,
    label: str,
    report_run_ids: list[int | None] | None,
) -> None:
    sigs = [s.name for s in codec.spec(name).msg.signals]
    keys = sorted(
        k for k in set(recorded.frames) | set(other.frames) if k[2] == COMPARED.index(name)
    )
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(
            [
                "run_id",
                "cycle",
                "t_s",
                "recorded_timestamp",
                f"{label}_timestamp",
                "bytes_equal",
                *(f"{s}_{side}" for s in sigs for side in ("recorded", label)),
            ]
        )
        for k in keys:
            a, b = recorded.frames.get(k), other.frames.get(k)
            runs = report_run_ids or []
            row: list[Any] = [
                runs[k[0]] if 0 <= k[0] < len(runs) else k[0],
                k[1],
                f"{k[1] * dt:.6f}",
                f"{a.timestamp:.6f}" if a else "",
                f"{b.timestamp:.6f}" if b else "",
                int(a.data == b.data) if a and b else "",
            ]
            for s in sigs:
                row += [f"{a.signals[s]:.10g}" if a else "", f"{b.signals[s]:.10g}" if b else ""]
            w.writerow(row)
