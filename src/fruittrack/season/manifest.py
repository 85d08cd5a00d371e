"""The season manifest: which recording of which row was driven on which date.

A YAML file (a list of entries, or a mapping with the list under ``sessions:``) or a CSV file with a header line;
each entry has ``row``, ``date`` (ISO ``YYYY-MM-DD``, or ``YYYY-MM-DDTHH:MM`` for several visits a day),
``path`` (the recording, relative to the manifest's folder
unless absolute) and optionally ``session`` (a name; default: the date). Within a row the sessions are ordered by
date: the first is mapped, each later one associated to the one before it.
"""

from __future__ import annotations

import datetime as _dt
import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

COLUMNS = ("row", "date", "path")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")  # row and session names become folder names
_EXPECTED = ("a season manifest (YAML list or CSV) with columns row, date (YYYY-MM-DD[THH:MM]), path and "
             "optionally session")


@dataclass(frozen=True)
class SessionEntry:
    row: str
    session: str
    date: str  # ISO YYYY-MM-DD
    path: Path  # absolute


@dataclass(frozen=True)
class Manifest:
    path: Path
    rows: dict  # row name -> tuple of SessionEntry, by date, rows in the manifest's order

    @property
    def n_steps(self) -> int:
        return sum(len(s) for s in self.rows.values())


def read_manifest(path: str | Path) -> Manifest:
    """The manifest at ``path``, checked; any problem is one :class:`InputError` naming the file and the entry."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"missing; expected {_EXPECTED}")
    entries = _read_csv(path) if path.suffix.lower() == ".csv" else _read_yaml(path)
    if not entries:
        raise InputError(path, f"no sessions; expected {_EXPECTED}")
    return _build(path, [_entry(path, k, e) for k, e in enumerate(entries, start=1)])


def _read_yaml(path: Path) -> list:
    from ..io import read_yaml

    data = read_yaml(path, _EXPECTED)
    if isinstance(data, dict) and set(data) == {"sessions"}:
        data = data["sessions"]
    if not isinstance(data, list) or not all(isinstance(e, dict) for e in data):
        raise InputError(path, f"expected {_EXPECTED}, got a YAML {type(data).__name__}")
    return data


def _read_csv(path: Path) -> list:
    import csv

    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            header = reader.fieldnames or []
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise InputError(path, f"unreadable ({e}); expected {_EXPECTED}") from None
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise InputError(path, f"header lacks {', '.join(missing)}; expected {_EXPECTED}")
    return rows


def _entry(path: Path, k: int, e: dict) -> SessionEntry:
    where = f"entry {k}"
    missing = [c for c in COLUMNS if e.get(c) in (None, "")]
    if missing:
        raise InputError(path, f"{where}: no {', '.join(missing)}; expected {_EXPECTED}")
    unknown = sorted(set(e) - {*COLUMNS, "session"})
    if unknown:
        raise InputError(path, f"{where}: unknown key(s) {', '.join(map(str, unknown))}; expected {_EXPECTED}")
    date = _iso_date(path, where, e["date"])
    row, session = str(e["row"]).strip(), str(e.get("session") or date.replace(":", "")).strip()
    for what, name in (("row", row), ("session", session)):
        if not _NAME.match(name):
            raise InputError(path, f"{where}: {what} {name!r} must be letters, digits, '.', '_' or '-' (it names "
                                   "a folder)")
    p = Path(str(e["path"]).strip()).expanduser()
    return SessionEntry(row, session, date, (p if p.is_absolute() else path.parent / p).absolute())


def _iso_date(path: Path, where: str, value) -> str:
    """``YYYY-MM-DD``, or ``YYYY-MM-DDTHH:MM[:SS]`` for more than one visit a day: one spelling, so that the
    strings sort in time (YAML gives an unquoted ISO date or time as a date or datetime already)."""
    if not isinstance(value, _dt.date):
        text = str(value).strip()
        try:
            value = _dt.datetime.fromisoformat(text) if len(text) > 10 else _dt.date.fromisoformat(text)
        except ValueError:
            raise InputError(path, f"{where}: date {text!r} is not YYYY-MM-DD or YYYY-MM-DDTHH:MM[:SS]") from None
    if not isinstance(value, _dt.datetime):
        return value.isoformat()
    if value.tzinfo is not None:
        raise InputError(path, f"{where}: date {value.isoformat()!r}: give local times without a time zone")
    return value.isoformat(timespec="seconds" if value.second else "minutes")


def _build(path: Path, entries: list) -> Manifest:
    rows: dict = {}
    for e in entries:
        rows.setdefault(e.row, []).append(e)
    for row, sessions in rows.items():
        for key in ("date", "session"):
            values = [getattr(s, key) for s in sessions]
            dup = sorted({v for v in values if values.count(v) > 1})
            if dup:
                raise InputError(path, f"row {row}: {key} {dup[0]} appears twice; each row has one session per "
                                       "date and distinct session names")
        sessions.sort(key=lambda s: s.date)
    return Manifest(path, {row: tuple(s) for row, s in rows.items()})
