"""Seed 000's six tables (and memory / scaling) on simulated glasshouse rows, in one command.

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
"""

from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import RESULTS, ROOT, WORK, machine  # noqa: E402

BASE = WORK / "paper_tables"
ONNX_MODEL = ROOT.parent / "shared" / "models" / "apple_yolov8n_seg.onnx"

# ------------------------------------------------------------------------------------------------ settings

REGIMES = {"easy": 0.03, "hard": 0.17}  # mean displacement between sessions (fruittrack.simulation.REGIMES)

# Association variants. "paper" variants are the rules of the paper / reference code; "fruittrack" is the default
# configuration of this package (post-session fragment merging, one-to-one Hungarian inter-session assignment).
VARIANTS = {
    "centers2d": {"label": "Centers2d", "method": "centers2d",
                  "sets": ["tracking.method=centers2d", "tracking.merge_fragments=false"]},
    "iou": {"label": "IoU", "method": "iou", "sets": ["tracking.method=iou", "tracking.merge_fragments=false"]},
    "centers3d_paper": {"label": "Centers3d, paper rule (greedy, no merging)", "method": "centers3d",
                        "sets": ["tracking.method=centers3d", "tracking.merge_fragments=false",
                                 "association.final_assignment=greedy"]},
    "centers3d": {"label": "Centers3d, fruittrack default (Ours)", "method": "centers3d",
                  "sets": ["tracking.method=centers3d"]},
    "centers2d_merge": {"label": "Centers2d + fragment merging", "method": "centers2d",
                        "sets": ["tracking.method=centers2d", "tracking.merge_fragments=true"]},
    "iou_merge": {"label": "IoU + fragment merging", "method": "iou",
                  "sets": ["tracking.method=iou", "tracking.merge_fragments=true"]},
}
BLOCKS = {
    "emulator": {"label": "YOLO emulator (recall 0.5, precision ~0.9)", "sets": ["segmentation.method=emulator"],
                 "variants": ["centers2d", "iou", "centers3d_paper", "centers3d", "centers2d_merge", "iou_merge"]},
    "masks": {"label": "GT masks (perfect detections)", "sets": ["segmentation.method=masks"],
              "variants": ["centers2d", "iou", "centers3d_paper", "centers3d"]},
}
OURS = "centers3d"  # the variant the noise runs, Table V and the headline comparisons use
CPU_PART = ("points", "odometry", "tracking", "mapping")  # the stages the reference's 17 ms/frame covers
NOISE_LEVELS = [(0.01, 0.05), (0.05, 0.10), (0.10, 0.30)]  # (sigma m, invalid fraction): paper Table VI


def mode_settings(args) -> dict:
    if args.quick:
        s = {"mode": "quick", "row_length_m": 1.5, "seeds": 1, "noise_runs": 2, "long_row_m": 3.0,
             "scaling_lengths_m": [1.0, 2.0, 3.0], "onnx_frames": 30}
    else:
        s = {"mode": "full", "row_length_m": 6.0, "seeds": 3, "noise_runs": 5, "long_row_m": 30.0,
             "scaling_lengths_m": [5.0, 10.0, 20.0, 30.0], "onnx_frames": 150}
    if args.seeds is not None:
        s["seeds"] = args.seeds
    if args.noise_runs is not None:
        s["noise_runs"] = args.noise_runs
    s["onnx"] = (not args.no_onnx) and ONNX_MODEL.is_file()
    return s


# ------------------------------------------------------------------------------------------------ the paper

# Seed 000, copied from its tables. Measured on the authors' real glasshouse data (different from ours).
PAPER = {
    "table1": {  # Acc [%], F1 [%] of fruit matching on the 3D maps
        "easy": {"pairs": ["June20-row3/June22-row3", "June20-row3/July07-row3", "June22-row3/July07-row3"],
                 "Ours": [(71.43, 60.00), (70.0, 66.67), (69.23, 66.67)],
                 "Riccardi [23]": [(66.67, 60.00), (33.33, 40.0), (25.0, 0.0)],
                 "Fusaro [6]": [None, (83.0, 0.0), (85.0, 0.0)]},
        "hard": {"pairs": ["June20-row4/June22-row4"], "Ours": [(38.89, 21.43)], "Riccardi [23]": [(37.04, 10.53)],
                 "Fusaro [6]": [None]},
    },
    "table2": {"CPU+GPU": {"hz": 19, "ms": 55, "hz_range": (17, 20), "ms_range": (51, 61)},
               "CPU only": {"hz": 10, "ms": 110, "hz_range": (9, 10), "ms_range": (105, 116)}},
    "table3": {  # association recall [%] per sequence (5 sequences), and detection precision / recall of YOLO
        "sequences": ["June20-row3", "June20-row4", "June22-row3", "June22-row4", "July07-row3"],
        "centers2d": [87.85, 83.31, 84.31, 83.65, 89.17],
        "iou": [87.78, 84.80, 83.78, 83.20, 89.61],
        "centers3d": [96.57, 92.92, 99.50, 94.54, 95.82],
        "det_precision": [94.21, 92.94, 90.48, 91.39, 84.88],
        "det_recall": [49.85, 46.27, 48.66, 50.39, 56.37],
    },
    "table4": {  # association recall, F1 [%]
        "easy": {"pairs": ["June20-row3/June22-row3", "June20-row3/July07-row3", "June22-row3/July07-row3"],
                 "centers2d": [(44.91, 61.99), (17.20, 29.35), (26.95, 42.45)],
                 "iou": [(51.88, 68.32), (33.53, 50.22), (37.16, 54.19)],
                 "centers3d": [(86.57, 92.80), (69.67, 82.12), (62.91, 77.24)]},
        "hard": {"pairs": ["June20-row4/June22-row4"], "centers2d": [(3.32, 6.43)], "iou": [(5.94, 11.21)],
                 "centers3d": [(15.11, 26.26)]},
    },
    "table5": {"easy": [("June20-row3/June22-row3", 2.95, 2.77), ("June20-row3/July07-row3", 4.44, 2.15),
                        ("June22-row3/July07-row3", 4.88, 3.19)],
               "hard": [("June20-row4/June22-row4", 17.64, 13.47)]},
    "table6": {  # per noise level: (recall, F1) [%]
        "easy": {"June20-row3/June22-row3": [(87.10, 93.11), (32.41, 48.95), (25.77, 40.98)],
                 "June20-row3/July07-row3": [(55.25, 71.18), (33.00, 49.62), (11.79, 21.09)],
                 "June22-row3/July07-row3": [(63.70, 77.82), (24.25, 39.04), (19.63, 32.81)]},
        "hard": {"June20-row4/June22-row4": [(15.83, 27.34), (7.80, 14.48), (5.10, 9.70)]},
    },
}

# The reference code (PRBonn/semantic-spatio-temporal-mapping, centers3d) run on this kind of simulated data on this
# kind of machine, as given in the issue.
ANCHORS = {
    "intra_recall": "97.1-97.4",
    "map_ms": "17 ms (58 Hz)",
    "drift": "0.57-0.61 m over 6 m",
    "inter_recall": {"easy": "10.3 (3 cm)", "hard": "26.3 (17 cm)"},
    "associate_hz": "7.1-7.5 Hz",
}


# ------------------------------------------------------------------------------------------------ small helpers


def _sha(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def simulator_source_hash() -> str:
    import fruittrack.simulation as sim_pkg  # the snapshot's when one was taken

    h = hashlib.sha1()
    for p in sorted(Path(sim_pkg.__file__).parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:10]


def mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def std(xs):
    xs = [x for x in xs if x is not None]
    return statistics.pstdev(xs) if len(xs) > 1 else (0.0 if xs else None)


def pct(v, digits=1):
    return "-" if v is None else f"{100 * v:.{digits}f}"


def pm(vals, digits=1, scale=100.0):
    """mean +- std over seeds, in percent by default."""
    vals = [v for v in vals if v is not None]
    if not vals:
        return "-"
    m, s = mean(vals) * scale, std(vals) * scale
    return f"{m:.{digits}f}" if len(vals) == 1 else f"{m:.{digits}f} ± {s:.{digits}f}"


def rng_str(vals, digits=1):
    vals = [v for v in vals if v is not None]
    if not vals:
        return "-"
    lo, hi = min(vals), max(vals)
    return f"{lo:.{digits}f}" if abs(hi - lo) < 10 ** -digits else f"{lo:.{digits}f}-{hi:.{digits}f}"


def md_table(header: list, rows: list) -> list:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if k == 0 else "---:" for k in range(len(header))) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


# ------------------------------------------------------------------------------------------------ simulation


def sim_spec(regime: str | None, seed: int, row_length_m: float, sessions: int, displacement_m: float | None):
    sets = [f"simulation.row_length_m={row_length_m}"]
    if displacement_m is not None:
        sets.append(f"simulation.displacement_m={displacement_m}")
    key = {"sets": sets, "seed": seed, "sessions": sessions, "simulator": simulator_source_hash()}
    name = f"{regime or 'long'}_{row_length_m:g}m_s{seed}_{_sha(key)}"
    return {"name": name, "sets": sets, "seed": seed, "sessions": sessions, "dir": str(BASE / "sim" / name)}


def task_simulate(spec: dict) -> dict:
    from fruittrack.config import load_config
    from fruittrack.simulation import simulate

    out = Path(spec["dir"])
    done = out / "DONE"
    if done.is_file():
        return {"cached": True, "seconds": json.loads(done.read_text())["seconds"], **spec}
    t0 = time.perf_counter()
    cfg = load_config(None, spec["sets"])
    simulate(out, cfg, sessions=spec["sessions"], seed=spec["seed"], frames=None, regime=None, contact_sheet=False,
             overwrite=True)
    sec = time.perf_counter() - t0
    done.write_text(json.dumps({"seconds": round(sec, 1), "spec": spec}) + "\n")
    return {"cached": False, "seconds": round(sec, 1), **spec}


def session_fingerprint(folder: Path) -> str:
    """Cheap content hash of a simulated session (GT files and three frames)."""
    h = hashlib.sha1()
    for name in ("gt_fruits.csv", "gt_poses.txt", "gt_labels.txt", "gt_T_scene_from_world.txt"):
        h.update((folder / name).read_bytes())
    stems = sorted(p.name for p in (folder / "rgb").iterdir())
    for s in {stems[0], stems[len(stems) // 2], stems[-1]}:
        for sub in ("rgb", "depth", "instances_masks"):
            p = folder / sub / s
            if p.is_file():
                h.update(p.read_bytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------ pipeline runs


def _eval_summary(rep) -> dict:
    d = rep.to_dict()
    out = {k: d.get(k) for k in ("detection", "association", "inter_association", "map", "runtime")}
    t = d.get("trajectory")
    if t:
        out["trajectory"] = {k: t.get(k) for k in ("frames", "path_length_m", "ate_rmse_m", "drift_m", "drift_deg",
                                                    "drift_percent", "kitti_trans_percent")}
    c = d.get("counting")
    if c:
        out["counting"] = {k: c.get(k) for k in ("gt_count", "pred_count", "pred_count_confirmed", "missed_fruits",
                                                  "duplicate_tracks", "spurious_tracks")}
    return out


def _n_observations(fruits_csv: Path) -> dict:
    with open(fruits_csv, newline="") as f:
        return {int(r["id"]): int(r["n_observations"]) for r in csv.DictReader(f)}


def _associations(path: Path, ref_fruits: Path, cur_fruits: Path, min_obs: int = 3) -> dict:
    """Matched displacements, all and of fruits observed >= min_obs times in both sessions (the emulator's false
    positives and stray fragments are one- or two-observation fruits)."""
    ref_n, cur_n = _n_observations(ref_fruits), _n_observations(cur_fruits)
    disp, conf, status = [], [], {"matched": 0, "new": 0, "missing": 0}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            status[r["status"]] = status.get(r["status"], 0) + 1
            if r["status"] == "matched" and r["displacement_m"]:
                disp.append(float(r["displacement_m"]))
                fid = int(r["id"])
                if ref_n.get(fid, 0) >= min_obs and cur_n.get(fid, 0) >= min_obs:
                    conf.append(float(r["displacement_m"]))
    return {"displacement_m": disp, "displacement_confirmed_m": conf, "status": status}


def task_run(t: dict) -> dict:
    """One ``map`` or ``associate`` run and its evaluation."""
    from fruittrack.config import load_config
    from fruittrack.evaluation import run_eval
    from fruittrack.pipeline import run_associate, run_map

    cfg = load_config(None, t["sets"])
    out = Path(t["out"])
    t0 = time.perf_counter()
    if t["kind"] == "map":
        res = run_map(Path(t["seq"]), out, cfg, overwrite=True)
        rep = run_eval(Path(t["seq"]), out, copy.deepcopy(cfg), overwrite=True)
    else:
        res = run_associate(Path(t["ref_out"]), Path(t["seq"]), out, cfg, overwrite=True)
        rep = run_eval(Path(t["seq"]), out, copy.deepcopy(cfg), ref_gt=Path(t["ref_seq"]), ref_pred=Path(t["ref_out"]),
                       overwrite=True)
    result = {"task": {k: v for k, v in t.items()}, "summary": res.summary(), "eval": _eval_summary(rep),
              "wall_s": round(time.perf_counter() - t0, 2)}
    if t["kind"] == "associate":
        result["associations"] = _associations(out / "associations.csv", Path(t["ref_out"]) / "fruits.csv",
                                               out / "fruits.csv")
    # map runs keep masks/ (the 2D associators read the reference's boxes from it)
    shutil.rmtree(out / "eval" / "mot", ignore_errors=True)
    return result


# ------------------------------------------------------------------------------------------------ subprocesses


def run_subprocess_worker(kind: str, spec: dict) -> dict:
    env = dict(os.environ)  # PYTHONPATH leads to the library snapshot
    p = subprocess.run([sys.executable, str(Path(__file__).resolve()), f"--_{kind}", json.dumps(spec)],
                       capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"{kind} worker failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------------ scheduling


class TaskError(RuntimeError):
    pass


def _guarded(fn_arg):
    """Run in the worker; return exceptions as text (library exceptions need not be picklable)."""
    import resource

    fn, arg = fn_arg
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    try:
        value = fn(arg)
    except BaseException:  # noqa: BLE001
        import traceback

        return False, traceback.format_exc()
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    if isinstance(value, dict):
        value["cpu_s"] = round((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), 2)
    return True, value


def _unwrap(tid: str, out):
    ok, value = out
    if not ok:
        raise TaskError(f"task '{tid}' failed:\n{value}")
    return value


def cpu_total(results: dict) -> float:
    return round(sum(v.get("cpu_s", 0.0) for v in results.values() if isinstance(v, dict)), 1)


class Runner:
    """Tasks with dependencies on a pool of ``jobs`` processes (in-process with jobs=1); results in task order."""

    def __init__(self, jobs: int, log):
        self.jobs = jobs
        self.log = log

    def run(self, tasks: list[dict]) -> dict:
        """tasks: {"id", "fn", "arg", "deps": [ids], "make": optional callable(results) -> arg}."""
        results: dict = {}
        pending = list(tasks)
        t_start = time.perf_counter()
        n_total = len(tasks)

        def ready(t):
            return all(d in results for d in t.get("deps", ()))

        def arg_of(t):
            return t["make"](results) if t.get("make") else t["arg"]

        if self.jobs <= 1:
            while pending:
                t = next(t for t in pending if ready(t))
                pending.remove(t)
                results[t["id"]] = _unwrap(t["id"], _guarded((t["fn"], arg_of(t))))
                self.log(f"[{len(results)}/{n_total} {time.perf_counter() - t_start:6.0f}s] {t['id']} "
                         f"(CPU {results[t['id']].get('cpu_s', 0):.0f} s)")
            return results
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=self.jobs, mp_context=mp.get_context("spawn")) as pool:
            running = {}
            while pending or running:
                for t in [t for t in pending if ready(t)]:
                    if len(running) >= self.jobs * 2:
                        break
                    pending.remove(t)
                    running[pool.submit(_guarded, (t["fn"], arg_of(t)))] = t
                if not running:
                    raise RuntimeError("dependency cycle or missing dependency: "
                                       + ", ".join(t["id"] for t in pending))
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in done:
                    t = running.pop(fut)
                    results[t["id"]] = _unwrap(t["id"], fut.result())
                    self.log(f"[{len(results)}/{n_total} {time.perf_counter() - t_start:6.0f}s] {t['id']} "
                             f"(CPU {results[t['id']].get('cpu_s', 0):.0f} s)")
        return results


# ------------------------------------------------------------------------------------------------ ground truth


def gt_displacements(s0: Path, s1: Path) -> list:
    """Table V from the ground truth: 3D distance between the positions of each row-0 fruit present (and visible) in
    both sessions, both mapped into the common scene frame with gt_T_scene_from_world.txt."""
    import numpy as np

    def fruits(folder):
        T = np.loadtxt(folder / "gt_T_scene_from_world.txt").reshape(4, 4)
        vis = {}
        with open(folder / "gt_visibility.csv", newline="") as f:
            for r in csv.DictReader(f):
                vis[int(r["id"])] = (int(r["row"]), int(r["frames_visible"]))
        out = {}
        with open(folder / "gt_fruits.csv", newline="") as f:
            for r in csv.DictReader(f):
                fid = int(r["id"])
                row, nvis = vis.get(fid, (None, 0))
                if r["status"] == "harvested" or row != 0 or nvis == 0:
                    continue
                p = np.array([float(r["x"]), float(r["y"]), float(r["z"]), 1.0])
                out[fid] = (T @ p)[:3]
        return out

    a, b = fruits(s0), fruits(s1)
    return [float(np.linalg.norm(a[i] - b[i])) for i in sorted(set(a) & set(b))]


# ------------------------------------------------------------------------------------------------ orchestration


def source_hash(pkg: Path) -> str:
    h = hashlib.sha1()
    for p in sorted(pkg.rglob("*.py")):
        h.update(str(p.relative_to(pkg)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def snapshot_library() -> Path:
    """Copy src/fruittrack to benchmarks/work/paper_tables/lib/<hash>/ and import it from there, in this process, the
    pool workers (spawn copies sys.path) and the subprocesses (PYTHONPATH): a run measures one version of the
    library even when src/ is edited while it runs."""
    pkg = ROOT / "src" / "fruittrack"
    for _ in range(5):
        h = source_hash(pkg)
        dest = BASE / "lib" / h
        if not (dest / "fruittrack" / "__init__.py").is_file():
            tmp = BASE / "lib" / f".{h}.{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(pkg, tmp / "fruittrack", ignore=shutil.ignore_patterns("__pycache__"))
            if source_hash(tmp / "fruittrack") != h:  # edited while copying: try again
                shutil.rmtree(tmp, ignore_errors=True)
                continue
            shutil.rmtree(dest, ignore_errors=True)
            tmp.rename(dest)
        if "fruittrack" in sys.modules:
            raise RuntimeError("fruittrack was imported before the snapshot")
        sys.path.insert(0, str(dest))
        os.environ["PYTHONPATH"] = str(dest) + os.pathsep + os.environ.get("PYTHONPATH", "")
        return dest
    raise RuntimeError("src/fruittrack keeps changing; cannot take a consistent snapshot")


def library_state(pkg: Path | None = None) -> dict:
    """Uncommitted changes under src/ and a hash of the library's source (to notice edits during a run)."""
    h = source_hash(pkg or (ROOT / "src" / "fruittrack"))
    try:
        st = subprocess.run(["git", "status", "--porcelain", "--", "src"], cwd=ROOT, capture_output=True,
                            text=True).stdout.split("\n")
        dirty = [line[3:] for line in st if line.strip()]
    except OSError:
        dirty = []
    return {"src_hash": h, "dirty_files": dirty, "dirty": bool(dirty)}


def default_frames(row_length_m: float) -> int:
    from fruittrack.config import load_config
    from fruittrack.simulation import default_frames as df

    return df(load_config(None, [f"simulation.row_length_m={row_length_m}"]).simulation)


def run_all(args, log) -> dict:
    S = mode_settings(args)
    seeds = list(range(S["seeds"]))
    runs_dir = BASE / "runs" / S["mode"]
    if runs_dir.exists():
        shutil.rmtree(runs_dir)
    runs_dir.mkdir(parents=True)
    t_all = time.perf_counter()
    S.update(library_state())
    info = {"settings": S, "machine": machine(), "command": " ".join(["benchmarks/paper_tables.py"] + sys.argv[1:]),
            "load_average_start": os.getloadavg(), "phases_s": {}}

    # ---- phase 1: simulate (cached)
    sims = {}
    for regime, disp in REGIMES.items():
        for s in seeds:
            sims[(regime, s)] = sim_spec(regime, s, S["row_length_m"], 2, disp)
    long_spec = sim_spec(None, 0, S["long_row_m"], 1, None)
    tasks = [{"id": "sim " + long_spec["name"], "fn": task_simulate, "arg": long_spec}]
    tasks += [{"id": "sim " + sp["name"], "fn": task_simulate, "arg": sp} for sp in sims.values()]
    t0 = time.perf_counter()
    sim_res = Runner(args.jobs, log).run(tasks)
    info["phases_s"]["simulate"] = round(time.perf_counter() - t0, 1)
    info["cpu_s"] = {"simulate": cpu_total(sim_res)}
    info["simulation"] = {k.split(" ", 1)[1]: {"cached": v["cached"], "seconds": v["seconds"]} for k, v in sim_res.items()}

    def sess(regime, s, k):
        return Path(sims[(regime, s)]["dir"]) / f"session_{k}"

    # session 0 does not depend on the displacement: one map run per seed serves both regimes when the data agree
    map_source = {}
    for s in seeds:
        same = session_fingerprint(sess("easy", s, 0)) == session_fingerprint(sess("hard", s, 0))
        for regime in REGIMES:
            map_source[(regime, s)] = "easy" if same else regime
    info["shared_session0"] = all(v == "easy" for v in map_source.values())

    # ---- phase 2: map / associate / eval for every block x variant, and the noise runs
    def base_sets(s, block, variant, noise_seed=None):
        return ([f"seed={s if noise_seed is None else noise_seed}", f"segmentation.emulator.seed={s}"]
                + BLOCKS[block]["sets"] + VARIANTS[variant]["sets"])

    tasks = []
    map_ids = {}
    for s in seeds:
        for src in sorted({map_source[(r, s)] for r in REGIMES}):
            for block, B in BLOCKS.items():
                for v in B["variants"]:
                    tid = f"map {src} s{s} {block} {v}"
                    map_ids[(src, s, block, v)] = tid
                    tasks.append({"id": tid, "fn": task_run, "arg": {
                        "kind": "map", "seq": str(sess(src, s, 0)), "out": str(runs_dir / f"map_{src}_s{s}_{block}_{v}"),
                        "sets": base_sets(s, block, v), "seed": s, "block": block, "variant": v, "regime_src": src}})
    for regime in REGIMES:
        for s in seeds:
            src = map_source[(regime, s)]
            for block, B in BLOCKS.items():
                for v in B["variants"]:
                    mid = map_ids[(src, s, block, v)]
                    tasks.append({"id": f"associate {regime} s{s} {block} {v}", "fn": task_run, "deps": [mid], "arg": {
                        "kind": "associate", "seq": str(sess(regime, s, 1)), "ref_seq": str(sess(src, s, 0)),
                        "ref_out": str(runs_dir / f"map_{src}_s{s}_{block}_{v}"),
                        "out": str(runs_dir / f"assoc_{regime}_s{s}_{block}_{v}"), "sets": base_sets(s, block, v),
                        "regime": regime, "seed": s, "block": block, "variant": v}})
    noise_seed0 = seeds[0]
    for regime in REGIMES:
        src = map_source[(regime, noise_seed0)]
        mid = map_ids[(src, noise_seed0, "emulator", OURS)]
        for li, (sigma, inv) in enumerate(NOISE_LEVELS):
            for j in range(S["noise_runs"]):
                sets = base_sets(noise_seed0, "emulator", OURS, noise_seed=1000 + j) + [
                    f"dataset.noise_sigma_m={sigma}", f"dataset.noise_invalid_fraction={inv}"]
                tasks.append({"id": f"noise {regime} L{li} n{j}", "fn": task_run, "deps": [mid], "arg": {
                    "kind": "associate", "seq": str(sess(regime, noise_seed0, 1)), "ref_seq": str(sess(src, noise_seed0, 0)),
                    "ref_out": str(runs_dir / f"map_{src}_s{noise_seed0}_emulator_{OURS}"),
                    "out": str(runs_dir / f"noise_{regime}_L{li}_n{j}"), "sets": sets, "regime": regime,
                    "seed": noise_seed0, "level": li, "noise_seed": 1000 + j}})
    # longest first within what is ready: associate and noise runs after the maps they need
    t0 = time.perf_counter()
    runs = Runner(args.jobs, log).run(tasks)
    info["phases_s"]["runs"] = round(time.perf_counter() - t0, 1)
    info["cpu_s"]["runs"] = cpu_total(runs)

    # ---- phase 3: timing (Table II) and scaling, one subprocess at a time, nothing else of ours running
    t0 = time.perf_counter()
    info["load_average_timing"] = os.getloadavg()
    timing = []
    s0 = seeds[0]
    ref_seq, cur_seq = sess("easy", s0, 0), sess("easy", s0, 1)
    both, serial = ("map", "associate"), ["segmentation.method=masks", "dataset.prefetch_frames=0"]
    segs = [("emulator", "YOLO emulator", ["segmentation.method=emulator"], -1, both),
            ("masks", "GT masks (no segmentation network)", ["segmentation.method=masks"], -1, both),
            ("masks_serial", "GT masks, one thread (no prefetch)", serial, -1, ("map",)),
            ("masks_reference", "GT masks, one thread, the reference's settings (ICP in the 0.4-1.0 m gate, 1 cm "
             "voxels, fixed pixel grid)", serial + ["odometry.depth_max_m=1.0", "dataset.stride_jitter=false"], -1,
             ("map",))]
    if S["onnx"]:
        segs.append(("onnx", f"YOLOv8n-seg ONNX on CPU ({ONNX_MODEL.name}, 2 threads)",
                     ["segmentation.method=onnx", f"segmentation.onnx.model_path={ONNX_MODEL}"], S["onnx_frames"],
                     both))
    for seg, label, sets, max_frames, stages in segs:
        for stage in stages:
            # associate runs on the map of the same detector (the ONNX model's on the emulator's map: its
            # detections of simulated peppers mean nothing, only its time counts)
            ref_seg = "emulator" if seg == "onnx" else seg
            spec = {"kind": stage, "seq": str(ref_seq if stage == "map" else cur_seq),
                    "ref_out": str(runs_dir / f"timing_map_{ref_seg}"), "out": str(runs_dir / f"timing_{stage}_{seg}"),
                    "keep": stage == "map", "sets": [f"seed={s0}", f"segmentation.emulator.seed={s0}", *sets,
                                                     f"dataset.max_frames={max_frames}"]}
            log(f"timing: {stage} with {seg}")
            r = run_subprocess_worker("timed", spec)
            timing.append({"stage": stage, "segmenter": seg, "label": label, **r})
    scaling = scaling_phase(S, Path(long_spec["dir"]) / "session_0", runs_dir, log)
    info["phases_s"]["timing_and_scaling"] = round(time.perf_counter() - t0, 1)

    # ---- ground-truth displacement (Table V)
    gt_disp = {regime: {s: gt_displacements(sess(regime, s, 0), sess(regime, s, 1)) for s in seeds}
               for regime in REGIMES}
    info["wall_s"] = round(time.perf_counter() - t_all, 1)
    info["library_changed_during_run"] = library_state()["src_hash"] != S["src_hash"]
    return {"info": info, "runs": list(runs.values()), "timing": timing, "scaling": scaling, "gt_displacement": gt_disp}


def scaling_phase(S: dict, long_seq: Path, runs_dir: Path, log) -> list:
    """``map`` of the first 5, 10, 20, 30 m (full mode) of the long row, one fresh subprocess at a time."""
    scaling = []
    for L in S["scaling_lengths_m"]:
        n = default_frames(L)
        spec = {"kind": "map", "seq": str(long_seq), "out": str(runs_dir / f"scale_{L:g}m"),
                "sets": ["segmentation.method=emulator", f"dataset.max_frames={n}"]}
        log(f"scaling: map of {L:g} m ({n} frames)")
        r = run_subprocess_worker("timed", spec)
        scaling.append({"row_length_m": L, "frames": n, **r})
    return scaling


def timed_worker(spec: dict) -> dict:
    """Subprocess: one map or associate run (no evaluation), its summary and this process's peak RSS."""
    import resource

    from fruittrack.config import load_config
    from fruittrack.pipeline import run_associate, run_map

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    cfg = load_config(None, spec["sets"])
    out = Path(spec["out"])
    t0 = time.perf_counter()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    if spec["kind"] == "map":
        res = run_map(Path(spec["seq"]), out, cfg, overwrite=True)
    else:
        res = run_associate(Path(spec["ref_out"]), Path(spec["seq"]), out, cfg, overwrite=True)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    rss = ru1.ru_maxrss / 1024.0
    n_points = None
    try:
        import numpy as np

        with np.load(out / "map.npz") as z:
            n_points = int(len(z["points"]))
    except Exception:  # noqa: BLE001 - informative only
        pass
    if not spec.get("keep"):
        shutil.rmtree(out, ignore_errors=True)
    return {"summary": res.summary(), "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
            "cpu_ms_per_frame": round(1000 * cpu / max(res.frames, 1), 1), "peak_rss_mb": round(rss, 1),
            "rss_after_import_mb": round(rss0, 1), "map_points": n_points}


# ------------------------------------------------------------------------------------------------ aggregation


def _g(d, *path):
    for k in path:
        if d is None:
            return None
        d = d.get(k)
    return d


def aggregate(R: dict) -> dict:
    """Per-table figures (fractions) from the raw run records: the .json's "tables"."""
    runs = R["runs"]
    maps = [r for r in runs if r["task"]["kind"] == "map"]
    assocs = [r for r in runs if r["task"]["kind"] == "associate" and "level" not in r["task"]]
    noise = [r for r in runs if "level" in r["task"]]
    T = {"table1": [], "table3": [], "table4": [], "table5": [], "table6": [], "odometry": []}

    for block, B in BLOCKS.items():
        for v in B["variants"]:
            sel = [r for r in maps if r["task"]["block"] == block and r["task"]["variant"] == v]
            e = [r["eval"] for r in sel]
            T["table3"].append({
                "block": block, "variant": v, "runs": len(sel),
                **{f"det_{k}": [_g(x, "detection", k) for x in e] for k in ("accuracy", "precision", "recall", "f1")},
                "ass_recall": [_g(x, "association", "recall") for x in e],
                "ass_f1": [_g(x, "association", "f1") for x in e],
                "tp": sum(_g(x, "association", "tp") or 0 for x in e), "fn": sum(_g(x, "association", "fn") or 0 for x in e),
                "hz": [r["summary"]["fps"] for r in sel]})
            if block == "emulator" and v in (OURS, "centers3d_paper"):
                T["odometry"].append({"stage": "map", "variant": v, "regime": "-",
                                      "drift_m": [_g(x, "trajectory", "drift_m") for x in e],
                                      "ate_m": [_g(x, "trajectory", "ate_rmse_m") for x in e],
                                      "path_m": [_g(x, "trajectory", "path_length_m") for x in e],
                                      "failures": [r["summary"].get("odometry_failures") for r in sel]})
            for regime in REGIMES:
                sel = [r for r in assocs if r["task"]["block"] == block and r["task"]["variant"] == v
                       and r["task"]["regime"] == regime]
                e = [r["eval"] for r in sel]
                T["table4"].append({
                    "block": block, "variant": v, "regime": regime, "runs": len(sel),
                    **{f"det_{k}": [_g(x, "detection", k) for x in e] for k in ("accuracy", "recall", "f1")},
                    "recall": [_g(x, "inter_association", "recall") for x in e],
                    "f1": [_g(x, "inter_association", "f1") for x in e],
                    "tp": sum(_g(x, "inter_association", "tp") or 0 for x in e),
                    "fn": sum(_g(x, "inter_association", "fn") or 0 for x in e),
                    "ignored": sum(_g(x, "inter_association", "ignored") or 0 for x in e),
                    "hz": [r["summary"]["fps"] for r in sel]})
                T["table1"].append({
                    "block": block, "variant": v, "regime": regime, "runs": len(sel),
                    **{k: [_g(x, "map", k) for x in e] for k in ("accuracy", "accuracy_total", "precision", "recall", "f1")},
                    **{k: sum(_g(x, "map", k) or 0 for x in e) for k in ("tpm", "wpm", "tn", "fn", "fp", "matched",
                                                                           "pred_instances", "gt_instances")},
                    "gt_fruits_in_both": None})
                if block == "emulator" and v in (OURS, "centers3d_paper"):
                    T["odometry"].append({"stage": "associate", "variant": v, "regime": regime,
                                          "drift_m": [_g(x, "trajectory", "drift_m") for x in e],
                                          "ate_m": [_g(x, "trajectory", "ate_rmse_m") for x in e],
                                          "path_m": [_g(x, "trajectory", "path_length_m") for x in e],
                                          "failures": [r["summary"].get("odometry_failures") for r in sel]})

    for regime in REGIMES:
        gt = [d for s, ds in sorted(R["gt_displacement"][regime].items()) for d in ds]
        row = {"regime": regime, "gt_m": gt}
        for block in BLOCKS:
            for v in (OURS, "centers3d_paper"):
                sel = [r for r in assocs if r["task"]["block"] == block and r["task"]["variant"] == v
                       and r["task"]["regime"] == regime]
                row[f"ours_{block}_{v}_m"] = [d for r in sel for d in r["associations"]["displacement_m"]]
                row[f"ours_{block}_{v}_confirmed_m"] = [d for r in sel
                                                        for d in r["associations"].get("displacement_confirmed_m", [])]
        T["table5"].append(row)

        base = [r for r in assocs if r["task"]["block"] == "emulator" and r["task"]["variant"] == OURS
                and r["task"]["regime"] == regime and r["task"]["seed"] == min(x["task"]["seed"] for x in noise or assocs)]
        T["table6"].append({"regime": regime, "level": None, "sigma_m": 0.0, "invalid": 0.0,
                            "recall": [_g(r["eval"], "inter_association", "recall") for r in base],
                            "f1": [_g(r["eval"], "inter_association", "f1") for r in base]})
        for li, (sigma, inv) in enumerate(NOISE_LEVELS):
            sel = [r for r in noise if r["task"]["regime"] == regime and r["task"]["level"] == li]
            T["table6"].append({"regime": regime, "level": li, "sigma_m": sigma, "invalid": inv,
                                "recall": [_g(r["eval"], "inter_association", "recall") for r in sel],
                                "f1": [_g(r["eval"], "inter_association", "f1") for r in sel],
                                "map_f1": [_g(r["eval"], "map", "f1") for r in sel],
                                "drift_m": [_g(r["eval"], "trajectory", "drift_m") for r in sel]})
    return T


def checks(T: dict) -> list:
    """Does the 3D method beat centers2d and iou on association recall (Tables III and IV)?"""
    out = []
    for block in BLOCKS:
        for table, regimes in (("table3", [None]), ("table4", list(REGIMES))):
            for regime in regimes:
                rows = {r["variant"]: mean(r["ass_recall"] if table == "table3" else r["recall"])
                        for r in T[table] if r["block"] == block and (regime is None or r["regime"] == regime)}
                for ours in (OURS, "centers3d_paper"):
                    if rows.get(ours) is None:
                        continue
                    base = {k: rows.get(k) for k in ("centers2d", "iou") if k in rows}
                    merged = {k: rows.get(k) for k in ("centers2d_merge", "iou_merge") if k in rows}
                    out.append({"table": table, "block": block, "regime": regime or "-", "variant": ours,
                                "recall": rows[ours], "others": base, "merged": merged,
                                "beats_2d": all(v is None or rows[ours] > v for v in base.values()),
                                "beats_2d_merged": (all(v is None or rows[ours] > v for v in merged.values())
                                                    if merged else None)})
    return out


# ------------------------------------------------------------------------------------------------ markdown


def paper_range(values, k=None):
    vals = [v if k is None else (v[k] if v is not None else None) for v in values]
    return rng_str(vals, 2)


def render_markdown(R: dict, T: dict, C: list) -> str:
    info, S = R["info"], R["info"]["settings"]
    m = info["machine"]
    L = []
    L += [f"# Seed 000's tables on simulated rows ({S['mode']} mode)", "",
          f"Generated by `.venv/bin/python {info['command']}` in {info['wall_s'] / 60:.1f} min "
          f"(simulation {info['phases_s']['simulate']:.0f} s"
          f"{' (cached)' if all(v['cached'] for v in info['simulation'].values()) else ''}, runs "
          f"{info['phases_s']['runs']:.0f} s, timing and scaling {info['phases_s']['timing_and_scaling']:.0f} s; "
          f"{S['jobs']} jobs; CPU time of the simulation {info['cpu_s']['simulate'] / 60:.0f} min and of the "
          f"runs {info['cpu_s']['runs'] / 60:.0f} min).", "",
          f"Library: `{(info.get('library') or {}).get('snapshot') or 'src/ (live)'}` (source hash {S['src_hash']}). "
          f"Machine: {m['cpu']}, {m['cores']} cores, {m['system']}, Python {m['python']}; {m['date']}, commit "
          f"{m['commit'] or '?'}{' + uncommitted changes to ' + ', '.join(S['dirty_files']) if S.get('dirty') else ''}. Load average at start "
          f"{info['load_average_start'][0]:.2f}, at the timing phase {info['load_average_timing'][0]:.2f}."
          + (" **The library was imported from the working tree and changed during the run.**"
             if (info.get("library") or {}).get("working_tree_changed_during_run")
             and not (info.get("library") or {}).get("snapshot") else ""),
          "",
          f"Data: {S['seeds']} seed(s) per regime, rows of {S['row_length_m']:g} m "
          f"({default_frames(S['row_length_m'])} frames per session at 0.2 m/s and 15 fps, 640x480), two sessions "
          f"per pair; regimes `easy` (mean fruit displacement {100 * REGIMES['easy']:.0f} cm, like the paper's "
          f"row-3 pairs) and `hard` ({100 * REGIMES['hard']:.0f} cm, like its row-4 pair). Values are mean ± std "
          "over seeds (TP/FN summed). **Paper columns were measured on the authors' real glasshouse data, not on "
          "ours**: compare tendencies, not digits. \"Reference code (anchor)\" is the public reference "
          "implementation run on this kind of simulated data on this kind of machine (figures from the issue).", ""]
    L += ["Variants: " + "; ".join(f"**{VARIANTS[v]['label']}**: `{' '.join(VARIANTS[v]['sets'])}`"
                                   for v in VARIANTS), ""]

    # ---- headline
    L += ["## Does the 3D method beat the 2D baselines on association recall?", "",
          "The paper's baselines are Centers2d and IoU as the reference code runs them (previous frame / nearest "
          "reference frame only). fruittrack's post-session fragment merging (`tracking.merge_fragments`, on by "
          "default for every method) is a 3D step; the \"+ merging\" columns show the 2D methods with it.", ""]
    rows = []
    for c in C:
        yn = lambda b: "-" if b is None else ("yes" if b else "**no**")  # noqa: E731
        rows.append([{"table3": "III (intra)", "table4": "IV (inter)"}[c["table"]], c["block"], c["regime"],
                     VARIANTS[c["variant"]]["label"], pct(c["recall"]), pct(c["others"].get("centers2d")),
                     pct(c["others"].get("iou")), yn(c["beats_2d"]), pct(c["merged"].get("centers2d_merge")),
                     pct(c["merged"].get("iou_merge")), yn(c["beats_2d_merged"])])
    L += md_table(["Table", "Detector", "Regime", "3D variant", "3D Rec [%]", "Centers2d", "IoU",
                   "Beats paper baselines", "Centers2d + merging", "IoU + merging", "Beats them too"], rows)
    L.append("")

    # ---- Table I
    L += ["## Table I - fruit matching on the 3D maps", "",
          "Each predicted instance of the current map and of the reference map is matched to a GT fruit (sphere "
          "IoU > 0.25); a current instance carrying a reference id is a TPM when both name the same GT fruit, WPM "
          "when another one, FP when its GT fruit is not in the reference; an instance with a new id is TN when "
          "its fruit is new, FN when it was in the reference. Acc = (TPM+TN)/(TPM+FP+WPM+FN) (paper Eq. 1, can "
          "exceed 100%); Acc (all) = (TPM+TN)/all; F1 from precision TPM/(TPM+FP+WPM) and recall TPM/(TPM+FN). "
          "Detector: emulator.", ""]
    rows = []
    for regime in REGIMES:
        P = PAPER["table1"][regime]
        for r in T["table1"]:
            if r["regime"] != regime or r["block"] != "emulator":
                continue
            paper = ""
            if r["variant"] in (OURS, "centers3d_paper"):
                paper = f"Ours {paper_range(P['Ours'], 0)} / {paper_range(P['Ours'], 1)}"
            rows.append([regime, VARIANTS[r["variant"]]["label"], pm(r["accuracy"]), pm(r["accuracy_total"]),
                         pm(r["f1"]), f"{r['tpm']}/{r['wpm']}/{r['tn']}/{r['fn']}/{r['fp']}",
                         f"{r.get('matched', '-')} / {r.get('pred_instances', '-')} / {r.get('gt_instances', '-')}",
                         paper])
        others = "; ".join(f"{k} {paper_range(P[k], 0)} / {paper_range(P[k], 1)}" for k in ("Riccardi [23]", "Fusaro [6]")
                           if any(x is not None for x in P[k]))
        rows.append([regime, "*paper baselines*", "", "", "", "", "",
                     others + (" (Fusaro fails on some pairs)" if None in P["Fusaro [6]"] else "")])
    L += md_table(["Regime", "Method", "Acc [%] (Eq. 1)", "Acc [%] (all)", "F1 [%]", "TPM/WPM/TN/FN/FP",
                   "Matched / predicted / GT instances", "Paper Acc / F1 [%] (different data)"], rows)
    L += ["", "Only current instances whose sphere overlaps a GT fruit's by IoU > 0.25 enter the table (\"Matched\"; "
              "sums over seeds): the sphere of an instance is the mean and the largest distance of its map points, so "
              "a few stray points (mask pixels on the background behind a fruit's edge, the emulator's false "
              "positives) inflate it. The paper's protocol, and as small a sample as the paper's (its 71.43 % is "
              "5 of 7).", ""]
    L += ["Paper Table I per pair (Acc / F1 [%]): " + "; ".join(
        f"{pair}: " + ", ".join(f"{k} {'-' if P[k][i] is None else f'{P[k][i][0]:.2f} / {P[k][i][1]:.2f}'}"
                               for k in ("Ours", "Riccardi [23]", "Fusaro [6]"))
        for regime in REGIMES for P in [PAPER["table1"][regime]] for i, pair in enumerate(P["pairs"])) + "."]
    L.append("")

    # ---- Table II
    L += ["## Table II - execution time", "",
          f"One run at a time in a fresh subprocess, nothing else of this benchmark running (other users of the "
          f"machine may be: load average {info['load_average_timing'][0]:.2f}), easy pair of seed 0, "
          "Centers3d (fruittrack default). Hz and ms/frame are wall-clock over the frame loop (summary.json "
          "`seconds`); CPU ms/frame is the process's user+system CPU time over the whole run (all threads, "
          "including writing the outputs) per frame, the steadier figure on a shared machine; the stages are the per-frame means of summary.json `stage_ms`. `read` and `segmentation` "
          "run in the prefetch thread when `dataset.prefetch_frames` > 0 (then `wait` is the time the main loop "
          "waited for them, and stages overlap: they need not add up to ms/frame). \"Without segmentation\" is "
          "the `masks` segmenter (it reads the GT instance PNG). \"Method\" is the part the reference's C++ core "
          "covers (no image I/O, segmentation or PNG writing): the per-frame sum of its stages, meaningful in the "
          "one-thread runs, where nothing runs beside them. The ONNX model is a YOLOv8n-seg for apples: on "
          "simulated peppers only its time means anything.", ""]
    stage_keys = []
    for t in R["timing"]:
        for k in t["summary"]["stage_ms"]:
            if k not in stage_keys:
                stage_keys.append(k)
    rows = []
    for t in R["timing"]:
        sm = t["summary"]
        hz = sm["fps"]
        anchor = ANCHORS["map_ms"] if (t["stage"] == "map" and t["segmenter"].startswith("masks")) else (
            ANCHORS["associate_hz"] if (t["stage"] == "associate" and t["segmenter"] == "masks") else "")
        cpu_part = sum(sm["stage_ms"].get(k, 0.0) for k in CPU_PART)
        paper = ""
        if t["segmenter"] == "onnx":
            paper = f"CPU only: {PAPER['table2']['CPU only']['hz']} Hz, {PAPER['table2']['CPU only']['ms']} ms"
        elif t["segmenter"] == "emulator":
            paper = (f"CPU+GPU (YOLO on GPU): {PAPER['table2']['CPU+GPU']['hz']} Hz, "
                     f"{PAPER['table2']['CPU+GPU']['ms']} ms")
        rows.append([t["stage"], t["label"], sm["frames"], f"{hz:.1f}", f"{1000 / hz:.1f}" if hz else "-",
                     t.get("cpu_ms_per_frame", "-"), f"{cpu_part:.1f}",
                     *[f"{sm['stage_ms'].get(k, 0):.1f}" for k in stage_keys],
                     f"{t['peak_rss_mb']:.0f}", paper, anchor])
    L += md_table(["Stage", "Segmentation", "Frames", "Hz", "ms/frame", "CPU ms/frame",
                   "Method [ms] (" + " + ".join(CPU_PART) + ")", *[f"{k} [ms]" for k in stage_keys],
                   "Peak RSS [MB]", "Paper (i9-10980XE, different data)", "Reference code (anchor)"], rows)
    pool_hz = {r["variant"]: mean(r["hz"]) for r in T["table3"] if r["block"] == "emulator"}
    L += ["", f"For comparison, the map runs of Table III inside the pool ({S['jobs']} jobs on {m['cores']} cores, "
              "evaluation running beside): " + ", ".join(f"{VARIANTS[k]['label']} {v:.1f} Hz" for k, v in pool_hz.items()
                                                            if v) + ".", ""]

    # ---- Table III
    L += ["## Table III - intra-session detection and association", "",
          "Per frame, each GT fruit is matched to the predicted instance overlapping it most; detection TP/FP/FN per "
          "frame (Acc = TP/(TP+FP+FN)). Association: every matched detection of a GT fruit matched in an earlier "
          "frame is a TP when its predicted id equals the id last given to that fruit, else an FN (F1 = 2TP/(2TP+FN)). "
          "One map run per seed (session 0).", ""]
    P3 = PAPER["table3"]
    for block, B in BLOCKS.items():
        L += [f"### {B['label']}", ""]
        rows = []
        for r in T["table3"]:
            if r["block"] != block:
                continue
            meth = VARIANTS[r["variant"]]["method"]
            paper = paper_range(P3[meth])
            anchor = ANCHORS["intra_recall"] if r["variant"] in (OURS, "centers3d_paper") else ""
            rows.append([VARIANTS[r["variant"]]["label"], pm(r["det_accuracy"]), pm(r["det_precision"]),
                         pm(r["det_recall"]), pm(r["det_f1"]), pm(r["ass_recall"], 2), pm(r["ass_f1"], 2), r["tp"],
                         r["fn"], paper, anchor])
        L += md_table(["Method", "Det Acc [%]", "Prec [%]", "Rec [%]", "F1 [%]", "Ass Rec [%]", "Ass F1 [%]", "TP",
                       "FN", "Paper Ass Rec [%] (5 sequences, different data)", "Reference code (anchor) [%]"], rows)
        L.append("")
    L += ["Paper Table III per sequence (its YOLO; association recall [%]):", ""]
    L += md_table(["Sequence", "Centers2d", "IoU", "Ours", "Det Prec [%]", "Det Rec [%]"],
                  [[seq, *(f"{P3[k][i]:.2f}" for k in ("centers2d", "iou", "centers3d", "det_precision", "det_recall"))]
                   for i, seq in enumerate(P3["sequences"])])
    L.append("")

    # ---- Table IV
    L += ["## Table IV - inter-session association", "",
          "The reference run's GT-to-predicted-id mapping (mode over frames) is the key: every matched detection in "
          "the current session of a GT fruit in that mapping is a TP when it carries the mapped reference id, else an "
          "FN; fruits new in this session (or never detected in the reference) are ignored. Detection columns are "
          "the current session's. The 2D methods match the boxes of the nearest reference frame (by pose).", ""]
    P4 = PAPER["table4"]
    for block, B in BLOCKS.items():
        L += [f"### {B['label']}", ""]
        rows = []
        for regime in REGIMES:
            for r in T["table4"]:
                if r["block"] != block or r["regime"] != regime:
                    continue
                meth = VARIANTS[r["variant"]]["method"]
                paper = f"{paper_range(P4[regime][meth], 0)} / {paper_range(P4[regime][meth], 1)}"
                anchor = ANCHORS["inter_recall"][regime] if r["variant"] in (OURS, "centers3d_paper") else ""
                rows.append([regime, VARIANTS[r["variant"]]["label"], pm(r["det_accuracy"]), pm(r["det_recall"]),
                             pm(r["det_f1"]), pm(r["recall"], 2), pm(r["f1"], 2), r["tp"], r["fn"], r["ignored"],
                             paper, anchor])
        L += md_table(["Regime", "Method", "Det Acc [%]", "Det Rec [%]", "Det F1 [%]", "Ass Rec [%]", "Ass F1 [%]",
                       "TP", "FN", "Ignored", "Paper Rec / F1 [%] (different data)", "Reference code (anchor) [%]"], rows)
        L.append("")
    L += ["Paper Table IV per pair (association recall / F1 [%]; easy = its row-3 pairs, hard = its row-4 pair):", ""]
    L += md_table(["Regime", "Pair", "Centers2d", "IoU", "Ours"],
                  [[regime, pair, *(f"{P4[regime][k][i][0]:.2f} / {P4[regime][k][i][1]:.2f}"
                                    for k in ("centers2d", "iou", "centers3d"))]
                   for regime in REGIMES for i, pair in enumerate(P4[regime]["pairs"])])
    L.append("")

    # ---- Table V
    L += ["## Table V - fruit displacement between sessions", "",
          "GT: row-0 fruits present and visible in both sessions, gt_fruits.csv positions mapped into the common "
          "scene frame with gt_T_scene_from_world.txt. Ours: `displacement_m` of the matched fruits in "
          "associations.csv (current centroid in the reference map's frame minus the reference centroid; includes "
          "centroid and pose errors, and wrong matches; \">= 3 observations\" keeps the fruits seen at least 3 times in "
          "both sessions, which leaves out the emulator's false positives). Pooled over seeds; mean ± std [cm] "
          "(n).", ""]
    rows = []
    for r in T["table5"]:
        def cm(xs):
            return f"{100 * mean(xs):.2f} ± {100 * std(xs):.2f} ({len(xs)})" if xs else "-"
        paper = "; ".join(f"{p} {a:.2f} ± {b:.2f}" for p, a, b in PAPER["table5"][r["regime"]])
        rows.append([r["regime"], cm(r["gt_m"]), cm(r[f"ours_emulator_{OURS}_m"]),
                     cm(r.get(f"ours_emulator_{OURS}_confirmed_m")), cm(r[f"ours_masks_{OURS}_m"]),
                     cm(r["ours_emulator_centers3d_paper_m"]), paper])
    L += md_table(["Regime", "GT [cm]", "Ours, emulator [cm]", "Ours, emulator, >= 3 observations [cm]",
                   "Ours, GT masks [cm]", "Centers3d paper rule, emulator [cm]", "Paper [cm] (different data)"], rows)
    L.append("")

    # ---- Table VI
    L += ["## Table VI - inter-session association under depth noise", "",
          f"Gaussian noise (sigma) on every valid depth pixel of the **current** session, clipped to [0, max depth], "
          f"then a fraction of pixels invalid (`dataset.noise_sigma_m`, `dataset.noise_invalid_fraction`, seeded by "
          f"`seed`); the reference map is the noise-free one. Mean ± std of {S['noise_runs']} noise samples on the "
          f"seed-0 pair of each regime, Centers3d (fruittrack default), emulator. Row sigma 0 is the noise-free run "
          "(Table IV, seed 0 only). Table I F1 \"-\": no current instance with a reference id overlapped a GT fruit "
          "(the drift moves the current map off the GT).", ""]
    rows = []
    for r in T["table6"]:
        regime = r["regime"]
        if r["level"] is None:
            paper = "noise-free: Table IV"
        else:
            paper = "; ".join(f"{v[r['level']][0]:.2f} / {v[r['level']][1]:.2f}" for v in PAPER["table6"][regime].values())
        rows.append([regime, f"{100 * r['sigma_m']:g}" if r["level"] is not None else "0 (noise-free, seed 0)",
                     f"{100 * r['invalid']:g}", pm(r["recall"], 2), pm(r["f1"], 2),
                     pm(r.get("map_f1") or [], 1) if r["level"] is not None else "", 
                     pm(r.get("drift_m") or [], 3, 1.0) if r["level"] is not None else "", paper])
    L += md_table(["Regime", "sigma [cm]", "Invalid [%]", "Ass Rec [%]", "Ass F1 [%]", "Table I F1 [%]",
                   "Drift [m]", "Paper Rec / F1 [%] per pair (different data)"], rows)
    L += ["", "Paper pairs in order: easy = June20-row3/June22-row3; June20-row3/July07-row3; "
              "June22-row3/July07-row3; hard = June20-row4/June22-row4.", ""]

    # ---- odometry
    L += ["## Odometry drift", "",
          "End-point error after aligning the first poses (`trajectory.drift_m` of `fruittrack eval`), ATE after a "
          "rigid alignment. Emulator runs.", ""]
    rows = []
    for r in T["odometry"]:
        rows.append([r["stage"], r["regime"], VARIANTS[r["variant"]]["label"], pm(r["drift_m"], 3, 1.0),
                     pm(r["ate_m"], 3, 1.0), pm(r["path_m"], 2, 1.0), sum(x or 0 for x in r["failures"]),
                     ANCHORS["drift"] if r["stage"] == "map" else ""])
    L += md_table(["Stage", "Regime", "Method", "Drift [m]", "ATE [m]", "Path [m]", "Failed frames",
                   "Reference code (anchor)"], rows)
    L.append("")

    L += render_scaling(R["scaling"], S["long_row_m"])
    return "\n".join(L) + "\n"


def render_scaling(scaling: list, long_row_m: float) -> list:
    """The markdown lines of the memory-and-scaling table."""
    L = ["## Memory and time against row length", "",
          f"`map` (emulator, Centers3d default) on the first frames of one {long_row_m:g} m session, one fresh "
          "subprocess per run, one at a time: peak RSS is that run's. Marginal (CPU) ms/frame is the loop time "
          "(the process's CPU time) added by the frames beyond the previous length divided by their number: it stays "
          "flat when the per-frame cost does not grow with the map; CPU time is the steadier of the two on a shared "
          "machine.", ""]
    rows = []
    prev = None
    for r in scaling:
        sm = r["summary"]
        marg = marg_cpu = "-"
        if prev is not None:
            dn = sm["frames"] - prev["summary"]["frames"]
            if dn > 0:
                marg = f"{1000 * (sm['seconds'] - prev['summary']['seconds']) / dn:.1f}"
                if r.get("cpu_s") is not None and prev.get("cpu_s") is not None:
                    marg_cpu = f"{1000 * (r['cpu_s'] - prev['cpu_s']) / dn:.1f}"
        rows.append([f"{r['row_length_m']:g}", sm["frames"], f"{sm['fps']:.1f}", f"{1000 / sm['fps']:.1f}", marg,
                     r.get("cpu_ms_per_frame", "-"), marg_cpu,
                     f"{sm['stage_ms'].get('odometry', 0):.1f}", f"{sm['stage_ms'].get('tracking', 0):.1f}",
                     f"{sm['stage_ms'].get('mapping', 0):.1f}", sm["fruits"], r.get("map_points") or "-",
                     f"{r['rss_after_import_mb']:.0f}", f"{r['peak_rss_mb']:.0f}"])
        prev = r
    L += md_table(["Row [m]", "Frames", "Hz", "ms/frame", "Marginal ms/frame", "CPU ms/frame", "Marginal CPU ms/frame", "odometry [ms]", "tracking [ms]",
                   "mapping [ms]", "Fruits", "Map points", "RSS after import [MB]", "Peak RSS [MB]"], rows)
    L.append("")
    return L


# ------------------------------------------------------------------------------------------------ main


def main() -> None:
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
    args = ap.parse_args()
    if args._timed is not None:
        print(json.dumps(timed_worker(json.loads(args._timed))))
        return

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    if args.render is not None:  # re-render the markdown of a results .json (e.g. after a renderer change)
        D = json.loads(Path(args.render).read_text())
        R = {k: D[k] for k in ("info", "runs", "timing", "scaling")}
        R["gt_displacement"] = D.get("gt_displacement") or {
            r["regime"]: {"all": r["gt_m"]} for r in D["tables"]["table5"]}
        T = aggregate(R)
        C = checks(T)
        md = render_markdown(R, T, C)
        Path(args.render).with_suffix(".md").write_text(md)
        D.update({"checks": C, "tables": T})
        Path(args.render).write_text(json.dumps(D, indent=1, default=str) + "\n")
        log(f"re-rendered {Path(args.render).with_suffix('.md')}")
        return
    lib = None if args.live_library else snapshot_library()
    import fruittrack

    if args.scaling_only:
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
        return

    log(f"fruittrack from {Path(fruittrack.__file__).parent}")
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


if __name__ == "__main__":
    main()
