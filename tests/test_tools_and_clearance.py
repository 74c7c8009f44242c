"""Tools on the flange and the clearance a problem sets: parsing (presets, primitives, TCP, bad
specs named by field), the collision model of an arm that carries one (per arm, not the other
arm's), the PyBullet cell colliding with the same capsules, and the start/goal rules (touching:
refused; inside the clearance: accepted with a warning, and the plan may be that close only
near it)."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from planner.collision import CellCollision
from planner.problem import ProblemError, load_problem, parse_problem
from planner.robot import DOF, TOOL_LINK
from planner.states import check_states
from planner.strategy import plan
from planner.tool import parse_tool, same_tool, tool_to_dict
from planner.validate import CellValidator

ROOT = Path(__file__).resolve().parents[1]
CROSS = ROOT / "configs" / "problems" / "dual_ur5e_cross.toml"
START = [2.342, -1.6, 1.6, -1.571, -1.571, 0.0]
GOAL = [3.942, -1.6, 1.6, -1.571, -1.571, 0.0]


def problem_dict(tools=(None, None), clearance=None, start=START, goal=GOAL):
    arms = []
    for name, base, tool in (("a0", [-0.4, 0, 0, 0], tools[0]), ("a1", [0.4, 0, 0, math.pi], tools[1])):
        arm = {"name": name, "base": base, "start": list(start), "goal": list(goal)}
        if tool is not None:
            arm["tool"] = tool
        arms.append(arm)
    data = {"name": "t", "arms": arms}
    if clearance is not None:
        data["clearance"] = clearance
    return data


# --- tools ----------------------------------------------------------------------------------

def test_the_gripper_preset_in_both_states():
    open_, closed = (parse_tool({"preset": "robotiq_2f85", "state": s}) for s in ("open", "closed"))
    assert parse_tool("robotiq_2f85").state == "open"  # the default state
    assert open_.capsules and closed.capsules
    assert all(c.link == TOOL_LINK and c.joint == DOF and c.name.startswith("tool.") for c in closed.capsules)
    # open, the fingers are far apart; closed, they meet on the tool axis
    span = lambda t: max(abs(p[0]) + c.radius for c in t.capsules for p in (c.p0, c.p1))  # noqa: E731
    assert span(open_) > span(closed)
    np.testing.assert_allclose(open_.tcp[:3], [0.0, 0.0, 0.1558], atol=1e-4)
    assert open_.visual and all(Path(p).is_file() for p, _ in open_.visual)
    assert not same_tool(open_, closed) and same_tool(open_, parse_tool("robotiq_2f85"))


def test_primitives_become_enclosing_capsules():
    tool = parse_tool({"name": "probe", "tcp": [0, 0, 0.12, 0, 0, math.pi / 2], "primitives": [
        {"type": "cylinder", "center": [0, 0, 0.05], "radius": 0.02, "length": 0.1},
        {"type": "sphere", "center": [0, 0, 0.11], "radius": 0.01},
        {"type": "box", "center": [0, 0.03, 0.02], "size": [0.04, 0.02, 0.08]},
        {"type": "capsule", "p0": [0, 0, 0], "p1": [0, 0, 0.03], "radius": 0.035}]})
    assert tool.name == "probe" and len(tool.capsules) >= 4
    np.testing.assert_allclose(tool.tcp_pose[:3, 3], [0, 0, 0.12])
    np.testing.assert_allclose(tool.tcp_pose[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # rz 90 deg
    rng = np.random.default_rng(0)

    def inside(pts):
        d = np.full(len(pts), np.inf)
        for c in tool.capsules:
            seg = c.p1 - c.p0
            s = np.clip((pts - c.p0) @ seg / max(float(seg @ seg), 1e-18), 0, 1)
            d = np.minimum(d, np.linalg.norm(pts - c.p0 - s[:, None] * seg, axis=1) - c.radius)
        return d <= 1e-9

    # points of the cylinder (radius 0.02, z 0..0.1) and of the box are inside the capsules
    r, a, z = 0.02 * np.sqrt(rng.uniform(0, 1, 500)), rng.uniform(0, 2 * np.pi, 500), rng.uniform(0, 0.1, 500)
    assert inside(np.column_stack([r * np.cos(a), r * np.sin(a), z])).all()
    box = rng.uniform(-0.5, 0.5, (500, 3)) * [0.04, 0.02, 0.08] + [0, 0.03, 0.02]
    assert inside(box).all()
    assert 0 < tool.excess < 0.03
    # round trip through the problem file
    data = problem_dict(tools=(tool_to_dict(tool), None))
    problem = parse_problem(tomllib.loads(parse_problem(data).to_toml()))
    assert same_tool(problem.arms[0].tool, tool) and problem.arms[1].tool is None


@pytest.mark.parametrize("spec,field", [
    ("no_such_gripper", "arms[0].tool"),
    ({"preset": "robotiq_2f85", "state": "half"}, "arms[0].tool.state"),
    ({"preset": "robotiq_2f85", "colour": "red"}, "arms[0].tool.colour"),
    ({"primitives": []}, "arms[0].tool.primitives"),
    ({"primitives": [{"type": "cone", "center": [0, 0, 0]}]}, "arms[0].tool.primitives[0].type"),
    ({"primitives": [{"type": "sphere", "center": [0, 0, 0], "radius": -1}]},
     "arms[0].tool.primitives[0].radius"),
    ({"primitives": [{"type": "box", "center": [0, 0], "size": [1, 1, 1]}]},
     "arms[0].tool.primitives[0].center"),
    ({"primitives": [{"type": "sphere", "center": [0, 0, 5.0], "radius": 0.1}]},
     "arms[0].tool.primitives[0].center[2]"),
    ({"primitives": [{"type": "sphere", "center": [0, 0, 0.1], "radius": 0.01}], "tcp": [0, 0]},
     "arms[0].tool.tcp"),
    ({"primitives": [{"type": "box", "center": [0, 0, 0.1], "size": [0.1, 0.1, 0.1],
                      "axes": [[1, 0, 0], [1, 1, 0], [0, 0, 1]]}]}, "arms[0].tool.primitives[0].axes"),
    (42, "arms[0].tool"),
])
def test_bad_tool_specs_name_the_field(spec, field):
    with pytest.raises(ProblemError) as exc:
        parse_problem(problem_dict(tools=(spec, None)))
    assert exc.value.field == field, str(exc.value)
    with pytest.raises(ProblemError):  # (ToolError is one) from the tool parser alone, too
        parse_tool(spec)


def test_a_tool_belongs_to_its_arm_and_collides_with_all_but_its_wrist_3():
    problem = parse_problem(problem_dict(tools=("robotiq_2f85", None)))
    m0, m1 = problem.arm_models
    assert sum(c.link == TOOL_LINK for c in m0.capsules) > 0 and all(c.link != TOOL_LINK for c in m1.capsules)
    names = [c.name for c in m0.capsules]
    pairs = {frozenset((names[i], names[j])) for i, j in m0.self_pairs}
    tool = [n for n in names if n.startswith("tool.")]
    wrist3 = [c.name for c in m0.capsules if c.link == "wrist_3_link"]
    assert not any(frozenset((t, w)) in pairs for t in tool for w in wrist3)
    assert any(frozenset((t, "forearm.forearm_tube")) in pairs for t in tool)
    cell = CellCollision(problem)
    assert cell.valid[0].all() and not cell.valid[1].all()  # a1 fills fewer slots
    q = np.array([[START, START], [GOAL, GOAL]])
    dist = cell.evaluate(q, gradients=False)
    # every pair with a1's empty slots is +inf; every real pair is finite
    C = cell.valid.shape[1]
    empty = [c for c in range(C) if not cell.valid[1, c]]
    inter = dist.inter.d.reshape(2, -1)
    for k, (_ca, cb) in enumerate(cell.inter_caps):
        assert np.isinf(inter[:, k]).all() == (cb in empty)


def test_the_tool_changes_what_the_planner_sees():
    """A gripper pointing down at the floor: the bare arm is clear, with the gripper it touches."""
    down = [0.0, -1.0, 2.3, -2.9, -1.5708, 0.0]  # the wrist low over the floor, flange pointing down
    bare = parse_problem(problem_dict(start=down, goal=down))
    cell = CellCollision(bare)
    q = np.array([[down, [0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0]]])
    bare_floor = cell.evaluate(q, gradients=False).env.d[0, 0].min()
    gripped = parse_problem(problem_dict(tools=("robotiq_2f85", None), start=down, goal=down))
    tool_floor = CellCollision(gripped).evaluate(q, gradients=False).env.d[0, 0].min()
    assert tool_floor < bare_floor - 0.1  # the gripper reaches 0.16 m beyond the flange


def test_cell_and_problem_must_agree_on_tools(tmp_path):
    from hw_adapters.cellspec import load_setup

    bare = tmp_path / "bare.toml"
    bare.write_text(parse_problem(problem_dict()).to_toml())
    with pytest.raises(ValueError, match="robotiq_2f85"):
        load_setup(ROOT / "configs" / "cells" / "dual_ur5e.toml", bare)
    setup = load_setup(ROOT / "configs" / "cells" / "dual_ur5e.toml", CROSS)
    assert all(a.tool is not None and a.tool.preset == "robotiq_2f85" for a in setup.arms)


def test_the_pybullet_cell_collides_with_the_tool_capsules():
    from hw_adapters.cellspec import ArmSetup
    from hw_adapters.pybullet_cell import PyBulletCell

    gripper = parse_tool("robotiq_2f85")
    up = (0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0)
    with PyBulletCell([ArmSetup("a0", (0.0, 0.0, 0.0, 0.0), up, gripper)]) as cell:
        cell.run_cycle()
        assert not cell.contacts
        # fold the wrist so that the gripper meets the forearm (the planner's model: -8 cm)
        cell.reset_arm("a0", (0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi, 0.0))
        cell.run_cycle()
        contacts = [c for c in cell.contacts if "tool" in c.a + c.b]
        assert contacts, cell.contacts


# --- clearance ---------------------------------------------------------------------------------

def test_clearance_from_the_file_and_overridden(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(parse_problem(problem_dict(clearance=0.02)).to_toml())
    assert load_problem(path).clearance == 0.02
    assert load_problem(path, clearance=0.005).clearance == 0.005
    assert parse_problem(problem_dict()).clearance == 0.01  # the default
    for bad in (-0.01, 0.5, "1cm", float("nan")):
        with pytest.raises(ProblemError, match="clearance"):
            parse_problem(problem_dict(clearance=bad))


def _close_start_problem():
    """The two wrists 6 mm apart at the start on UR's meshes (inside the default 1 cm
    clearance; their capsules overlap by 7 mm: the fine model tells), the arms turning away
    from each other to their goals."""
    reach = [-1.6, 1.45, -1.4208, -1.5708, 0.0]
    data = problem_dict(tools=("robotiq_2f85", "robotiq_2f85"))
    data["arms"][0]["start"], data["arms"][1]["start"] = [math.pi] + reach, [math.pi + 0.26] + reach
    data["arms"][0]["goal"], data["arms"][1]["goal"] = [math.pi - 0.8] + reach, [math.pi + 1.1] + reach
    return data


def test_a_start_inside_the_clearance_is_accepted_with_a_warning_and_a_touching_one_refused():
    problem = check_states(parse_problem(_close_start_problem()))
    assert len(problem.warnings) == 1 and "the start is inside the 0.01 m clearance" in problem.warnings[0]
    assert " vs a1/" in problem.warnings[0]  # the pair is named (the two wrists)
    assert check_states(replace(problem, clearance=0.003)).warnings == ()
    touching = problem_dict(start=[0.0, 0.5, 0.0, 0.0, 0.0, 0.0])  # the upper arm in the floor
    with pytest.raises(ProblemError, match=r"arms\[0\]\.start.*: in collision: a0/.* vs floor"):
        check_states(parse_problem(touching))


def test_the_plan_may_be_that_close_only_near_the_start():
    problem = check_states(parse_problem(_close_start_problem()))
    result = plan(problem)
    assert result.success, result.message
    relaxed = result.validation["relaxed"]
    assert relaxed and all("near the start" in r and "allowed down to" in r for r in relaxed)
    # the same motion judged without the allowance fails
    validator = CellValidator(problem)
    validator.relaxing = False
    assert not validator.validate(result.q, result.qd, result.qdd).collision_free
    # the plan, then back to the start state: coming that close again later, away from the
    # plan's beginning, is refused (the allowance ends where the pair first reaches the clearance)
    q = np.concatenate([result.q, result.q[::-1][1:]])
    qd = np.concatenate([result.qd, -result.qd[::-1][1:]])
    qdd = np.concatenate([result.qdd, result.qdd[::-1]])
    assert not CellValidator(problem).validate(q, qd, qdd).collision_free


def test_plan_command_takes_the_clearance_and_warns(tmp_path):
    import json
    import subprocess
    import sys

    close = tmp_path / "close.toml"
    close.write_text(parse_problem(_close_start_problem()).to_toml())
    out = tmp_path / "plan.json"
    r = subprocess.run([sys.executable, "-m", "ilqarm_exec", "plan", close, "--out", out, "--no-record",
                        "--clearance", "0.008"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "warning:" in r.stderr and "inside the 0.008 m clearance" in r.stderr
    assert json.loads(out.read_text())["validation"]["relaxed"]
    r = subprocess.run([sys.executable, "-m", "ilqarm_exec", "plan", close, "--out", out, "--no-record",
                        "--clearance", "-1"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "clearance" in r.stderr and "Traceback" not in r.stderr
