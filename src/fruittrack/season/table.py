"""The season table: one line per fruit and visit of its row, from the step outputs.

Status, from what ``associate`` writes (``associations.csv``): at a row's first session every fruit of the map is
``present``; later, a fruit matched to the session before is ``present`` (with its ``displacement_m``), one without
a match ``new``, a fruit of the session before that was not found ``missing`` (``associate``'s missing), and from the
visit after that on ``harvested``: an id lost in the chain never comes back (the next session is associated with
the output that no longer holds it), so a second visit without it confirms it is gone. Sizes are left blank where
the fruit was not seen. Size columns are read from ``fruits.csv`` when the map writes them (``volume_m3``,
``hue_deg``); the hue falls back to ``map.npz`` (``fruit_hue_deg``).
"""

from __future__ import annotations

import csv
import io as _io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

COLUMNS = ["row", "fruit_id", "date", "session", "status", "diameter_m", "volume_m3", "hue_deg", "displacement_m"]
SIZE_COLUMNS = ("diameter_m", "volume_m3", "hue_deg")


@dataclass(frozen=True)
class Visit:
    row: str
    session: str
    date: str
    out: Path  # the step's output folder


def _csv_rows(path: Path) -> list[dict]:
    from ..io import read_csv_rows

    return read_csv_rows(path, f"the {path.name} of a map/associate output")


def _fruit_columns(out: Path) -> dict:
    """fruit id -> {diameter_m, volume_m3, hue_deg} as strings ('' where the map does not give it)."""
    fruits = {int(r["id"]): {c: (r.get(c) or "") for c in SIZE_COLUMNS} for r in _csv_rows(out / "fruits.csv")}
    if any(not f["hue_deg"] for f in fruits.values()):
        with np.load(out / "map.npz", allow_pickle=False) as z:
            if "fruit_hue_deg" in z.files:
                for fid, hue in zip(z["fruit_ids"].tolist(), z["fruit_hue_deg"].tolist()):
                    if fid in fruits and not fruits[fid]["hue_deg"] and np.isfinite(hue):
                        fruits[fid]["hue_deg"] = f"{hue:.2f}"
    return fruits


def row_lines(visits: list[Visit]) -> list[dict]:
    """The table lines of one row; ``visits`` are its sessions whose step finished, in chain order (a failed
    step's session and those after it get no lines: the steps table says why)."""
    lines: list[dict] = []
    gone: list[int] = []  # ids missing at an earlier visit
    for k, v in enumerate(visits):
        fruits = _fruit_columns(v.out)
        base = {"row": v.row, "date": v.date, "session": v.session}
        if k == 0:
            status = {fid: ("present", "") for fid in fruits}
        else:
            status = {int(r["id"]): ("present" if r["status"] == "matched" else r["status"], r["displacement_m"])
                      for r in _csv_rows(v.out / "associations.csv")}
        for fid in gone:
            lines.append({**base, "fruit_id": fid, "status": "harvested"})
        for fid, (st, disp) in status.items():
            sizes = fruits.get(fid, {}) if st != "missing" else {}
            lines.append({**base, "fruit_id": fid, "status": st, **sizes, "displacement_m": disp})
        gone += [fid for fid, (st, _) in status.items() if st == "missing"]
    return lines


def table_csv(lines: list[dict], row_order: list[str]) -> str:
    """The season table as CSV: rows in the manifest's order, then fruit id, then date."""
    rank = {r: i for i, r in enumerate(row_order)}
    buf = _io.StringIO()
    w = csv.DictWriter(buf, COLUMNS, lineterminator="\n", restval="")
    w.writeheader()
    for line in sorted(lines, key=lambda d: (rank[d["row"]], int(d["fruit_id"]), d["date"])):
        w.writerow(line)
    return buf.getvalue()
