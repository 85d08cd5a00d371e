"""The experiments, phase by phase: simulate the rows (cached), run ``map`` / ``associate`` / ``eval`` for every
detector x variant and the noise runs on a process pool, time the stages one subprocess at a time (Table II) and
measure time and memory against row length."""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

from common import machine

from .runner import Runner, cpu_total, library_state, run_subprocess_worker
from .runs import default_frames, gt_displacements, session_fingerprint, sim_spec, task_run, task_simulate
from .settings import BASE, BLOCKS, NOISE_LEVELS, ONNX_MODEL, OURS, REGIMES, VARIANTS, mode_settings


def simulate_phase(S: dict, seeds: list, jobs: int, log, info: dict) -> tuple[dict, dict]:
    """Both regimes' pairs per seed and the long row; returns the pairs' specs {(regime, seed): spec} and the long
    row's spec."""
    sims = {}
    for regime, disp in REGIMES.items():
        for s in seeds:
            sims[(regime, s)] = sim_spec(regime, s, S["row_length_m"], 2, disp)
    long_spec = sim_spec(None, 0, S["long_row_m"], 1, None)
    tasks = [{"id": "sim " + long_spec["name"], "fn": task_simulate, "arg": long_spec}]
    tasks += [{"id": "sim " + sp["name"], "fn": task_simulate, "arg": sp} for sp in sims.values()]
    t0 = time.perf_counter()
    sim_res = Runner(jobs, log).run(tasks)
    info["phases_s"]["simulate"] = round(time.perf_counter() - t0, 1)
    info["cpu_s"] = {"simulate": cpu_total(sim_res)}
    info["simulation"] = {k.split(" ", 1)[1]: {"cached": v["cached"], "seconds": v["seconds"]} for k, v in sim_res.items()}
    return sims, long_spec


def _base_sets(s, block, variant, noise_seed=None):
    return ([f"seed={s if noise_seed is None else noise_seed}", f"segmentation.emulator.seed={s}"]
            + BLOCKS[block]["sets"] + VARIANTS[variant]["sets"])


def run_tasks(S: dict, seeds: list, sess, map_source: dict, runs_dir: Path) -> list:
    """The map runs (session 0, one per seed and detector x variant), the associate runs of session 1 on them, and
    the noise runs (Table VI) on the first seed's pair."""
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
                        "sets": _base_sets(s, block, v), "seed": s, "block": block, "variant": v, "regime_src": src}})
    for regime in REGIMES:
        for s in seeds:
            src = map_source[(regime, s)]
            for block, B in BLOCKS.items():
                for v in B["variants"]:
                    mid = map_ids[(src, s, block, v)]
                    tasks.append({"id": f"associate {regime} s{s} {block} {v}", "fn": task_run, "deps": [mid], "arg": {
                        "kind": "associate", "seq": str(sess(regime, s, 1)), "ref_seq": str(sess(src, s, 0)),
                        "ref_out": str(runs_dir / f"map_{src}_s{s}_{block}_{v}"),
                        "out": str(runs_dir / f"assoc_{regime}_s{s}_{block}_{v}"), "sets": _base_sets(s, block, v),
                        "regime": regime, "seed": s, "block": block, "variant": v}})
    noise_seed0 = seeds[0]
    for regime in REGIMES:
        src = map_source[(regime, noise_seed0)]
        mid = map_ids[(src, noise_seed0, "emulator", OURS)]
        for li, (sigma, inv) in enumerate(NOISE_LEVELS):
            for j in range(S["noise_runs"]):
                sets = _base_sets(noise_seed0, "emulator", OURS, noise_seed=1000 + j) + [
                    f"dataset.noise_sigma_m={sigma}", f"dataset.noise_invalid_fraction={inv}"]
                tasks.append({"id": f"noise {regime} L{li} n{j}", "fn": task_run, "deps": [mid], "arg": {
                    "kind": "associate", "seq": str(sess(regime, noise_seed0, 1)), "ref_seq": str(sess(src, noise_seed0, 0)),
                    "ref_out": str(runs_dir / f"map_{src}_s{noise_seed0}_emulator_{OURS}"),
                    "out": str(runs_dir / f"noise_{regime}_L{li}_n{j}"), "sets": sets, "regime": regime,
                    "seed": noise_seed0, "level": li, "noise_seed": 1000 + j}})
    return tasks


def timing_phase(S: dict, s0: int, ref_seq: Path, cur_seq: Path, runs_dir: Path, log) -> list:
    """Table II: map and associate with each detector, one fresh subprocess at a time."""
    timing = []
    both, serial = ("map", "associate"), ["segmentation.method=masks", "dataset.prefetch_frames=0"]
    segs = [("emulator", "YOLO emulator", ["segmentation.method=emulator"], -1, both),
            ("masks", "GT masks (no segmentation network)", ["segmentation.method=masks"], -1, both),
            ("masks_serial", "GT masks, one thread (no prefetch)", serial, -1, ("map",)),
            ("masks_reference", "GT masks, one thread, the authors' code's settings (ICP in the 0.4-1.0 m gate, 1 cm "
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
    return timing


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


def run_all(args, log) -> dict:
    """Every phase; the raw records (info, runs, timing, scaling, gt_displacement) the tables are aggregated from."""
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

    sims, long_spec = simulate_phase(S, seeds, args.jobs, log, info)

    def sess(regime, s, k):
        return Path(sims[(regime, s)]["dir"]) / f"session_{k}"

    # session 0 does not depend on the displacement: one map run per seed serves both regimes when the data agree
    map_source = {}
    for s in seeds:
        same = session_fingerprint(sess("easy", s, 0)) == session_fingerprint(sess("hard", s, 0))
        for regime in REGIMES:
            map_source[(regime, s)] = "easy" if same else regime
    info["shared_session0"] = all(v == "easy" for v in map_source.values())

    # longest first within what is ready: associate and noise runs after the maps they need
    t0 = time.perf_counter()
    runs = Runner(args.jobs, log).run(run_tasks(S, seeds, sess, map_source, runs_dir))
    info["phases_s"]["runs"] = round(time.perf_counter() - t0, 1)
    info["cpu_s"]["runs"] = cpu_total(runs)

    # timing (Table II) and scaling, one subprocess at a time, nothing else of ours running
    t0 = time.perf_counter()
    info["load_average_timing"] = os.getloadavg()
    s0 = seeds[0]
    timing = timing_phase(S, s0, sess("easy", s0, 0), sess("easy", s0, 1), runs_dir, log)
    scaling = scaling_phase(S, Path(long_spec["dir"]) / "session_0", runs_dir, log)
    info["phases_s"]["timing_and_scaling"] = round(time.perf_counter() - t0, 1)

    # ground-truth displacement (Table V)
    gt_disp = {regime: {s: gt_displacements(sess(regime, s, 0), sess(regime, s, 1)) for s in seeds}
               for regime in REGIMES}
    info["wall_s"] = round(time.perf_counter() - t_all, 1)
    info["library_changed_during_run"] = library_state()["src_hash"] != S["src_hash"]
    return {"info": info, "runs": list(runs.values()), "timing": timing, "scaling": scaling, "gt_displacement": gt_disp}
