"""One step of a season: ``map`` of a row's first session or ``associate`` of a later one against the step before
it, skipped when its output folder holds a stamp equal to the one its inputs give now (the resumable pattern of
hloc: Sarlin et al. 2019, each stage's output kept and reused while its inputs are unchanged).

The stamp of a step names what its output depends on: the recording (every file's relative path, size and
modification time, hashed), the reference step's stamp (so a changed session reruns the rest of its row's chain),
the resolved configuration and the fruittrack version. It is written after the output folder, so a step cut short
leaves no stamp and runs again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

log = logging.getLogger(__name__)

STAMP = "stamp.json"
OK = ("ran", "skipped")  # a step whose output folder is usable


@dataclass(frozen=True)
class StepSpec:
    row: str
    session: str
    date: str
    path: Path  # the recording
    index: int  # position in the row's chain (0: map)
    out: Path  # the step's output folder
    log_path: Path

    @property
    def kind(self) -> str:
        return "map" if self.index == 0 else "associate"


@dataclass(frozen=True)
class StepRecord:
    """What became of one step: ``status`` ran / skipped (stamp matched) / failed / blocked (an earlier step of
    the row failed)."""

    row: str
    session: str
    date: str
    step: str
    status: str
    frames: int = 0
    fruits: int = 0
    seconds: float = 0.0
    digest: str = ""
    error: str = ""
    out: Optional[Path] = None

    @property
    def ok(self) -> bool:
        return self.status in OK

    def as_dict(self) -> dict:
        d = asdict(self)
        d["out"] = "" if self.out is None else str(self.out)
        return d


def sequence_index(path: Path) -> str:
    """A hash of every file of the recording ``path`` (a folder or one file): relative path, size and mtime."""
    h = hashlib.sha256()
    path = Path(path)
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for p in files:
        st = p.stat()
        h.update(f"{p.relative_to(path) if p != path else p.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def step_stamp(spec: StepSpec, config_yaml: str, reference_digest: Optional[str]) -> dict:
    from .. import __version__

    stamp = {"step": spec.kind, "session": str(spec.path), "sequence_index": sequence_index(spec.path),
             "reference": reference_digest, "config_sha256": hashlib.sha256(config_yaml.encode()).hexdigest(),
             "fruittrack": __version__}
    stamp["digest"] = hashlib.sha256(json.dumps(stamp, sort_keys=True).encode()).hexdigest()
    return stamp


def products(spec: StepSpec) -> tuple:
    """The files of a step's output that the season reads: a stamped folder without one of them runs again."""
    return ("summary.json", "fruits.csv", "map.npz", "map.png") + (
        ("associations.csv", "association.png") if spec.index else ())


def read_stamp(folder: Path) -> Optional[dict]:
    try:
        return json.loads((Path(folder) / STAMP).read_text())
    except (OSError, ValueError):
        return None


def error_line(e: BaseException) -> str:
    """``Type: first line of the message``: what the steps table and the closing summary say of a failure."""
    return f"{type(e).__name__}: {(str(e).splitlines() or [''])[0] or type(e).__name__}"


def run_step(spec: StepSpec, cfg, previous: Optional[StepRecord] = None) -> StepRecord:
    """Run (or skip) one step; never raises for the step's own failure: the record says what went wrong and the
    step's log file (``spec.log_path``) holds the traceback, so that the other rows go on."""
    base = dict(row=spec.row, session=spec.session, date=spec.date, step=spec.kind, out=spec.out)
    spec.log_path.parent.mkdir(parents=True, exist_ok=True)
    if spec.index > 0 and (previous is None or not previous.ok):
        why = "no reference" if previous is None else f"{previous.session} ({previous.step}) {previous.status}"
        record = StepRecord(**base, status="blocked", error=f"not run: {why}")
        spec.log_path.write_text(f"{spec.kind} {spec.session} of row {spec.row}: {record.error}\n")
        return record
    with StepLog(spec.log_path) as step_log:
        t0 = time.perf_counter()
        try:
            return _run_or_skip(spec, cfg, previous, base, step_log.logger, t0)
        except Exception as e:  # noqa: BLE001 - recorded in the steps table and the log, reported by the CLI
            step_log.file_only(f"{spec.kind} {spec.session} of row {spec.row} failed:\n{traceback.format_exc()}")
            return StepRecord(**base, status="failed", seconds=time.perf_counter() - t0, error=error_line(e))


def _run_or_skip(spec: StepSpec, cfg, previous, base: dict, step_log, t0: float) -> StepRecord:
    from ..config import dump_yaml
    from ..io import write_text_atomic
    from ..pipeline import run_associate, run_map

    stamp = step_stamp(spec, dump_yaml(cfg), None if previous is None else previous.digest)
    old = read_stamp(spec.out)
    if old == stamp and all((spec.out / name).is_file() for name in products(spec)):
        summary = json.loads((spec.out / "summary.json").read_text())
        step_log.info("skipped: %s holds the stamp of these inputs (%s)", spec.out, stamp["digest"][:12])
        return StepRecord(**base, status="skipped", frames=int(summary.get("frames", 0)),
                          fruits=int(summary.get("fruits", 0)), digest=stamp["digest"])
    step_log.info("%s %s of row %s: %s -> %s (%s)", spec.kind, spec.session, spec.row, spec.path, spec.out,
                  "no stamp" if old is None else "inputs changed")
    overwrite = old is not None or spec.out.exists()
    if spec.index == 0:
        result = run_map(spec.path, spec.out, cfg, overwrite=overwrite)
    else:
        result = run_associate(previous.out, spec.path, spec.out, cfg, overwrite=overwrite)
    write_text_atomic(spec.out / STAMP, json.dumps(stamp, indent=2) + "\n")
    step_log.info("%s", result.summary_line())
    return StepRecord(**base, status="ran", frames=result.frames, fruits=result.fruits,
                      seconds=time.perf_counter() - t0, digest=stamp["digest"])


class StepLog:
    """The package's log records of one step, at INFO and above, into its own file (in whichever process runs the
    step); the terminal's handler keeps the level the CLI gave it."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self) -> "StepLog":
        self.logger = log
        self.package = logging.getLogger("fruittrack")
        self.handler = logging.FileHandler(self.path, mode="w", encoding="utf-8")
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.handler.setLevel(logging.INFO)
        self.level = self.package.level
        self.package.addHandler(self.handler)
        self.package.setLevel(min(self.package.getEffectiveLevel(), logging.INFO))  # the CLI's handler keeps its own
        return self

    def file_only(self, message: str) -> None:
        """An error record for the step's log file alone (a traceback: the terminal gets the steps table's line)."""
        self.handler.handle(self.logger.makeRecord(self.logger.name, logging.ERROR, __file__, 0, message, (), None))

    def __exit__(self, *exc) -> None:
        self.package.removeHandler(self.handler)
        self.handler.close()
        self.package.setLevel(self.level)
