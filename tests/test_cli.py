"""The ``ilqarm`` command line, run as a real subprocess (``python -m ilqarm_exec``)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CROSS = ROOT / "configs" / "problems" / "dual_ur5e_cross.toml"
PLAN_KEYS = {"problem", "dt", "success", "iterations", "planning_time_s", "arms"}


def ilqarm(*args, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.run([sys.executable, "-m", "ilqarm_exec", *map(str, args)], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=timeout)


def bad_problem_text(field_line_old: str, field_line_new: str) -> str:
    text = CROSS.read_text()
    assert field_line_old in text
    return text.replace(field_line_old, field_line_new, 1)


def check_plan_file(path: Path, n_arms: int = 2) -> dict:
    data = json.loads(path.read_text())
    assert PLAN_KEYS <= set(data)
    assert isinstance(data["success"], bool) and isinstance(data["iterations"], int)
    assert data["dt"] == pytest.approx(0.1) and data["planning_time_s"] > 0
    assert len(data["arms"]) == n_arms
    for arm in data["arms"]:
        assert {"name", "q", "qd"} <= set(arm)
        for key in ("q", "qd"):
            values = np.array(arm[key], dtype=float)
            assert values.shape == (51, 6)
            assert np.all(np.isfinite(values))
    return data


BAD_START = ("start = [2.342, -1.9, 1.9, -1.571, -1.571, 0.0]", "start = [2.342, -1.9, 1.9]")


def test_plan_solves_the_default_problem(tmp_path):
    out = tmp_path / "plans" / "cross.json"
    r = ilqarm("plan", CROSS, "--out", out, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    data = check_plan_file(out)
    assert data["success"] is True and data["problem"] == "dual_ur5e_cross"
    assert [a["name"] for a in data["arms"]] == ["a0", "a1"]
    assert "dual_ur5e_cross: solved" in r.stdout
    q = np.array([a["q"] for a in data["arms"]])  # (2, 51, 6)
    toml_start = np.array([[2.342, -1.9, 1.9, -1.571, -1.571, 0.0]] * 2)
    assert np.allclose(q[:, 0], toml_start)


def test_plan_shortens_unless_told_not_to(tmp_path):
    """The strategy's plan says how it was shortened; --no-shorten keeps the game's own plan
    (longer, the same start and goal)."""
    short, wide = tmp_path / "short.json", tmp_path / "wide.json"
    for out, extra in ((short, ()), (wide, ("--no-shorten",))):
        r = ilqarm("plan", CROSS, "--out", out, "--no-record", *extra, cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    a, b = check_plan_file(short), check_plan_file(wide)
    assert min(a["validation"]["shortened"]["beta"]) < 1.0 and "shortened" not in b["validation"]
    qa, qb = (np.array([arm["q"] for arm in d["arms"]]) for d in (a, b))
    np.testing.assert_array_equal(qa[:, 0], qb[:, 0])
    length = lambda q: float(np.sum(np.linalg.norm(np.diff(q, axis=1), axis=-1)))  # noqa: E731
    assert length(qa) < length(qb)
    assert a["validation"]["shortened"]["path_length_before"] == pytest.approx(length(qb), abs=1e-3)


@pytest.mark.parametrize("old,new,field", [
    (*BAD_START, "arms[0].start"),
    ("dt = 0.1", "dt = nan", "dt"),
    ('name = "a1"', 'name = "a0"', "arms[1].name"),
    # shoulder_lift +1.9: the upper arm points into the floor
    ('goal = [3.942, -1.9, 1.9, -1.571, -1.571, 0.0]\ntool = "robotiq_2f85"\n\n[[arms]]',
     'goal = [3.942, 1.9, 1.9, -1.571, -1.571, 0.0]\ntool = "robotiq_2f85"\n\n[[arms]]', "arms[0].goal"),
])
def test_plan_rejects_bad_problem(tmp_path, old, new, field):
    bad = tmp_path / "bad.toml"
    bad.write_text(bad_problem_text(old, new))
    out = tmp_path / "out.json"
    r = ilqarm("plan", bad, "--out", out, cwd=tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert field in r.stderr
    assert not out.exists() and not list(tmp_path.glob("out*"))


def test_plan_not_solved_writes_best_plan_and_exit_code_matches(tmp_path):
    out = tmp_path / "p.json"
    r = ilqarm("plan", CROSS, "--out", out, "--planner", "ilq", "--max-iterations", "1", cwd=tmp_path)
    assert r.returncode in (0, 3), r.stderr
    data = check_plan_file(out)
    assert r.returncode == (0 if data["success"] else 3)
    assert data["iterations"] <= 1
    assert ("ilqarm certify" in r.stdout) is (not data["success"])  # where to look next


def test_plan_batch_continues_past_a_bad_file(tmp_path):
    src = tmp_path / "problems"
    src.mkdir()
    (src / "a_bad.toml").write_text(bad_problem_text(*BAD_START))
    (src / "b_good.toml").write_text(CROSS.read_text())
    (src / "notes.txt").write_text("not a problem")
    out = tmp_path / "plans"
    r = ilqarm("plan", src, "--out", out, cwd=tmp_path)
    assert r.returncode == 2, r.stderr  # a bad input in the batch
    assert "a_bad.toml" in r.stderr and "arms[0].start" in r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["b_good.json"]
    assert check_plan_file(out / "b_good.json")["success"] is True
    assert "solved" in r.stdout and "2 problem(s)" in r.stdout


def test_scenarios_writes_problem_files(tmp_path):
    r = ilqarm("scenarios", "cell", "--count", "2", "--seed", "4", "--out", tmp_path / "s", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert names == ["cell-0000.toml", "cell-0001.toml"]
    from planner.scenarios import generate

    expected = generate("cell", 2, seed=4)
    assert [(tmp_path / "s" / n).read_text() for n in names] == [p.to_toml() for p in expected]


def test_bench_tiny_run_prints_and_saves_the_table(tmp_path):
    out = tmp_path / "bench"
    r = ilqarm("bench", "--scenarios", "cell", "--count", "2", "--variants", "full",
               "--max-iterations", "60", "--out", out, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "| scenario | variant | N | SR % |" in r.stdout
    assert "| cell | full | 2 |" in r.stdout
    assert "2/2 cell full SR" in r.stderr  # the progress bar
    for name in ("table.md", "results.csv", "results.json", "instances.jsonl"):
        assert (out / name).is_file(), name
    assert "| cell | full | 2 |" in (out / "table.md").read_text()
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [(r_["scenario"], r_["variant"], r_["n"]) for r_ in rows] == [("cell", "full", "2")]
    lines = [json.loads(x) for x in (out / "instances.jsonl").read_text().splitlines()]
    assert [x["problem"] for x in lines] == ["cell-0000", "cell-0001"]
    results = json.loads((out / "results.json").read_text())
    assert results["settings"]["count"] == 2 and "cpu" in results["machine"]
    assert sorted(p.name for p in (out / "instances" / "cell").iterdir()) == [
        "cell-0000.toml", "cell-0001.toml"]


@pytest.mark.parametrize("args", [[], ["plan"], ["bench", "--variants", "fast"],
                                  ["scenarios", "ring9", "--out", "x"]])
def test_usage_errors_exit_2(tmp_path, args):
    r = ilqarm(*args, cwd=tmp_path)
    assert r.returncode == 2
    assert not (tmp_path / "x").exists()


def test_missing_problem_file_exit_2(tmp_path):
    r = ilqarm("plan", tmp_path / "nope.toml", "--out", tmp_path / "o.json", cwd=tmp_path)
    assert r.returncode == 2 and "nope.toml" in r.stderr
    assert not (tmp_path / "o.json").exists()


# --- the bench module itself (in-process, with a stand-in planner: fast) -----------------------

def test_bench_metrics_with_a_stand_in_planner():
    from planner import bench
    from planner.plan import Plan
    from planner.scenarios import generate

    problems = generate("cell", 3, seed=1)

    def fake(problem, options):
        i = int(problem.name[-4:])
        if i == 2:
            raise RuntimeError("boom")
        start = np.array([a.start for a in problem.arms])
        goal = np.array([a.goal for a in problem.arms])
        s = np.linspace(0, 1, 51)[:, None, None]
        q = start + (goal - start) * s
        ok = i == 0
        issues = [] if ok else ["collision at t = 1.000 s: self-collision forearm vs wrist_3 "
                                "(distance -0.010 m) (clearance 0.01 m)"]
        return Plan(problem=problem.name, dt=0.1, arm_names=("a0", "a1"), q=q,
                    qd=np.zeros_like(q), qdd=np.zeros((50, 2, 6)), success=ok, iterations=3 + i,
                    planning_time_s=0.1 * (i + 1),
                    validation={"collision_free": ok, "min_distance": 0.01 if ok else -0.01,
                                "issues": issues})

    seen = []
    results = bench.run_benchmark({"cell": problems}, ["full"], planner=fake,
                                  on_result=lambda *a: seen.append(a[:4]))
    assert seen == [("cell", "full", i, 3) for i in range(3)]
    assert results[2].error and not results[2].success
    (row,) = bench.summarize(results)
    assert row["n"] == 3 and row["solved"] == 1
    assert row["SR"] == pytest.approx(100 / 3)
    assert row["CL"] == 1 and row["SCL"] == 1 and row["errors"] == 1
    # times 0.1, 0.2, ~0 (error)
    assert row["PT_mean"] == pytest.approx(0.1) and row["PT_median_all"] == pytest.approx(0.1)
    assert row["PL_ratio"] == pytest.approx(1.0)
    assert row["iterations"] == pytest.approx((3 + 4 + 0) / 3)
    table = bench.format_markdown([row])
    assert "| cell | full | 3 | 33.3 | 1 | 1 |" in table


@pytest.mark.parametrize("issue,is_self", [
    ("collision at t = 3.100 s: self-collision forearm vs wrist_3 (distance -0.008 m)", True),
    ("collision at t = 1.250 s: self pair 7 of arm 0: -0.0031 m (clearance 0.01 m)", True),
    ("collision a0/forearm vs a0/wrist_3 at t = 1.000 s (distance -0.01 m)", True),
    ("collision at t = 2.000 s: forearm vs arm 1 forearm (distance -0.020 m)", False),
    ("collision at t = 1.250 s: inter pair 3 of arm pair 0: -0.0031 m", False),
    ("collision a0/forearm vs a1/forearm at t = 1.000 s (distance -0.01 m)", False),
    ("collision at t = 0.500 s: wrist_3 vs floor (distance -0.010 m)", False),
])
def test_self_collision_classification(issue, is_self):
    from planner.bench import _contact_is_self

    assert _contact_is_self({"collision_free": False, "issues": [issue]}) is is_self


def test_bench_exec_prints_its_table(tmp_path):
    """One execution of the default problem on an embedded PyBullet cell: the figures the
    executor benchmark reports, with the hypervisor's steal time next to the misses."""
    r = ilqarm("bench-exec", "--runs", "1", "--record", "off", cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "run 1/1 (recording off): succeeded" in r.stdout
    for row in ("| deadline misses |", "| command latency executor -> adapter p50",
                "| max final error |", "| CPU time stolen by the hypervisor"):
        assert row in r.stdout, row
    final = [line for line in r.stdout.splitlines() if line.startswith("| max final error |")][0]
    assert float(final.split("|")[2].split()[0]) <= 0.01


def test_certify_proves_an_unsolvable_instance_and_not_a_solvable_one(tmp_path):
    """tests/data/penned.toml (no valid motion, by construction): arm a0 is proven unable to
    reach its goal (exit 0, JSON written); the default problem is solvable, so not proven
    (exit 3); bad input exits 2 with nothing written."""
    unsolvable = ROOT / "tests" / "data" / "penned.toml"  # no valid motion, by construction
    verdict = tmp_path / "verdict.json"
    r = ilqarm("certify", unsolvable, "--cells", "64", "--json", verdict, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "a0: INFEASIBLE (proven)" in r.stdout and "no valid motion exists: arm a0" in r.stdout
    data = json.loads(verdict.read_text())
    assert data["infeasible"] is True and data["problem"] == "penned"
    assert [a["infeasible"] for a in data["arms"]] == [True]

    r = ilqarm("certify", CROSS, "--cells", "64", cwd=tmp_path, timeout=600)
    assert r.returncode == 3, (r.stdout, r.stderr)
    assert "a0: not proven" in r.stdout and "a1: not proven" in r.stdout

    for args, words in ((["--cells", "100"], "--cells 100"), ([], "arms[0].start")):
        bad = tmp_path / "bad.toml"
        bad.write_text(bad_problem_text(*BAD_START))
        out = tmp_path / "bad.json"
        r = ilqarm("certify", CROSS if args else bad, *args, "--json", out, cwd=tmp_path)
        assert r.returncode == 2 and words in r.stderr, (r.stdout, r.stderr)
        assert not out.exists()
