"""One unit of work each, run in a pool worker or a subprocess: simulate a pair of sessions (cached), a ``map`` or
``associate`` run with its evaluation, a timed run (no evaluation), and the ground truth's fruit displacement."""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import time
from pathlib import Path

from .settings import BASE


def _sha(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def simulator_source_hash() -> str:
    import fruittrack.simulation as sim_pkg  # the snapshot's when one was taken

    h = hashlib.sha1()
    for p in sorted(Path(sim_pkg.__file__).parent.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:10]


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
    from fruittrack.outputs import read_fruits_csv

    table = read_fruits_csv(fruits_csv)
    return {int(i): int(n) for i, n in zip(table.ids, table.n_observations)}


def _associations(path: Path, ref_fruits: Path, cur_fruits: Path, min_obs: int = 3) -> dict:
    """Matched displacements, all and of fruits observed >= min_obs times in both sessions (the emulator's false
    positives and stray fragments are one- or two-observation fruits)."""
    from fruittrack.io import read_csv_rows

    ref_n, cur_n = _n_observations(ref_fruits), _n_observations(cur_fruits)
    disp, conf, status = [], [], {"matched": 0, "new": 0, "missing": 0}
    for r in read_csv_rows(path, "associations.csv"):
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


def gt_displacements(s0: Path, s1: Path) -> list:
    """Table V from the ground truth: 3D distance between the positions of each row-0 fruit present (and visible) in
    both sessions, both mapped into the common scene frame with gt_T_scene_from_world.txt."""
    import numpy as np

    from fruittrack.evaluation.counting import read_gt_fruits
    from fruittrack.io import read_csv_rows

    def fruits(folder):
        T = np.loadtxt(folder / "gt_T_scene_from_world.txt").reshape(4, 4)
        vis = {int(r["id"]): (int(r["row"]), int(r["frames_visible"]))
               for r in read_csv_rows(folder / "gt_visibility.csv", "gt_visibility.csv")}
        gt = read_gt_fruits(folder / "gt_fruits.csv")
        out = {}
        for fid, c, status in zip(gt.ids, gt.centers, gt.status):
            row, nvis = vis.get(int(fid), (None, 0))
            if status == "harvested" or row != 0 or nvis == 0:
                continue
            out[int(fid)] = (T @ np.append(c, 1.0))[:3]
        return out

    a, b = fruits(s0), fruits(s1)
    return [float(np.linalg.norm(a[i] - b[i])) for i in sorted(set(a) & set(b))]


def default_frames(row_length_m: float) -> int:
    from fruittrack.config import load_config
    from fruittrack.simulation import default_frames as df

    return df(load_config(None, [f"simulation.row_length_m={row_length_m}"]).simulation)

