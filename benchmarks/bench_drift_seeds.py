"""Map drift over simulated rows *and* over the odometry's own random seed: how much of a row's drift is the row.

    .venv/bin/python benchmarks/bench_drift_seeds.py [--scenes 10] [--regime easy] [--scene random]
        [--odometry-seeds 0 1 2] [--row-length-m 6] [--jobs 2] [--variant NAME SECTION.KEY=VALUE ...]
        [--skip-default] [--tag T]

The odometry draws one random point per voxel (``odometry`` ``Tuning.voxel_sample``, seeded by the config's
``seed``). A different seed is as good a run as the default one, so the spread of a row's drift over seeds is the
noise of the method on that row, and the worst row of one seed is a draw from it. For every scene of
``bench_scenes.py`` (same simulations, cached under ``benchmarks/work/scenes/sim``) and every odometry seed, this
runs ``fruittrack map`` on session 0 with GT masks and the scene's fruit gate, then each ``--variant`` (a name and
its ``--set`` items; the default configuration is the variant ``default``), and reports per scene the drift of
every seed (end-point drift, % of the path, ``evaluate_trajectory``), and per variant the mean, the 90th
percentile and the worst over all (scene, seed) runs, the number of runs above 1 %, and the worst scene's mean over
seeds. Writes ``benchmarks/results/drift_seeds<tag>.md`` / ``.json`` (with the machine). The session-11 figures
were taken with ``OPENBLAS_NUM_THREADS=1`` (the BLAS thread count is part of what a run's rounding depends on).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_scenes import BASE, _cli, _drift, simulate_scene  # noqa: E402
from common import RESULTS, machine  # noqa: E402


def run_one(job: dict) -> dict:
    sim = Path(job["sim"])
    gate = json.loads((sim / "scene.json").read_text())["depth_gate"]
    out = BASE / "drift_runs" / f"{sim.name}_{job['variant']}{job['tag']}_o{job['odometry_seed']}"
    sets = [f"dataset.depth_min_m={gate['suggested_depth_min_m']}",
            f"dataset.depth_max_m={gate['suggested_depth_max_m']}", f"seed={job['odometry_seed']}", *job["sets"]]
    code, err, secs = _cli(["map", str(sim / "session_0"), "--out", str(out), "--segmenter", "masks", "--overwrite",
                            *[a for s in sets for a in ("--set", s)]])
    drift = _drift(sim / "session_0", out) if code == 0 else None
    return {**job, "drift_percent": drift, "error": err if code else "", "seconds": round(secs, 1)}


def summarize(runs: list[dict]) -> dict:
    import numpy as np

    d = np.array([r["drift_percent"] if r["drift_percent"] is not None else np.inf for r in runs])
    per_scene: dict[str, list[float]] = {}
    for r, v in zip(runs, d):
        per_scene.setdefault(r["label"], []).append(float(v))
    worst_scene = max(per_scene, key=lambda k: float(np.mean(per_scene[k])))
    return {"runs": len(d), "mean": float(np.mean(d)), "p90": float(np.percentile(d, 90)), "worst": float(d.max()),
            "above_1_percent": int((d > 1.0).sum()), "worst_scene": worst_scene,
            "worst_scene_mean": float(np.mean(per_scene[worst_scene])),
            "scenes_mean_above_1_percent": sum(float(np.mean(v)) > 1.0 for v in per_scene.values())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--seeds", type=int, nargs="*", help="scene seeds (default 0..--scenes-1)")
    ap.add_argument("--regime", default="easy")
    ap.add_argument("--scene", default="random")
    ap.add_argument("--row-length-m", type=float, default=6.0)
    ap.add_argument("--odometry-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--variant", nargs="+", action="append", default=[], metavar="NAME [SET ...]")
    ap.add_argument("--skip-default", action="store_true", help="only the --variant runs")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--tag", default="")
    a = ap.parse_args(argv)
    variants = {} if a.skip_default else {"default": []}
    variants.update({v[0]: v[1:] for v in a.variant})
    seeds = a.seeds if a.seeds else list(range(a.scenes))
    t0 = time.time()
    sims = {s: simulate_scene(a.scene, s, a.regime, a.row_length_m, None)[0] for s in seeds}
    jobs = [{"label": f"{a.regime}_{a.scene}_s{s}", "sim": str(sims[s]), "variant": name, "sets": sets,
             "odometry_seed": o, "tag": a.tag}
            for name, sets in variants.items() for s in seeds for o in a.odometry_seeds]
    with ProcessPoolExecutor(a.jobs) as ex:
        runs = list(ex.map(run_one, jobs))
    res = {"machine": machine(), "args": vars(a), "minutes": round((time.time() - t0) / 60, 1), "variants": {}}
    lines = ["# Map drift over scenes and odometry seeds (`benchmarks/bench_drift_seeds.py`)", "",
             f"{len(seeds)} `{a.scene}` scenes ({a.regime}, {a.row_length_m:g} m rows), odometry seeds "
             f"{a.odometry_seeds}, GT masks, the scene's fruit gate. {res['machine'].get('cpu', '')}, "
             f"{res['minutes']} min.", ""]
    for name, sets in variants.items():
        vr = [r for r in runs if r["variant"] == name]
        s = summarize(vr)
        res["variants"][name] = {"sets": sets, "summary": s, "runs": vr}
        lines += [f"## {name}: `{' '.join(sets) or 'defaults'}`", "",
                  f"mean {s['mean']:.2f} %, p90 {s['p90']:.2f} %, worst {s['worst']:.2f} %, runs above 1 %: "
                  f"{s['above_1_percent']} of {s['runs']}; worst scene {s['worst_scene']} (mean "
                  f"{s['worst_scene_mean']:.2f} %), scenes whose mean is above 1 %: "
                  f"{s['scenes_mean_above_1_percent']}", "",
                  "| scene | " + " | ".join(f"seed {o}" for o in a.odometry_seeds) + " | mean |",
                  "|---|" + "---|" * (len(a.odometry_seeds) + 1)]
        for lab in dict.fromkeys(r["label"] for r in vr):
            ds = [r["drift_percent"] for r in vr if r["label"] == lab]
            cells = [f"{d:.2f}" if d is not None else "failed" for d in ds]
            ok = [d for d in ds if d is not None]
            lines.append(f"| {lab} | " + " | ".join(cells) + f" | {sum(ok) / max(len(ok), 1):.2f} |")
        lines.append("")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"drift_seeds{a.tag}.json").write_text(json.dumps(res, indent=1))
    (RESULTS / f"drift_seeds{a.tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
