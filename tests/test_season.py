"""``fruittrack season``: a simulated season of two rows (two seeds) of four sessions each, with growth, ripening,
harvest and new fruits, run through the CLI: the same tables with one and with two Dask workers, a second run that
skips every step, an added session that reruns only its own step of each row, harvested fruits against the
simulator's truth, a broken session that fails its row alone, the manifest's one-line errors, and the report in a
real headless browser."""

from __future__ import annotations

import csv
import html
import json
import os
import shutil
from pathlib import Path

import pytest

from fruittrack.cli import main
from fruittrack.config import load_config

from helpers import NO_MOT, id_votes, majority

# Small rows for a test: 1.5 m at 320x240, 16 frames a session (the pipeline's defaults otherwise).
SIM = [NO_MOT, "simulation.fps=6", "simulation.row_length_m=1.5", "simulation.width=320",
       "simulation.height=240", "simulation.focal_px=307.5"]
FRAMES = 16
DATES = ["2026-05-01", "2026-05-08", "2026-05-15", "2026-05-22"]
ROWS = {"r0": 0, "r1": 1}  # row name -> simulator seed


def write_manifest(path: Path, sessions: dict, n: int, fmt: str = "yaml") -> Path:
    """The first ``n`` sessions of each row; ``sessions``: row -> session folders."""
    entries = [(row, DATES[k], f"s{k}", s[k]) for row, s in sessions.items() for k in range(n)]
    if fmt == "csv":
        path.write_text("row,date,session,path\n" + "".join(f"{r},{d},{s},{p}\n" for r, d, s, p in entries))
    else:
        path.write_text("sessions:\n" + "".join(f"  - {{row: {r}, date: {d}, session: {s}, path: '{p}'}}\n"
                                                for r, d, s, p in entries))
    return path


def season(manifest: Path, out: Path, *args: str) -> int:
    return main(["-q", "season", str(manifest), "--out", str(out), *args])


def steps(out: Path) -> list[dict]:
    with open(out / "steps.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The runs every test below reads: A (3 sessions, 1 worker, in process), B (the same, 2 Dask workers), A
    again, then A with the fourth session added (2 workers)."""
    from fruittrack.simulation import simulate

    root = tmp_path_factory.mktemp("season")
    sessions = {row: simulate(root / f"sim_{row}", load_config(None, SIM), sessions=4, seed=seed, frames=FRAMES,
                              regime="easy", contact_sheet=False, overwrite=False, progress=None)
                for row, seed in ROWS.items()}
    m3 = write_manifest(root / "season3.yaml", sessions, 3)
    m4 = write_manifest(root / "season4.csv", sessions, 4, fmt="csv")
    a, b = root / "A", root / "B"
    rc = {"a": season(m3, a, "--workers", "1"), "b": season(m3, b, "--workers", "2")}
    tables3 = {"a": (a / "season.csv").read_bytes(), "b": (b / "season.csv").read_bytes()}
    steps3 = steps(a)
    mtimes = {p: p.stat().st_mtime_ns for p in a.glob("rows/*/*/map.npz")}
    rc["again"] = season(m3, a, "--workers", "1")
    again = json.loads((a / "summary.json").read_text())
    rc["added"] = season(m4, a, "--workers", "2")
    return dict(root=root, sessions=sessions, a=a, b=b, rc=rc, tables3=tables3, steps3=steps3, again=again,
                mtimes=mtimes, m4=m4)


@pytest.mark.slow
def test_one_and_two_workers_give_identical_tables(runs):
    assert runs["rc"]["a"] == 0 and runs["rc"]["b"] == 0
    assert [s["status"] for s in runs["steps3"]] == ["ran"] * 6
    assert runs["tables3"]["a"] == runs["tables3"]["b"]
    lines = runs["tables3"]["a"].decode().splitlines()
    assert lines[0] == "row,fruit_id,date,session,status,diameter_m,volume_m3,hue_deg,displacement_m"
    assert {ln.split(",")[0] for ln in lines[1:]} == set(ROWS)
    for row in ROWS:  # the step outputs themselves are the same too
        for k in range(3):
            name = "fruits.csv" if k == 0 else "associations.csv"
            assert ((runs["a"] / "rows" / row / f"s{k}" / name).read_bytes()
                    == (runs["b"] / "rows" / row / f"s{k}" / name).read_bytes())
    for out in (runs["a"], runs["b"]):  # every file written under its own name: no temporary left behind
        assert (out / "growth_summary.png").is_file() and not [p for p in out.rglob(".*") if ".tmp" in p.name]


@pytest.mark.slow
def test_second_run_skips_every_step(runs):
    assert runs["rc"]["again"] == 0
    s = runs["again"]
    assert (s["steps"], s["ran"], s["skipped"], s["failed"], s["frames_run"]) == (6, 0, 6, 0, 0)
    log = (runs["a"] / "logs" / "r1" / "s2.log").read_text()
    assert "skipped" in log


@pytest.mark.slow
def test_added_session_reruns_only_its_step(runs):
    assert runs["rc"]["added"] == 0
    st = steps(runs["a"])
    assert {(s["row"], s["session"]): s["status"] for s in st} == {
        (row, f"s{k}"): ("ran" if k == 3 else "skipped") for row in ROWS for k in range(4)}
    assert all(p.stat().st_mtime_ns == t for p, t in runs["mtimes"].items())  # earlier outputs untouched
    table = list(csv.DictReader(open(runs["a"] / "season.csv")))
    assert {r["date"] for r in table} == set(DATES)
    # the new session's association stamp chains to the previous step's stamp
    for row in ROWS:
        prev = json.loads((runs["a"] / "rows" / row / "s2" / "stamp.json").read_text())
        new = json.loads((runs["a"] / "rows" / row / "s3" / "stamp.json").read_text())
        assert new["reference"] == prev["digest"] and new["step"] == "associate"


@pytest.mark.slow
def test_harvested_fruits_are_harvested_or_missing_from_their_session_on(runs):
    """Simulator truth: session k's gt_fruits.csv marks the fruits picked since session k-1 ``harvested``. Each
    one the map of session k-1 holds (its majority id over the ground-truth masks) must be missing or harvested
    in the table from session k on, and not seen again."""
    table = list(csv.DictReader(open(runs["a"] / "season.csv")))
    checked = 0
    for row, sessions in runs["sessions"].items():
        for k in range(1, 4):
            with open(sessions[k] / "gt_fruits.csv", newline="") as f:
                harvested = {int(r["id"]) for r in csv.DictReader(f) if r["status"] == "harvested"}
            pred = majority(id_votes(sessions[k - 1], runs["a"] / "rows" / row / f"s{k - 1}")[0])
            for gt in harvested & set(pred):
                later = {r["date"]: r["status"] for r in table
                         if r["row"] == row and int(r["fruit_id"]) == pred[gt] and r["date"] >= DATES[k]}
                assert set(later) == set(DATES[k:]), (row, gt, later)
                assert set(later.values()) <= {"missing", "harvested"}, (row, k, gt, pred[gt], later)
                assert later[DATES[k]] == "missing"
                checked += 1
    assert checked >= 2  # the simulated rows do harvest fruits the maps hold


@pytest.mark.slow
def test_broken_session_fails_its_row_alone(runs, tmp_path, capsys):
    """A third row whose second session lost its depth images: its map runs, its association fails with the
    reason in steps.csv, the other rows (their step folders copied, so skipped) are in the table; exit 1."""
    good = runs["sessions"]["r0"]
    broken = tmp_path / "broken_s1"
    shutil.copytree(good[1], broken)
    shutil.rmtree(broken / "depth")
    out = tmp_path / "C"
    shutil.copytree(runs["a"], out)
    manifest = tmp_path / "m.csv"
    text = runs["m4"].read_text()
    manifest.write_text(text + f"bad,{DATES[0]},s0,{good[0]}\nbad,{DATES[1]},s1,{broken}\nbad,{DATES[2]},s2,"
                               f"{good[2]}\n")
    capsys.readouterr()
    assert season(manifest, out, "--workers", "2") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("fruittrack: error: 1 of 3 rows failed: row bad at s1 (associate): InputError:")
    st = {(s["row"], s["session"]): s for s in steps(out)}
    assert st[("bad", "s0")]["status"] == "ran" and st[("bad", "s2")]["status"] == "blocked"
    assert st[("bad", "s1")]["status"] == "failed" and str(broken) in st[("bad", "s1")]["error"]
    assert all(s["status"] == "skipped" for (row, _), s in st.items() if row != "bad")
    assert "Traceback" in (out / "logs" / "bad" / "s1.log").read_text()
    assert "not run: s1 (associate) failed" in (out / "logs" / "bad" / "s2.log").read_text()
    table = list(csv.DictReader(open(out / "season.csv")))
    assert {r["date"] for r in table if r["row"] == "bad"} == {DATES[0]}
    assert ([r for r in table if r["row"] != "bad"]
            == list(csv.DictReader(open(runs["a"] / "season.csv"))))
    page = (out / "report.html").read_text()  # the report shows the row and why it stopped
    assert 'id="row-bad"' in page
    assert html.escape(f"s1 (associate) failed: {st[('bad', 's1')]['error']}") in page


@pytest.mark.parametrize("text, fmt, why", [
    ("row,path\nr0,/x\n", "csv", "header lacks date"),
    ("row,date,path\nr0,2026-13-01,/x\n", "csv", "entry 1: date '2026-13-01' is not YYYY-MM-DD"),
    ("row,date,path\nr0,2026-05-01,/x\nr0,2026-05-01,/y\n", "csv", "row r0: date 2026-05-01 appears twice"),
    ("- {row: r0, date: 2026-05-01, path: /x, speed: 3}\n", "yaml", "entry 1: unknown key(s) speed"),
    ("- {row: 'r 0', date: 2026-05-01, path: /x}\n", "yaml", "entry 1: row 'r 0' must be letters"),
    ("rows: 3\n", "yaml", "got a YAML dict"),
    ("", "yaml", "got a YAML NoneType"),
])
def test_bad_manifest_is_one_line_exit_1(tmp_path, capsys, text, fmt, why):
    manifest = tmp_path / f"m.{fmt}"
    manifest.write_text(text)
    assert season(manifest, tmp_path / "out") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"fruittrack: error: {manifest}: ") and why in err[0], err
    assert not (tmp_path / "out").exists()


def test_manifest_yaml_and_csv_agree_and_sort_by_date(tmp_path):
    from fruittrack.season import read_manifest

    (tmp_path / "m.csv").write_text("row,date,path\nb,2026-05-08,s/b1\nb,2026-05-01,s/b0\na,2026-05-01,/abs/a0\n")
    (tmp_path / "m.yaml").write_text("- {row: b, date: 2026-05-08, path: s/b1}\n- {row: b, date: 2026-05-01, "
                                     "path: s/b0}\n- {row: a, date: '2026-05-01', path: /abs/a0}\n")
    c, y = read_manifest(tmp_path / "m.csv"), read_manifest(tmp_path / "m.yaml")
    assert c.rows == y.rows and list(c.rows) == ["b", "a"]
    assert [(s.session, s.path) for s in c.rows["b"]] == [("2026-05-01", tmp_path / "s/b0"),
                                                          ("2026-05-08", tmp_path / "s/b1")]


def _chromium() -> str | None:
    for name in (os.environ.get("FRUITTRACK_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        found = name and shutil.which(name)
        if found:
            return found
    return None


@pytest.mark.slow
@pytest.mark.skipif(_chromium() is None, reason="no chromium binary found (scripts/setup.sh installs Debian's "
                                                "chromium; or set FRUITTRACK_CHROMIUM)")
def test_report_opens_in_headless_chromium_with_every_row_and_picture(runs):
    sync_playwright = pytest.importorskip("playwright.sync_api", reason="playwright (the test extra) drives "
                                          "chromium").sync_playwright

    report = runs["a"] / "report.html"
    assert "http" not in report.read_text()  # relative links only: no server, nothing fetched
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=_chromium(), args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.goto(report.as_uri())
            page.wait_for_load_state("load")
            rows = page.eval_on_selector_all("section.row", "s => s.map(e => e.id)")
            images = page.eval_on_selector_all("img", "im => im.map(i => [i.getAttribute('src'), i.naturalWidth])")
        finally:
            browser.close()
    assert rows == [f"row-{r}" for r in ROWS]
    for row in ROWS:  # its growth curves, its first map and one association picture per later session
        srcs = [s for s, _ in images if s.startswith(f"rows/{row}/")]
        assert sorted(srcs) == sorted([f"rows/{row}/growth.png", f"rows/{row}/s0/map.png"]
                                      + [f"rows/{row}/s{k}/association.png" for k in (1, 2, 3)])
    assert "growth_summary.png" in [s for s, _ in images]
    assert all(w > 0 for _, w in images), [s for s, w in images if w == 0]


def test_table_statuses_and_size_columns_from_step_outputs(tmp_path):
    """The table from hand-written step outputs: first visit present; matched present with its displacement, new,
    missing, then harvested on every later visit; the size columns a fruits.csv has (volume_m3, hue_deg) are
    copied, those it lacks left blank, the hue taken from map.npz when fruits.csv has none."""
    import numpy as np

    from fruittrack.season.table import Visit, row_lines, table_csv

    head = "id,x,y,z,n_observations,first_frame,last_frame,diameter_m"

    def step(name, fruits, assoc=None, sizes=True):
        d = tmp_path / name
        d.mkdir()
        extra = ",volume_m3,hue_deg" if sizes else ""
        (d / "fruits.csv").write_text(head + extra + "\n" + "".join(
            f"{i},0,0,0,5,0,9,{dia}" + (f",{dia ** 3 * 0.5236:.6g},{hue}" if sizes else "") + "\n"
            for i, dia, hue in fruits))
        np.savez(d / "map.npz", fruit_ids=np.array([i for i, _, _ in fruits]),
                 fruit_hue_deg=np.array([h + 1.0 for _, _, h in fruits]))
        if assoc is not None:
            (d / "associations.csv").write_text("id,status,ref_x,ref_y,ref_z,cur_x,cur_y,cur_z,displacement_m\n"
                                                + "".join(f"{i},{s},,,,,,,{m}\n" for i, s, m in assoc))
        return Visit("r", name, f"2026-05-0{len(list(tmp_path.iterdir()))}", d)

    v0 = step("a", [(1, 0.05, 80.0), (2, 0.06, 70.0)])
    v1 = step("b", [(1, 0.055, 40.0), (3, 0.03, 90.0)], [(1, "matched", "0.020000"), (3, "new", ""),
                                                         (2, "missing", "")], sizes=False)
    v2 = step("c", [(1, 0.06, 10.0), (3, 0.035, 85.0)], [(1, "matched", "0.010000"), (3, "matched", "0.005")])
    text = table_csv(row_lines([v0, v1, v2]), ["r"])
    assert text.splitlines() == [
        "row,fruit_id,date,session,status,diameter_m,volume_m3,hue_deg,displacement_m",
        "r,1,2026-05-01,a,present,0.05,6.545e-05,80.0,",
        "r,1,2026-05-02,b,present,0.055,,41.00,0.020000",
        "r,1,2026-05-03,c,present,0.06,0.000113098,10.0,0.010000",
        "r,2,2026-05-01,a,present,0.06,0.000113098,70.0,",
        "r,2,2026-05-02,b,missing,,,,",
        "r,2,2026-05-03,c,harvested,,,,",
        "r,3,2026-05-02,b,new,0.03,,91.00,",
        "r,3,2026-05-03,c,present,0.035,2.24494e-05,85.0,0.005"]


def test_manifest_takes_several_visits_a_day(tmp_path):
    from fruittrack.season import read_manifest

    (tmp_path / "m.yaml").write_text("- {row: o, date: 2021-09-27 12:35:00, path: b}\n"
                                     "- {row: o, date: '2021-09-27T12:18', path: a}\n")
    m = read_manifest(tmp_path / "m.yaml")
    assert [(s.date, s.session, s.path.name) for s in m.rows["o"]] == [
        ("2021-09-27T12:18", "2021-09-27T1218", "a"), ("2021-09-27T12:35", "2021-09-27T1235", "b")]


def test_a_task_lost_with_its_worker_is_a_failed_step(tmp_path):
    """A Dask task that raises outside the step (its worker killed, out of memory) becomes that step's failure."""
    from fruittrack.season import _collect
    from fruittrack.season.steps import StepSpec

    class Lost:
        def result(self):
            raise RuntimeError("KilledWorker: Attempted to run task on 3 different workers\nmore")

    spec = StepSpec("r", "s1", "2026-05-08", tmp_path, 1, tmp_path / "out", tmp_path / "s1.log")
    rec = _collect(Lost(), spec)
    assert (rec.row, rec.session, rec.step, rec.status, rec.ok) == ("r", "s1", "associate", "failed", False)
    assert rec.error == "Dask: RuntimeError: KilledWorker: Attempted to run task on 3 different workers"
