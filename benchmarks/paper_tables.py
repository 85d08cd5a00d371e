"""The six tables of Lobefaro et al. 2025 (and memory / scaling) on simulated glasshouse rows, in one command.

    .venv/bin/python benchmarks/paper_tables.py [--quick] [--seeds N] [--jobs 2] [--noise-runs 5] [--no-onnx]

Simulates rows at the paper's regimes (``easy``: ~3 cm mean fruit displacement between sessions, like its row-3
pairs; ``hard``: ~17 cm, like its row-4 pair), runs ``map`` on session 0 and ``associate`` of session 1 on that map
for every association method (``tracking.method`` centers2d / iou / centers3d) with two detectors (the YOLO emulator
at the paper's quality, and perfect GT masks), evaluates every run, repeats the associate runs under depth noise,
times the stages alone on the machine, and measures time and memory against row length in one subprocess per run.
Writes ``benchmarks/results/paper_tables{,_quick}.md`` and ``.json``. See benchmarks/README.md for what each table
means and how long it takes.

Simulated data are cached under ``benchmarks/work/paper_tables/sim`` keyed by the simulation settings and the
simulator's source; pipeline runs are redone on every invocation (they measure the library as it is).
Determinism: every run depends only on its data and configuration, so results do not depend on ``--jobs``
(timings aside).

This file is the command line; the benchmark lives in ``benchmarks/paper/``: ``figures`` (the paper's figures as
data), ``settings`` (regimes, variants, modes), ``runs`` (one simulation / run / timed run), ``runner`` (the process
pool, subprocesses, the library snapshot), ``experiments`` (the phases), ``aggregate`` (per-table figures) and
``render`` (one renderer per table).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import RESULTS  # noqa: E402
from paper.aggregate import aggregate, checks  # noqa: E402
from paper.experiments import run_all, scaling_phase  # noqa: E402
from paper.figures import ANCHORS, PAPER  # noqa: E402
from paper.render import render_markdown, render_scaling  # noqa: E402
from paper.runner import library_state, snapshot_library  # noqa: E402
from paper.runs import sim_spec, task_simulate, timed_worker  # noqa: E402
from paper.settings import BASE, mode_settings  # noqa: E402


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_args():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short rows, 1 seed: a smoke run of a few minutes")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per regime (full: 3, quick: 1)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes for independent runs (default 2)")
    ap.add_argument("--noise-runs", type=int, default=None, help="noise samples per level (full: 5, quick: 2)")
    ap.add_argument("--no-onnx", action="store_true", help="leave the ONNX YOLO timing out of Table II")
    ap.add_argument("--live-library", action="store_true",
                    help="import src/fruittrack directly instead of a snapshot taken at the start")
    ap.add_argument("--render", default=None, metavar="JSON",
                    help="only re-render the markdown (and tables) of an existing results .json")
    ap.add_argument("--scaling-only", action="store_true",
                    help="only the memory-and-time-against-row-length runs; appended to results/scaling.json")
    ap.add_argument("--_timed", default=None, help=argparse.SUPPRESS)
    return ap.parse_args()


def rerender(path: Path) -> None:
    """Re-render the markdown (and the tables) of a results .json, e.g. after a renderer change."""
    D = json.loads(path.read_text())
    R = {k: D[k] for k in ("info", "runs", "timing", "scaling")}
    R["gt_displacement"] = D.get("gt_displacement") or {
        r["regime"]: {"all": r["gt_m"]} for r in D["tables"]["table5"]}
    T = aggregate(R)
    C = checks(T)
    md = render_markdown(R, T, C)
    path.with_suffix(".md").write_text(md)
    D.update({"checks": C, "tables": T})
    path.write_text(json.dumps(D, indent=1, default=str) + "\n")
    log(f"re-rendered {path.with_suffix('.md')}")


def scaling_only(args) -> None:
    """Only the memory-and-time-against-row-length runs, appended to results/scaling.json."""
    from common import record

    S = mode_settings(args)
    long_spec = sim_spec(None, 0, S["long_row_m"], 1, None)
    task_simulate(long_spec)
    runs_dir = BASE / "runs" / f"{S['mode']}_scaling"
    runs_dir.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    scaling = scaling_phase(S, Path(long_spec["dir"]) / "session_0", runs_dir, log)
    shutil.rmtree(runs_dir, ignore_errors=True)
    md = "\n".join(render_scaling(scaling, S["long_row_m"]))
    path = record("scaling", {"benchmark": "scaling", "mode": S["mode"], "load_average_start": load,
                              "src_hash": library_state()["src_hash"], "runs": scaling})
    print(md + f"\nload average at the start {load[0]:.2f}; recorded in {path}")


def full_run(args, lib: Path | None) -> None:
    """Every phase, then results/paper_tables{,_quick}.md and .json."""
    R = run_all(args, log)
    R["info"]["library"] = {"snapshot": str(lib) if lib else None,
                            "working_tree_changed_during_run": R["info"].pop("library_changed_during_run")}
    S = R["info"]["settings"]
    S["jobs"] = args.jobs
    T = aggregate(R)
    C = checks(T)
    name = "paper_tables" if S["mode"] == "full" else "paper_tables_quick"
    RESULTS.mkdir(parents=True, exist_ok=True)
    md = render_markdown(R, T, C)
    (RESULTS / f"{name}.md").write_text(md)
    (RESULTS / f"{name}.json").write_text(json.dumps({"info": R["info"], "checks": C, "tables": T,
                                                      "timing": R["timing"], "scaling": R["scaling"],
                                                      "paper": PAPER, "anchors": ANCHORS, "runs": R["runs"],
                                                      "gt_displacement": R["gt_displacement"]},
                                                     indent=1, default=str) + "\n")
    log(f"wrote {RESULTS / (name + '.md')} and .json in {R['info']['wall_s'] / 60:.1f} min")
    print(md)


def main() -> None:
    args = parse_args()
    if args._timed is not None:  # the subprocess of one timed run (paper.runner.run_subprocess_worker)
        print(json.dumps(timed_worker(json.loads(args._timed))))
        return
    if args.render is not None:
        rerender(Path(args.render))
        return
    lib = None if args.live_library else snapshot_library()
    import fruittrack

    if args.scaling_only:
        scaling_only(args)
        return
    log(f"fruittrack from {Path(fruittrack.__file__).parent}")
    full_run(args, lib)


if __name__ == "__main__":
    main()
