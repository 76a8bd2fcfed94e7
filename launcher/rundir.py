"""The run directory both modes write: summary.json, events.jsonl, telemetry.csv (+ plots)."""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from launcher.virtual import TELEMETRY_COLUMNS


def write_run(out: Path, summary: dict[str, Any], events: list[dict], telemetry: list[tuple]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    with (out / "events.jsonl").open("w") as f:
        for e in sorted(events, key=lambda e: e["t"]):
            f.write(json.dumps(e, separators=(",", ":")) + "\n")
    with (out / "telemetry.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TELEMETRY_COLUMNS)
        w.writerows(telemetry)


def read_run(run: Path) -> tuple[dict[str, Any], list[dict], list[tuple]]:
    summary = json.loads((run / "summary.json").read_text())
    events = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines() if line]
    telemetry = []
    with (run / "telemetry.csv").open() as f:
        r = csv.reader(f)
        next(r)
        for row in r:
            telemetry.append((float(row[0]), int(row[1]), *map(float, row[2:8]), row[8], int(row[9])))
    return summary, events, telemetry
