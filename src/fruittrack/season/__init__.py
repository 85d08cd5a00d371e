"""``fruittrack season``: every row of a manifest mapped at its first session and associated along its later
sessions (Lobefaro et al. 2025, Sec. III-D to III-F, chained), into one season table, growth curves and a static
HTML report.

Rows are independent and sessions within a row a chain, so the steps run on Dask (a local cluster of worker
processes, or an existing cluster at ``scheduler``), or in this process for one worker; each step is skipped when
its stamp matches (:mod:`fruittrack.season.steps`). A failed step fails its row alone. Outputs in OUT:

- ``season.csv`` (:mod:`fruittrack.season.table`), ``steps.csv`` (what each step did, and why it failed),
  ``summary.json``, ``config.yaml``, ``report.html``, ``growth_summary.png``;
- ``rows/<row>/<session>/``: the step's map/associate output with its ``stamp.json``; ``rows/<row>/growth.png``;
- ``logs/<row>/<session>.log``: one log per step.
"""

from __future__ import annotations

import csv
import io as _io
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from ..errors import FruittrackError
from .manifest import Manifest, read_manifest
from .steps import StepRecord, StepSpec, error_line, run_step

log = logging.getLogger(__name__)

__all__ = ["run_season", "read_manifest", "SeasonResult", "SeasonError", "default_workers"]

STEP_COLUMNS = ["row", "date", "session", "step", "status", "frames", "fruits", "seconds", "error"]
Progress = Optional[Callable[[StepRecord, int, int], None]]  # (the step just finished, steps done, steps in all)


class SeasonError(FruittrackError):
    """Some rows of a season failed (the others' outputs are written)."""


@dataclass
class SeasonResult:
    out: Path
    records: list
    seconds: float
    workers: str
    failed_rows: list = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.records)

    @property
    def frames_run(self) -> int:
        return sum(r.frames for r in self.records if r.status == "ran")

    def summary(self) -> dict:
        return {"rows": len({r.row for r in self.records}), "steps": len(self.records),
                **{s: self.count(s) for s in ("ran", "skipped", "failed", "blocked")},
                "failed_rows": self.failed_rows, "frames_run": self.frames_run, "seconds": round(self.seconds, 3),
                "workers": self.workers}

    def summary_line(self) -> str:
        s = self.summary()
        fps = self.frames_run / self.seconds if self.seconds > 0 else 0.0
        return (f"{s['rows']} rows, {s['steps']} steps: {s['ran']} ran, {s['skipped']} skipped, {s['failed']} "
                f"failed, {s['blocked']} blocked; {fps:.1f} frames/s on {self.workers} -> {self.out}")

    def failure_line(self) -> str:
        bad = [r for r in self.records if r.status == "failed"]
        what = "; ".join(f"row {r.row} at {r.session} ({r.step}): {r.error}" for r in bad)
        return (f"{len(self.failed_rows)} of {len({r.row for r in self.records})} rows failed: {what} (see "
                f"{self.out / 'steps.csv'} and the logs)")


def default_workers(manifest: Manifest) -> int:
    """One worker process per CPU this process may use, and no more than there are rows (a row is a chain)."""
    from ..session import usable_cpus

    return max(1, min(usable_cpus(), len(manifest.rows)))


def step_specs(manifest: Manifest, out: Path) -> dict:
    """row -> its chain of steps."""
    return {row: [StepSpec(s.row, s.session, s.date, s.path, k, out / "rows" / row / s.session,
                           out / "logs" / row / f"{s.session}.log") for k, s in enumerate(sessions)]
            for row, sessions in manifest.rows.items()}


def run_season(manifest: Manifest, out: str | Path, cfg, workers: Optional[int] = None,
               scheduler: Optional[str] = None, progress: Progress = None) -> SeasonResult:
    """Run (or resume) a season into ``out``; returns what every step did. Raises only for problems of the whole
    season (configuration, output folder, scheduler); a step's failure is in its record."""
    from ..config import dump_yaml, validate
    from ..io import write_text_atomic

    validate(cfg)
    out = Path(out).absolute()  # the step specs travel to worker processes, whose folder may differ
    _prepare_out(out, manifest)
    specs = step_specs(manifest, out)
    workers = default_workers(manifest) if workers is None else workers
    t0 = time.perf_counter()
    if scheduler is None and workers == 1:
        records, where = _run_here(specs, cfg, progress), "1 worker (in process)"
    else:
        records, where = _run_dask(specs, cfg, workers, scheduler, progress)
    order = {(s.row, s.session): i for i, s in enumerate(s for chain in specs.values() for s in chain)}
    records.sort(key=lambda r: order[(r.row, r.session)])
    result = SeasonResult(out, records, time.perf_counter() - t0, where,
                          [row for row in specs if any(not r.ok for r in records if r.row == row)])
    write_text_atomic(out / "config.yaml", dump_yaml(cfg))
    _write_products(out, manifest, records)
    write_text_atomic(out / "summary.json", json.dumps(result.summary(), indent=2) + "\n")
    return result


def _prepare_out(out: Path, manifest: Manifest) -> None:
    """OUT is reused from run to run (that is what resumes), so it must be a season folder fruittrack wrote (or
    new), and touch neither the manifest nor any recording."""
    from ..errors import OutputError
    from ..io import write_text_atomic
    from ..safety import MARKER, MARKER_TEXT, check_output_location, is_fruittrack_output

    check_output_location(out, [("the manifest", manifest.path)] + [
        (f"the recording of row {s.row} {s.session}", s.path) for ss in manifest.rows.values() for s in ss])
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not is_fruittrack_output(out))):
        raise OutputError(f"{out}: exists and is not a fruittrack season folder (no {MARKER}); choose another "
                          "output folder")
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / MARKER, MARKER_TEXT)


def _run_here(specs: dict, cfg, progress: Progress) -> list:
    records, total = [], sum(len(c) for c in specs.values())
    for chain in specs.values():
        previous = None
        for spec in chain:
            previous = run_step(spec, cfg, previous)
            records.append(previous)
            if progress is not None:
                progress(previous, len(records), total)
    return records


def _run_dask(specs: dict, cfg, workers: int, scheduler: Optional[str], progress: Progress):
    """Each step a Dask task taking the record of the step before it in its row (the chain); rows run side by
    side. Worker processes have one thread each: the pipeline's own numpy/Open3D threads are the parallelism
    within a step."""
    from contextlib import ExitStack

    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise FruittrackError("fruittrack season with more than one worker needs Dask: pip install "
                              "'fruittrack[season]' (or dask distributed), or pass --workers 1") from None
    with ExitStack() as stack:
        if scheduler is not None:
            try:
                client = stack.enter_context(Client(scheduler, timeout="20s"))
            except (OSError, TimeoutError) as e:
                raise FruittrackError(f"--scheduler {scheduler}: cannot connect ({e})") from None
            where = f"the Dask cluster at {scheduler} ({len(client.scheduler_info()['workers'])} workers)"
        else:
            cluster = stack.enter_context(LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                       dashboard_address=None, silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
            where = f"{workers} Dask workers"
        futures = {}
        for chain in specs.values():
            previous = None
            for spec in chain:
                previous = client.submit(run_step, spec, cfg, previous, pure=False,
                                         key=f"fruittrack-season-{spec.row}-{spec.session}-{os.getpid()}-"
                                             f"{time.monotonic_ns()}")
                futures[previous] = spec
        records = []
        for future in as_completed(futures):
            records.append(_collect(future, futures[future]))
            if progress is not None:
                progress(records[-1], len(records), len(futures))
    return records, where


def _collect(future, spec: StepSpec) -> StepRecord:
    """A finished task's record; a task that died with its worker (killed, out of memory) or whose reference
    task did is recorded as failed, so that the other rows' records are kept."""
    try:
        return future.result()
    except Exception as e:  # noqa: BLE001 - becomes the step's failure in steps.csv and the closing summary
        return StepRecord(spec.row, spec.session, spec.date, spec.kind, "failed", out=spec.out,
                          error=f"Dask: {error_line(e)}")


def _write_products(out: Path, manifest: Manifest, records: list) -> None:
    """season.csv, steps.csv, the growth pictures and report.html from the records of every step."""
    from ..io import write_png, write_text_atomic
    from .report import growth_picture, report_html, summary_picture
    from .table import Visit, row_lines, table_csv

    rows, dates_of = {}, {}
    for row, sessions in manifest.rows.items():
        recs = [r for r in records if r.row == row]
        visits = [Visit(r.row, r.session, r.date, r.out) for r in recs if r.ok]
        rows[row] = row_lines(visits)
        dates_of[row] = [s.date for s in sessions]
        (out / "rows" / row).mkdir(parents=True, exist_ok=True)
        write_png(out / "rows" / row / "growth.png", growth_picture(rows[row], dates_of[row], f"row {row}"),
                  atomic=True)
    write_text_atomic(out / "season.csv", table_csv([ln for lines in rows.values() for ln in lines],
                                                    list(manifest.rows)))
    write_text_atomic(out / "steps.csv", _steps_csv(records))
    write_png(out / "growth_summary.png", summary_picture(rows, dates_of), atomic=True)
    write_text_atomic(out / "report.html", report_html(f"Season {manifest.path.stem}", records, rows, dates_of,
                                                       lambda p: os.path.relpath(out / p, out)))


def _steps_csv(records: list) -> str:
    buf = _io.StringIO()
    w = csv.DictWriter(buf, STEP_COLUMNS, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in records:
        w.writerow({**r.as_dict(), "seconds": f"{r.seconds:.2f}"})
    return buf.getvalue()
