"""Benchmark and acceptance experiment of ``fruittrack track-video`` (colour only; the CoTracker fruit-tracking paper).

Speed (default): per-stage milliseconds per frame, frames/s at 640x480 (wall clock and CPU time of this process:
on a shared machine the CPU figure is what 2 idle cores would give), peak memory, on a simulated row with the GT
boxes (so the detector costs nothing).

``--acceptance``: simulated rows (seeds 0, 1) with GT boxes (``gt/gt.txt``) and with the detector emulator at the
paper's quality (``det/det.txt``), for the SfM method and the 2D IoU baseline on the same boxes; HOTA/DetA/AssA,
IDF1, count error and the Sim(3) ATE; plus the colour-only run on TUM fr1/xyz. Writes
``benchmarks/results/track_video.json`` (appended) and ``track_video.md``.

    nice -n 15 .venv/bin/python benchmarks/bench_track_video.py [--frames 150] [--acceptance] [--seeds 0 1]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

# One BLAS thread (before numpy loads): on 2 shared cores OpenBLAS's threads spend more time synchronising than
# computing the bundle adjustment's vector operations (measured: BA 83 -> 33 ms/frame, same results). Set
# OPENBLAS_NUM_THREADS yourself to measure another setting.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, WORK, machine, peak_rss_mb, record, simulated_session  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared"
ROW_SETS = ("simulation.row_length_m=2.0",)


def run(seq: Path, out: Path, sets: list, det: Path | None, boxes: str = "det_file") -> dict:
    from fruittrack.config import load_config
    from fruittrack.evaluation import run_eval
    from fruittrack.monocular.pipeline import run_track_video

    cfg = load_config(None, sets + [f"monocular.boxes={boxes}"])
    c0 = time.process_time()
    res = run_track_video(seq, out, cfg, overwrite=True, det_path=det)
    cpu = time.process_time() - c0
    rep = run_eval(seq, out, cfg)
    m = json.loads((out / "eval" / "metrics.json").read_text())
    row = {"frames": res.frames, "fruits": res.fruits, "wall_fps": round(res.fps, 2),
           "cpu_fps": round(res.frames / cpu, 2) if cpu > 0 else None, "stage_ms": res.stage_ms}
    if rep.mot is not None:
        h = m["mot"]["hota"]
        row.update({"HOTA": 100 * h["HOTA"], "DetA": 100 * h["DetA"], "AssA": 100 * h["AssA"],
                    "IDF1": 100 * m["mot"]["identity"]["IDF1"], "IDSW": m["mot"]["clear"]["IDSW"],
                    "pred_count": m["counting"]["pred_count"], "gt_count": m["counting"]["gt_count"],
                    "count_error_percent": 100 * m["counting"]["relative_error"],
                    "duplicates": m["counting"]["duplicate_tracks"], "missed": m["counting"]["missed_fruits"]})
    if rep.trajectory is not None:
        t = m["trajectory"]
        row.update({"ate_m": t["ate_rmse_m"], "path_m": t["path_length_m"],
                    "ate_percent_of_path": 100 * t["ate_rmse_m"] / t["path_length_m"]})
    return row


def speed(frames: int) -> dict:
    seq = simulated_session(f"track_video_s0" if frames == 150 else f"track_video_speed_{frames}", frames, seed=0,
                            sets=ROW_SETS)[0]
    out = WORK / "track_video_runs" / "speed"
    r = run(seq, out, [], seq / "gt" / "gt.txt")
    return {"what": "speed, GT boxes", "frames": frames, **r, "peak_rss_mb": round(peak_rss_mb(), 1),
            "load_average": os.getloadavg(), "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS")}


def acceptance(seeds: list, tum_too: bool = True, row_length_m: float = 2.0) -> list:
    """The SfM method and the IoU baseline on GT and emulator boxes of each seed's row (``row_length_m``, the whole
    row at the simulator's speed and frame rate: 150 frames for 2 m), then the TUM colour-only run."""
    from fruittrack.config import SimulationConfig

    sim = SimulationConfig()
    frames = int(round(row_length_m / sim.speed_mps * sim.fps))
    name = "" if row_length_m == 2.0 else f"L{row_length_m:g}_"  # 2 m rows keep their cache name
    rows = []
    for seed in seeds:
        seq = simulated_session(f"track_video_{name}s{seed}", frames, seed=seed,
                                sets=(f"simulation.row_length_m={row_length_m}",))[0]
        for boxes_name, det in (("gt", seq / "gt" / "gt.txt"), ("emulator", seq / "det" / "det.txt")):
            for method in ("sfm", "iou"):
                out = WORK / "track_video_runs" / f"{name}s{seed}_{boxes_name}_{method}"
                r = run(seq, out, [f"monocular.method={method}"], det)
                rows.append({"seed": seed, "row_length_m": row_length_m, "boxes": boxes_name, "method": method,
                             **r})
                print(json.dumps(rows[-1]), flush=True)
    tum = SHARED / "data" / "tum_fr1_xyz"
    if tum_too and (tum / "rgb").is_dir():
        r = run(tum, WORK / "track_video_runs" / "tum", [], None, boxes="none")
        rows.append({"seed": None, "boxes": "none", "method": "sfm", "sequence": "tum_fr1_xyz", **r})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def markdown(rows: list, speed_row: dict | None, mach: dict | None = None) -> str:
    mach = mach or machine()
    seeds = " ".join(str(s) for s in sorted({r["seed"] for r in rows if r.get("seed") is not None}))
    lengths = ", ".join(f"{v:g}" for v in sorted({r.get("row_length_m", 2.0) for r in rows
                                                  if r.get("seed") is not None}))
    lines = ["# track-video (colour only): acceptance experiment", "",
             f"Command: `nice -n 10 .venv/bin/python benchmarks/bench_track_video.py --acceptance --seeds {seeds}` "
             f"(commit {mach.get('commit', '?')}, {mach.get('date', '?')}), then `--report` for this file.", "",
             f"Machine: {mach['cpu']}, {mach['cores']} cores (shared with other jobs; load average "
             f"{os.getloadavg()[0]:.1f} when written). Simulated rows: {lengths} m (150 frames per 2 m), 640x480, "
             "seeds as listed. "
             "Table 2 of the CoTracker fruit-tracking paper (MOrangeT oranges, YOLOv5 boxes): HOTA 47.5 on average, "
             "count error 11.3 % (all sequences).", "",
             "| row | boxes | method | HOTA | DetA | AssA | IDF1 | count (pred/GT) | count error | ATE / path |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        length = r.get("row_length_m", 2.0)
        name = r.get("sequence") or f"sim seed {r['seed']}" + ("" if length == 2.0 else f", {length:g} m")
        f = lambda k, d=1: "-" if r.get(k) is None else f"{r[k]:.{d}f}"  # noqa: E731
        cnt = "-" if r.get("pred_count") is None else f"{r['pred_count']}/{r['gt_count']}"
        ate = "-" if r.get("ate_percent_of_path") is None else f"{r['ate_percent_of_path']:.2f} %"
        lines.append(f"| {name} | {r['boxes']} | {r['method']} | {f('HOTA')} | {f('DetA')} | {f('AssA')} | "
                     f"{f('IDF1')} | {cnt} | {f('count_error_percent')} % | {ate} |")
    if speed_row:
        lines += ["", f"Speed (GT boxes, no detector; OPENBLAS_NUM_THREADS={speed_row.get('openblas_threads', '?')}): "
                      f"{speed_row['cpu_fps']} frames/s of CPU time, "
                      f"{speed_row['wall_fps']} frames/s wall clock at load {speed_row['load_average'][0]:.1f}; "
                      f"stages (ms/frame): {speed_row['stage_ms']}; peak RSS {speed_row['peak_rss_mb']} MB."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--acceptance", action="store_true")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--row-length-m", type=float, default=2.0, help="acceptance rows (the whole row is used)")
    ap.add_argument("--no-speed", action="store_true", help="skip the speed run")
    ap.add_argument("--no-tum", action="store_true", help="skip the TUM fr1/xyz run")
    ap.add_argument("--report", action="store_true",
                    help="only rewrite track_video.md from the latest records of results/track_video.json")
    a = ap.parse_args()
    if a.report:
        data = json.loads((RESULTS / "track_video.json").read_text())
        rows, sp, mach = {}, None, None
        for e in data:
            for r in e.get("acceptance", []):
                rows[(r.get("sequence"), r.get("row_length_m", 2.0), r["seed"], r["boxes"], r["method"])] = r
                mach = e.get("machine")
            sp = e.get("speed") or sp
        order = sorted(rows, key=lambda k: (k[0] is not None, k[1], k[2] if k[2] is not None else -1, k[3], k[4]))
        (RESULTS / "track_video.md").write_text(markdown([rows[k] for k in order], sp, mach))
        return
    entry = {}
    if not a.no_speed:
        s = speed(a.frames)
        print(json.dumps(s))
        entry["speed"] = s
    if a.acceptance:
        entry["acceptance"] = acceptance(a.seeds, not a.no_tum, a.row_length_m)
    record("track_video", entry)


if __name__ == "__main__":
    main()
