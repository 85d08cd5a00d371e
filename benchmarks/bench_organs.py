"""Benchmark of ``fruittrack organs`` (issue 18), in parts of a few minutes each:

    nice -n 10 python benchmarks/bench_organs.py sim            # 3 plants x 3 epochs from survey positions
    nice -n 10 python benchmarks/bench_organs.py motion         # the same with a week's growth and turn
    nice -n 10 python benchmarks/bench_organs.py sensitivity --seed 0   # k and the graph radius, one at a time
    nice -n 10 python benchmarks/bench_organs.py sensitivity --seed 0 --leaves 30   # k on a crowded plant
    nice -n 10 python benchmarks/bench_organs.py real-tomato    # the four days; time per epoch, peak memory
    nice -n 10 python benchmarks/bench_organs.py real-maize

Each part appends to benchmarks/results/organs.json (with the machine and the command) and rewrites its section
of organs.md; the real parts copy their pictures to docs/organs_<plant>_<k>.png. Peak memory is the process's, so
each real part runs alone in its process. The scans of Chebrolu et al. 2021 are taken as centimetres
(organs.input_unit_m 0.01): the tomato is 30 units tall and its points 0.3-1 units apart at day 1-4.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ROOT, RESULTS, WORK, machine, peak_rss_mb, record  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "plants_4d"
REAL = {"tomato": ["03-05.xyz", "03-06.xyz", "03-08.ply", "03-10.ply"], "maize": ["03-13.ply"]}
# Per species, the error-class shape rules (docs/organs.md): a maize plant is 87 cm tall and its leaves are grass
# blades, 1:10-1:15 wide, up to ~80 cm long; the defaults (0.6 m, 0.15) are for dicot leaves like the tomato's.
SPECIES = {"tomato": {}, "maize": {"max_organ_length_m": 1.2, "min_width_ratio": 0.05}}
# The real scans are denser and their organs smaller than the defaults' (a laser at ~1 m, leaves of 5-30 cm):
# the voxel follows the rule in docs/organs.md (about a tenth of the narrowest leaf, here 2 cm leaflets: 2 mm)
# and the radii scale with it; k stays (with 4x the voxels per leaflet, k = 32 merged the tomato's top into 2
# organs on day 4: noisy normals of a real scan leave less margin than the simulator's).
FINE = {"voxel_size_m": 0.002, "normal_radius_m": 0.006, "graph_radius_m": 0.0045}


# Stronger change between epochs than the defaults (an hour to a day): a week of growth, leaves turning 0.15 rad.
MOTION = {"growth_fraction": 0.2, "turn_std_rad": 0.15, "elevation_std_rad": 0.1}


def _sim(seed: int, epochs: int, motion: bool = False, leaves: int | None = None) -> Path:
    from fruittrack.config import Config
    from fruittrack.simulation.plants import simulate_plants

    sim = WORK / f"plants_s{seed}_e{epochs}{'_motion' if motion else ''}{f'_l{leaves}' if leaves else ''}"
    if not (sim / f"epoch_{epochs - 1}" / "gt_leaves.csv").is_file():
        cfg = Config()
        for k, v in (MOTION if motion else {}).items():
            setattr(cfg.plant_simulation, k, v)
        if leaves:
            cfg.plant_simulation.leaves = leaves
        simulate_plants(sim, cfg, epochs=epochs, seed=seed, overwrite=True)
    return sim


def _scores(ev: dict) -> dict:
    return {"precision": [round(e["precision"], 4) for e in ev["epochs"]],
            "recall": [round(e["recall"], 4) for e in ev["epochs"]],
            "ari": [round(e["ari"], 4) for e in ev["epochs"]],
            "table_leaves": [e["table_leaves"] for e in ev["epochs"]],
            "max_length_error": round(max(e["max_length_error"] for e in ev["epochs"]), 4),
            "max_area_error": round(max(e["max_area_error"] for e in ev["epochs"]), 4),
            "links": ev["links"]}


def part_sim(entry: dict, motion: bool = False) -> None:
    """Survey positions (referencing included) of three plants over three epochs, default configuration."""
    from fruittrack.config import Config
    from fruittrack.evaluation.organs import evaluate_simulated
    from fruittrack.organs import run_organs

    rows = []
    for seed in (0, 1, 2):
        sim = _sim(seed, 3, motion)
        out = WORK / f"organs_sim_s{seed}{'_motion' if motion else ''}"
        t = time.perf_counter()
        r = run_organs([sim / f"epoch_{k}" for k in range(3)], out, Config(), overwrite=True)
        ev = evaluate_simulated(sim, out)
        rows.append({"seed": seed, "seconds": round(time.perf_counter() - t, 1),
                     "seconds_per_epoch_segment_match": [round(e.seconds["total"], 2) for e in r.epochs],
                     "referencing_mm": [[round(x, 2) for x in e] for e in ev["referencing_mm"]], **_scores(ev)})
        print(rows[-1], flush=True)
        if seed == 0 and not motion:
            for k in (0, 2):
                shutil.copy(out / f"epoch_{k}.png", ROOT / "docs" / f"organs_sim_{k}.png")
    present = sum(x["present"] for r in rows for x in r["links"])
    correct = sum(x["correct"] for r in rows for x in r["links"])
    entry["motion" if motion else "sim"] = {"simulation": MOTION if motion else "defaults", "runs": rows, "link_accuracy_all": round(correct / present, 4), "links_present": present,
                    "min_precision": min(min(r["precision"]) for r in rows),
                    "min_recall": min(min(r["recall"]) for r in rows),
                    "max_length_error": max(r["max_length_error"] for r in rows),
                    "max_area_error": max(r["max_area_error"] for r in rows)}


def part_sensitivity(entry: dict, seeds: tuple, leaves: int | None = None) -> None:
    """P/R, links and table errors against fh_k and graph_radius_m, one at a time around the defaults, on the
    true-frame clouds (gt_cloud.ply: the sweep is of the segmentation, not of the referencing)."""
    from fruittrack.config import Config
    from fruittrack.evaluation.organs import evaluate_simulated
    from fruittrack.organs import run_organs

    d = Config().organs
    grid = [("fh_k", k) for k in (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 256.0, 1024.0)]
    grid += [("graph_radius_m", r) for r in (0.005, 0.007, 0.012, 0.016)]
    rows = []
    if leaves:  # a crowded plant, whose leaves touch: the under-segmenting side of k
        grid = [g for g in grid if g[0] == "fh_k"]
    for seed in seeds:
        sim = _sim(seed, 3, leaves=leaves)
        for name, value in grid:
            c = Config()
            setattr(c.organs, name, value)
            out = WORK / "organs_sens"
            t = time.perf_counter()
            run_organs([sim / f"epoch_{k}" / "gt_cloud.ply" for k in range(2)], out, c, overwrite=True)
            ev = evaluate_simulated(sim, out)
            rows.append({"seed": seed, "leaves": leaves or c.plant_simulation.leaves, "fh_k": c.organs.fh_k, "graph_radius_m": c.organs.graph_radius_m,
                         "seconds": round(time.perf_counter() - t, 1), **_scores(ev)})
            print(rows[-1], flush=True)
    entry["sensitivity"] = {"defaults": {"fh_k": d.fh_k, "graph_radius_m": d.graph_radius_m,
                                         "voxel_size_m": d.voxel_size_m}, "rows": rows}


def part_real(entry: dict, name: str) -> None:
    from fruittrack.config import Config
    from fruittrack.organs import run_organs

    paths = [DATA / name / f for f in REAL[name]]
    if not all(p.is_file() for p in paths):
        entry[name] = "data not available"
        return
    res = {}
    for setting, overrides in (("fine", {**FINE, **SPECIES[name]}), ("default", SPECIES[name])):
        cfg = Config()
        cfg.organs.input_unit_m = 0.01
        for k, v in overrides.items():
            setattr(cfg.organs, k, v)
        out = WORK / f"organs_{name}_{setting}"
        t = time.perf_counter()
        r = run_organs(paths, out, cfg, overwrite=True)
        res[setting] = {"overrides": overrides, "seconds_total": round(time.perf_counter() - t, 2),
                        "peak_rss_mb": round(peak_rss_mb(), 1),
                        "epochs": [{"file": f, "points": int(len(e.points)), "voxels": len(e.segmentation.voxel_points),
                                    "fh_segments": e.segmentation.n_fh_segments,
                                    "merged_segments": e.segmentation.n_merged_segments, "organs": len(e.table),
                                    "error_class_share": round(float((e.organ_ids == 0).mean()), 3),
                                    "seconds": {k: round(v, 2) for k, v in e.seconds.items()}}
                                   for f, e in zip(REAL[name], r.epochs)],
                        "links": len(r.links)}
        print(setting, json.dumps(res[setting]), flush=True)
        if setting == "fine":
            for k in range(len(paths)):
                shutil.copy(out / f"epoch_{k}.png", ROOT / "docs" / f"organs_{name}_{k}.png")
    entry[name] = res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("part", choices=("sim", "motion", "sensitivity", "real-tomato", "real-maize"))
    ap.add_argument("--seed", type=int, default=0, help="sensitivity: the simulated plant")
    ap.add_argument("--leaves", type=int, default=None, help="sensitivity: leaves of the simulated plant")
    a = ap.parse_args()
    entry: dict = {"command": "nice -n 10 python benchmarks/bench_organs.py " + " ".join(sys.argv[1:])}
    t = time.perf_counter()
    if a.part in ("sim", "motion"):
        part_sim(entry, a.part == "motion")
    elif a.part == "sensitivity":
        part_sensitivity(entry, (a.seed,), a.leaves)
    else:
        part_real(entry, a.part.split("-", 1)[1])
    entry["seconds"] = round(time.perf_counter() - t, 1)
    record("organs", entry)
    md = RESULTS / "organs.md"
    text = md.read_text() if md.is_file() else "# organs benchmark (benchmarks/bench_organs.py)\n"
    title = " ".join(sys.argv[1:])
    head, sep, _ = text.partition(f"\n## {title}\n")
    tail = _.partition("\n## ")
    rest = ("\n## " + tail[2]) if tail[1] else ""
    section = (f"\n## {title}\n\n`{entry['command']}` on {json.dumps(machine())}\n\n```json\n"
               f"{json.dumps(entry, indent=1)}\n```\n")
    md.write_text(head + section + rest)


if __name__ == "__main__":
    main()
