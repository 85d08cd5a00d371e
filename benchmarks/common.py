"""Shared helpers of the benchmark scripts: machine description, peak memory, result records."""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
WORK = ROOT / "benchmarks" / "work"  # simulated data cache (git-ignored)


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip()
    except OSError:
        commit = ""
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "system": f"{platform.system()} {platform.release()} {platform.machine()}",
            "date": time.strftime("%Y-%m-%d %H:%M:%S"), "commit": commit}


def peak_rss_mb() -> float:
    """Peak resident memory of this process (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def record(name: str, entry: dict) -> Path:
    """Append ``entry`` (with the machine) to benchmarks/results/<name>.json."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    data = json.loads(path.read_text()) if path.is_file() else []
    data.append({"machine": machine(), **entry})
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def simulated_session(name: str, frames: int, seed: int = 0, sessions: int = 1, sets: tuple = ()) -> list[Path]:
    """Simulate (once, cached under benchmarks/work) and return the session folders."""
    from fruittrack.config import load_config
    from fruittrack.simulation import simulate

    out = WORK / name
    paths = [out / f"session_{k}" for k in range(sessions)]
    if all((p / "params.yaml").is_file() for p in paths):
        return paths
    cfg = load_config(None, list(sets))
    return simulate(out, cfg, sessions=sessions, seed=seed, frames=frames, regime=None, contact_sheet=False,
                    overwrite=True, progress=None)


# Weekly visit dates of the simulated seasons (bench_season*.py): session k of a row is visited on DATES[k].
SEASON_DATES = ["2026-05-01", "2026-05-08", "2026-05-15", "2026-05-22", "2026-05-29", "2026-06-05", "2026-06-12"]


def write_season_manifest(path: Path, rows: dict) -> Path:
    """A ``fruittrack season`` manifest (CSV row,date,path): ``rows`` maps a row name to its session folders, in
    visit order, dated by :data:`SEASON_DATES`."""
    path.write_text("row,date,path\n" + "".join(f"{row},{SEASON_DATES[k]},{p}\n" for row, ps in rows.items()
                                                 for k, p in enumerate(ps)))
    return path
