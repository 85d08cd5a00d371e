"""Scheduling: tasks with dependencies on a process pool, one timed run in a fresh subprocess, and the snapshot of
the library a benchmark run measures."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

from common import ROOT

from .settings import BASE, SCRIPT


def run_subprocess_worker(kind: str, spec: dict) -> dict:
    """``paper_tables.py --_<kind> SPEC`` in a fresh process; its last stdout line (JSON)."""
    env = dict(os.environ)  # PYTHONPATH leads to the library snapshot
    p = subprocess.run([sys.executable, str(SCRIPT), f"--_{kind}", json.dumps(spec)],
                       capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"{kind} worker failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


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
