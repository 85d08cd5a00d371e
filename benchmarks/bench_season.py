"""``fruittrack season`` on a simulated season: wall and CPU time with 1 and 2 workers, a resumed run, and the same
manifest on an existing Dask cluster (``--scheduler``); the tables of every run must be byte-identical.

    .venv/bin/python benchmarks/bench_season.py [--rows 2] [--sessions 4] [--frames 20] [--row-length-m 1.5]

Rows are simulated with seeds 0..rows-1 (growth, ripening, harvest and new fruits between sessions, regime easy),
cached under benchmarks/work. Each run is the CLI in a subprocess (its CPU time includes the Dask worker
processes). Appends to benchmarks/results/season.json and prints a Markdown table; give the load average beside
any figure (the script records it).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import ROOT, WORK, record, simulated_session, write_season_manifest  # noqa: E402

# This checkout's package, for the CLI subprocesses and for the cluster started here (its scheduler unpickles the
# tasks, so it needs the same fruittrack as the client).
sys.path.insert(0, str(ROOT / "src"))
os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT / "src"), os.environ.get("PYTHONPATH")) if p)



def children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(manifest: Path, out: Path, *args: str) -> dict:
    load = os.getloadavg()[0]
    cpu0, t0 = children_cpu_s(), time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "fruittrack.cli", "-q", "season", str(manifest), "--out", str(out),
                        *args], capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, children_cpu_s() - cpu0
    if p.returncode != 0:
        raise SystemExit(f"season {' '.join(args)} failed: {p.stderr.strip().splitlines()[-1:]}")
    return {"args": " ".join(args), "wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "load_before": load,
            "load_after": os.getloadavg()[0], "line": p.stdout.strip()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=2)
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--row-length-m", type=float, default=1.5)
    a = ap.parse_args()
    sets = ("simulation.mot_files=false", "simulation.fps=6", f"simulation.row_length_m={a.row_length_m}")
    rows = {f"r{seed}": simulated_session(f"season_s{seed}_f{a.frames}_{a.row_length_m}", a.frames, seed,
                                          a.sessions, sets) for seed in range(a.rows)}
    work = WORK / "season_runs"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    manifest = write_season_manifest(work / "season.csv", rows)
    runs = {"1 worker": run(manifest, work / "w1", "--workers", "1"),
            "2 workers": run(manifest, work / "w2", "--workers", "2"),
            "resumed (1 worker)": run(manifest, work / "w1", "--workers", "1")}
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        runs["--scheduler (2 workers)"] = run(manifest, work / "ws", "--scheduler", cluster.scheduler_address)
    tables = {k: (work / d / "season.csv").read_bytes() for k, d in (("w1", "w1"), ("w2", "w2"), ("ws", "ws"))}
    identical = len(set(tables.values())) == 1
    steps = a.rows * a.sessions
    path = record("season", {"rows": a.rows, "sessions": a.sessions, "frames": a.frames,
                             "row_length_m": a.row_length_m, "steps": steps, "tables_identical": identical,
                             "runs": runs})
    print(f"{a.rows} rows x {a.sessions} sessions x {a.frames} frames ({steps} steps); tables identical: "
          f"{identical}\n\n| run | wall s | CPU s (all processes) | load before/after | summary |\n"
          "|---|---|---|---|---|")
    for name, r in runs.items():
        print(f"| {name} | {r['wall_s']} | {r['cpu_s']} | {r['load_before']:.1f} / {r['load_after']:.1f} | "
              f"{r['line']} |")
    print(f"\nrecorded in {path}")


if __name__ == "__main__":
    main()
