"""Per-fruit size (issue 16, :mod:`fruittrack.fruit_size`) against the simulator's truth, and growth between sessions.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_fruit_size.py [--seeds 0,1,2] [--scenes default,random]
        [--frames 100] [--no-baseline] [--tag TAG]

Per scene and seed: ``fruittrack simulate --scene S --seed K --sessions 2 --frames N`` (growth between the sessions
by ``simulation.growth_fraction``), ``fruittrack map`` on session 0 and ``fruittrack associate`` of session 1 on that
map, GT-masks segmenter, the scene's fruit gate (``scene.json`` ``suggested_depth_*``, as bench_scenes.py) and
otherwise the default configuration. Every predicted fruit is matched to the GT fruit its masks cover in most frames
(:func:`fruittrack.evaluation.size.size_errors`); its ``fruits.csv`` ``diameter_m`` is compared with
``gt_fruits.csv`` (the mean of the fruit's three bounding-box extents; the simulated fruits are lobed, blocky
pepper shapes, not spheres).

Figures, over fruits seen in >= 10 frames (``n_views``), per session: median, p90 and worst |d - d_gt| / d_gt and the
share of fruits whose sphere fit was used (``quality`` ok). ``baseline``: the same map with every fit refused
(``measurement.max_radius_rel_std`` tiny), i.e. the silhouette estimate alone. Growth: GT fruits mapped in session 0
and present in session 1 that grew by >= 10 % (``grew``), with a prediction in both and associate's id equal to
the map's (a correct match): the share whose measured diameter grew (right sign). The worst scene is given beside
the pooled figures.
``measurement_ms``: the measurement stage of map's summary.json (stage_ms x frames; wall time, noisy under load).

Simulations are cached in ``benchmarks/work/fruit_size/``; writes ``benchmarks/results/fruit_size.md`` and
``fruit_size.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, ROOT, WORK, machine, record  # noqa: E402

MIN_VIEWS = 10


def ft(*args: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "fruittrack.cli", "-q", *args], check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def gate_sets(sim: Path) -> list[str]:
    scene = json.loads((sim / "scene.json").read_text())
    out = []
    for key, name in (("suggested_depth_min_m", "depth_min_m"), ("suggested_depth_max_m", "depth_max_m")):
        if scene.get(key) is not None:
            out += ["--set", f"dataset.{name}={scene[key]}"]
    return out


def session_stats(e) -> dict:
    m = e.n_views >= MIN_VIEWS
    err = e.relative_error[m]
    if not len(err):
        return {"fruits": 0}
    return {"fruits": int(m.sum()), "median": float(np.median(err)), "p90": float(np.percentile(err, 90)),
            "worst": float(err.max()), "ok_share": float((e.quality[m] == "ok").mean())}


def growth(e0, e1, gt0, gt1) -> dict:
    """Right-sign share among GT fruits that grew >= 10 % and were matched correctly."""
    d0 = dict(zip(gt0.ids.tolist(), gt0.diameter_m))
    d1 = {g: d for g, d, s in zip(gt1.ids.tolist(), gt1.diameter_m, gt1.status) if s == "present"}
    p0 = {g: (p, d) for g, p, d in zip(e0.gt_ids.tolist(), e0.pred_ids.tolist(), e0.diameter_m)}
    p1 = {g: (p, d) for g, p, d in zip(e1.gt_ids.tolist(), e1.pred_ids.tolist(), e1.diameter_m)}
    grew = [g for g in d1 if g in d0 and g in p0 and d1[g] >= 1.1 * d0[g]]  # ... and mapped in session 0
    both = [g for g in grew if g in p0 and g in p1 and p0[g][0] == p1[g][0]]
    right = [g for g in both if p1[g][1] > p0[g][1]]
    ratio = [(p1[g][1] / p0[g][1]) / (d1[g] / d0[g]) for g in both]
    return {"grew_10pct": len(grew), "matched": len(both), "right_sign": len(right),
            "share": len(right) / len(both) if both else None,
            "growth_ratio_error_median": float(np.median(np.abs(np.array(ratio) - 1))) if ratio else None}


def run_scene(scene: str, seed: int, frames: int, baseline: bool) -> dict:
    from fruittrack.evaluation.counting import read_gt_fruits
    from fruittrack.evaluation.size import size_errors

    sim = WORK / "fruit_size" / f"sim_{scene}_s{seed}_f{frames}"
    t_sim = 0.0
    if not (sim / "session_1" / "params.yaml").is_file():
        t_sim = ft("simulate", str(sim), "--sessions", "2", "--seed", str(seed), "--frames", str(frames),
                   "--scene", scene, "--no-contact-sheet", "--overwrite")
    runs = WORK / "fruit_size" / "runs" / f"{scene}_s{seed}"
    s0, s1 = sim / "session_0", sim / "session_1"
    sets = gate_sets(sim)
    t_map = ft("map", str(s0), "--out", str(runs / "map"), "--overwrite", *sets)
    t_assoc = ft("associate", str(runs / "map"), str(s1), "--out", str(runs / "assoc"), "--overwrite", *sets)
    e0, e1 = size_errors(s0, runs / "map"), size_errors(s1, runs / "assoc")
    summary = json.loads((runs / "map" / "summary.json").read_text())
    out = {"scene": scene, "seed": seed, "map": session_stats(e0), "associate": session_stats(e1),
           "growth": growth(e0, e1, read_gt_fruits(s0 / "gt_fruits.csv"), read_gt_fruits(s1 / "gt_fruits.csv")),
           "frames": summary["frames"],
           "measurement_ms": summary["stage_ms"].get("measurement", 0.0) * summary["frames"],
           "map_stage_ms_total": sum(summary["stage_ms"].values()) * summary["frames"],
           "seconds": {"simulate": round(t_sim, 1), "map": round(t_map, 1), "associate": round(t_assoc, 1)},
           "errors": {"map": [[int(g), float(d), float(t), int(v), str(q)] for g, d, t, v, q in
                              zip(e0.gt_ids, e0.diameter_m, e0.gt_diameter_m, e0.n_views, e0.quality)]}}
    if baseline:
        ft("map", str(s0), "--out", str(runs / "map_silhouette"), "--overwrite", *sets,
           "--set", "measurement.max_radius_rel_std=0.000000001")
        out["baseline_map"] = session_stats(size_errors(s0, runs / "map_silhouette"))
    return out


def measurement_cpu_ms(map_dir: Path, repeats: int = 5) -> dict:
    """CPU time (process_time) of the measurement stage redone on a finished map: grouping the map points by
    fruit, the sphere fits, volumes and hues (``pipeline.measure_fruits``), best of ``repeats``. The frames that saw
    each fruit are taken as first..last frame (the output does not keep them)."""
    from dataclasses import replace

    from fruittrack.config import load_config
    from fruittrack.fruit_size import group_by_label
    from fruittrack.outputs import read_map_output
    from fruittrack.pipeline import measure_fruits

    m = read_map_output(map_dir)
    cfg = load_config(map_dir / "config.yaml")
    f = replace(m.fruits, view_frames=[np.arange(a, b + 1) for a, b in zip(m.fruits.first_frame, m.fruits.last_frame)])
    T_cam = m.poses  # the base poses stand in for the camera's: the same work
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        measure_fruits(f, m.points, m.colors, group_by_label(m.labels, f.ids), T_cam, cfg.measurement)
        best = min(best, time.process_time() - t0)
    return {"fruits": len(f), "points": len(m.points), "frames": len(m.poses), "cpu_ms": round(1000 * best, 1)}


def pooled(rows: list) -> dict:
    """Error figures over the map sessions of all scenes, fruits seen in >= MIN_VIEWS frames."""
    errs = [abs(d - t) / t for r in rows for _, d, t, v, _ in r["errors"]["map"] if v >= MIN_VIEWS]
    if not errs:
        return {}
    e = np.array(errs)
    return {"fruits": len(e), "median": float(np.median(e)), "p90": float(np.percentile(e, 90)),
            "worst": float(e.max())}


def pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def write_md(rows: list, args, load: str, path: Path) -> None:
    m = machine()
    lines = ["# Per-fruit size from the map (issue 16)", "",
             f"`{' '.join(sys.argv)}` on {m['cpu']} ({m['cores']} cores), {m['date']}, commit {m['commit']}, "
             f"load before/after `{load}`.", "",
             f"Fruits seen in >= {MIN_VIEWS} frames; relative diameter error |d - d_gt| / d_gt in %; ok = share of "
             "fruits whose sphere fit was used (the rest keep the silhouette estimate); growth = right-sign share "
             "of GT fruits grown >= 10 % and matched correctly by associate.", "",
             "| scene | seed | fruits | median | p90 | worst | ok | assoc median | assoc p90 | silhouette median | "
             "grew >= 10 % | matched | right sign | measurement ms / map stages ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        a, b, g = r["map"], r["associate"], r["growth"]
        base = r.get("baseline_map", {})
        lines.append(f"| {r['scene']} | {r['seed']} | {a.get('fruits', 0)} | {pct(a.get('median'))} | "
                     f"{pct(a.get('p90'))} | {pct(a.get('worst'))} | {pct(a.get('ok_share'))} | "
                     f"{pct(b.get('median'))} | {pct(b.get('p90'))} | {pct(base.get('median'))} | "
                     f"{g['grew_10pct']} | {g['matched']} | {g['right_sign']} | "
                     f"{r['measurement_ms']:.0f} / {r['map_stage_ms_total']:.0f} |")
    p = pooled(rows)
    worst = max(rows, key=lambda r: r["map"].get("median", 0))
    right = sum(r["growth"]["right_sign"] for r in rows)
    matched = sum(r["growth"]["matched"] for r in rows)
    lines += ["", f"Pooled over all scenes (map sessions): {p.get('fruits', 0)} fruits, "
              f"median {pct(p.get('median'))} %, p90 {pct(p.get('p90'))} %, worst {pct(p.get('worst'))} %. "
              "Worst scene by median: "
              f"{worst['scene']} seed {worst['seed']} ({pct(worst['map'].get('median'))} %).",
              f"Growth right sign: {right} of {matched} matched fruits that grew >= 10 % "
              f"({pct(right / matched if matched else None)} %).", ""]
    path.write_text("\n".join(lines) + "\n")


def write_cpu(args) -> None:
    """``--cpu``: the measurement stage's CPU time on finished maps, appended to the results md."""
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    lines = ["", f"CPU time of the measurement stage (`{' '.join(sys.argv)}`, load `{load}`; best of 5, "
             "process_time):", "", "| map | frames | fruits | map points | measurement CPU ms |",
             "|---|---|---|---|---|"]
    for d in args.cpu:
        c = measurement_cpu_ms(d)
        lines.append(f"| {d.parent.name}/{d.name} | {c['frames']} | {c['fruits']} | {c['points']} | "
                     f"{c['cpu_ms']} |")
    path = RESULTS / ("fruit_size" + (f"_{args.tag}" if args.tag else "") + ".md")
    with open(path, "a") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--scenes", default="default,random")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--tag", default="")
    ap.add_argument("--cpu", nargs="*", type=Path, default=None, metavar="MAP_DIR",
                    help="Only time the measurement stage (CPU) on these map outputs and append to the results md.")
    args = ap.parse_args()
    if args.cpu is not None:
        write_cpu(args)
        return
    load0 = Path("/proc/loadavg").read_text().split()[:3]
    rows = []
    for scene in args.scenes.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            rows.append(run_scene(scene, seed, args.frames, not args.no_baseline))
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "errors"}), flush=True)
    load = f"{' '.join(load0)} / {' '.join(Path('/proc/loadavg').read_text().split()[:3])}"
    name = "fruit_size" + (f"_{args.tag}" if args.tag else "")
    write_md(rows, args, load, RESULTS / f"{name}.md")
    record(name, {"args": vars(args), "load": load, "rows": rows})


if __name__ == "__main__":
    main()
