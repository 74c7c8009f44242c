"""The benchmark scenario generator: layouts, determinism, the instance conditions, files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from planner.cell import load_cell
from planner.collision import CellCollision
from planner.problem import load_problem
from planner.scenarios import (
    CELL_BASES,
    RING_RADIUS,
    SCENARIOS,
    GeneratorSettings,
    generate,
    generate_instance,
    get_scenario,
    min_distances,
    ring_bases,
    straight_lines,
    verdict_minimum,
    write_instances,
)
from planner.states import check_problem_states

ROOT = Path(__file__).resolve().parents[1]
COUNT = 2
SEED = 11


@pytest.fixture(scope="module")
def instances():
    return {name: generate(name, COUNT, seed=SEED) for name in SCENARIOS}


def _line(problem, samples=50):
    start = np.array([a.start for a in problem.arms])
    goal = np.array([a.goal for a in problem.arms])
    return straight_lines(start[None], goal[None], samples)[0]


def _line_min(problem, samples=50):
    """The straight line's distances on the validator's model (the generators' default)."""
    return verdict_minimum(CellCollision(problem), _line(problem, samples), 0.0)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_ring_layout_faces_centre(n):
    bases = np.array(get_scenario(f"ring{n}").bases)
    assert bases.shape == (n, 4)
    assert np.allclose(np.hypot(bases[:, 0], bases[:, 1]), RING_RADIUS)
    assert np.allclose(bases[:, 2], 0.0)
    phi = np.arctan2(bases[:, 1], bases[:, 0])
    steps = np.diff(np.unwrap(np.sort(np.mod(phi, 2 * np.pi))))
    assert np.allclose(steps, 2 * np.pi / n)
    # base +x axis points at the centre: yaw = phi + pi
    x_axis = np.stack([np.cos(bases[:, 3]), np.sin(bases[:, 3])], axis=1)
    assert np.allclose(x_axis, -bases[:, :2] / RING_RADIUS, atol=1e-9)
    assert np.allclose(bases[0], [0.6, 0.0, 0.0, math.pi])


def test_obstacle_scenarios_share_the_layout():
    assert get_scenario("ring2_obs").bases == get_scenario("ring2").bases
    assert get_scenario("cell_obs").bases == get_scenario("cell").bases
    assert SCENARIOS["ring2_obs"].obstacles and SCENARIOS["cell_obs"].obstacles
    assert not any(SCENARIOS[s].obstacles for s in ("ring2", "ring3", "ring4", "cell"))


def test_cell_layout_and_cell_file():
    assert np.allclose(get_scenario("cell").bases, [(-0.4, 0, 0, 0), (0.4, 0, 0, math.pi)])
    cell = load_cell(ROOT / "configs" / "cells" / "dual_ur5e.toml")
    assert [a.name for a in cell.arms] == ["a0", "a1"]
    assert np.allclose([a.base for a in cell.arms], CELL_BASES)
    assert abs(cell.arms[1].base[0] - cell.arms[0].base[0]) == pytest.approx(0.8)


def test_instances_have_the_scenarios_bases_and_names(instances):
    for name, problems in instances.items():
        assert [p.name for p in problems] == [f"{name}-{i:04d}" for i in range(COUNT)]
        for p in problems:
            assert np.allclose([a.base for a in p.arms], SCENARIOS[name].bases)
            assert p.dt == 0.1 and p.steps == 50
            assert [a.name for a in p.arms] == [f"a{i}" for i in range(p.n_arms)]


def test_deterministic_for_a_seed(instances):
    again = generate("ring2", COUNT, seed=SEED)
    assert [p.to_toml() for p in again] == [p.to_toml() for p in instances["ring2"]]
    obs = generate_instance("ring2_obs", 1, seed=SEED)
    assert obs.to_toml() == instances["ring2_obs"][1].to_toml()  # independent of count
    other = generate("ring2", COUNT, seed=SEED + 1)
    assert [p.to_toml() for p in other] != [p.to_toml() for p in instances["ring2"]]


def test_start_and_goal_clear_and_within_sampling_ranges(instances):
    for problems in instances.values():
        for p in problems:
            cell = CellCollision(p)
            for key in ("start", "goal"):
                q = np.array([[getattr(a, key) for a in p.arms]])
                assert verdict_minimum(cell, q, 0.02)[0] > 0.02
                assert np.all(np.abs(q) <= math.pi)
                assert np.all((q[..., 1] >= -math.pi) & (q[..., 1] <= 0.0))  # shoulder_lift
            check_problem_states(p)  # the problem parser's own check agrees


def test_straight_line_collides(instances):
    for problems in instances.values():
        for p in problems:
            assert _line_min(p).min() < 0.0, p.name


def test_states_are_drawn_on_the_validators_model_or_on_the_capsules():
    """By default a start or goal needs its 2 cm on the validator's model only (capsules, and the
    pieces where the capsules are closer): some of the dual cell's full-range states are closer
    on the capsules; with ``model="capsules"`` every one keeps 2 cm on the capsules and its line
    touches there."""
    fine = [generate_instance("cell", i, SEED, GeneratorSettings(joint_range="full")) for i in range(12)]
    capsules_only = [generate_instance("cell", i, SEED, GeneratorSettings(joint_range="full", model="capsules"))
                     for i in range(4)]

    def capsule_minimum(p):
        q = np.array([[a.start for a in p.arms], [a.goal for a in p.arms]])
        return float(min_distances(CellCollision(p), q).min())

    assert any(capsule_minimum(p) <= 0.02 for p in fine)
    for p in capsules_only:
        assert capsule_minimum(p) > 0.02
        assert min_distances(CellCollision(p), _line(p)).min() < 0.0
    with pytest.raises(ValueError):
        GeneratorSettings(model="meshes")


def test_obstacles(instances):
    st = GeneratorSettings()
    for name in ("ring2_obs", "cell_obs"):
        bases_xy = np.array(SCENARIOS[name].bases)[:, :2]
        for p in instances[name]:
            assert 3 <= len(p.obstacles) <= 5
            for o in p.obstacles:
                dims = (list(o.size) if o.type == "box" else
                        [o.radius] + ([o.length] if o.type == "cylinder" else []))
                assert all(0.05 <= d <= 0.15 for d in dims)
                half_h = o.size[2] / 2 if o.type == "box" else (
                    o.radius if o.type == "sphere" else o.length / 2)
                assert o.center[2] - half_h >= st.min_height - 1e-12  # above the floor
                dist = np.linalg.norm(bases_xy - o.center[:2], axis=1)
                assert np.all(dist > st.base_keepout)  # clear of the bases
                assert np.count_nonzero(dist <= st.reach) >= 2  # shared workspace
    for name in ("ring2", "ring3", "ring4", "cell"):
        assert all(not p.obstacles for p in instances[name])


def test_written_files_parse(tmp_path, instances):
    paths = write_instances("ring2_obs", COUNT, tmp_path / "out", seed=SEED)
    assert [p.name for p in paths] == [f"ring2_obs-{i:04d}.toml" for i in range(COUNT)]
    for path, expected in zip(paths, instances["ring2_obs"]):
        loaded = load_problem(path)
        assert loaded.name == expected.name
        assert loaded.to_toml() == expected.to_toml()
    again = write_instances("ring2_obs", COUNT, tmp_path / "again", seed=SEED)
    assert [p.read_text() for p in again] == [p.read_text() for p in paths]  # same seed, same files


def test_ring_bases_helper_and_bad_arguments():
    assert ring_bases(4)[1] == pytest.approx((0.0, 0.6, 0.0, -math.pi / 2))
    with pytest.raises(ValueError):
        get_scenario("ring5")
    with pytest.raises(ValueError):
        generate("ring2", 1, seed=-1)
    with pytest.raises(ValueError):
        GeneratorSettings(line_samples=20)


def test_default_cross_problem():
    p = load_problem(ROOT / "configs" / "problems" / "dual_ur5e_cross.toml")
    assert np.allclose([a.base for a in p.arms], CELL_BASES)
    cell = CellCollision(p)
    for key in ("start", "goal"):
        q = np.array([[getattr(a, key) for a in p.arms]])
        assert cell.evaluate(q, gradients=False).minimum() > 0.02
    line = np.array([[a.start + f * (a.goal - a.start) for a in p.arms] for f in np.linspace(0, 1, 101)])
    dist = cell.evaluate(line, gradients=False)
    assert dist.inter.d.min() < 0  # moved straight, the arms (their grippers) run into each other
    assert _line_min(p).min() < 0


def test_cli_names_match_the_planner():
    from ilqarm_exec.cli.planning import LARGER_SCENARIO_NAMES, SCENARIO_NAMES, VARIANT_NAMES
    from planner.bench import VARIANTS
    from planner.scenarios import SCALING_SCENARIOS

    assert SCENARIO_NAMES == tuple(SCENARIOS)
    assert LARGER_SCENARIO_NAMES == tuple(SCALING_SCENARIOS)
    assert VARIANT_NAMES == VARIANTS


def test_inter_arm_line_collision_option():
    settings = GeneratorSettings(line_collision="inter")
    p = generate_instance("cell", 0, seed=SEED, settings=settings)
    start = np.array([a.start for a in p.arms])
    goal = np.array([a.goal for a in p.arms])
    line = start[None] + (goal - start)[None] * np.linspace(0, 1, 50)[:, None, None]
    assert CellCollision(p).evaluate(line, gradients=False).inter.d.min() < 0
    with pytest.raises(ValueError):
        GeneratorSettings(line_collision="self")


def test_full_joint_range_instances_are_joinable_and_have_time_enough():
    """Over +-2 pi, a start and a goal on either side of shoulder_lift = pi/2 (upper arm down
    through the floor) cannot be joined: such pairs are not drawn; and a long motion gets a
    horizon of 1.8 times its minimum duration (the 5 s otherwise)."""
    from planner.robot import load_arm_model
    from planner.scenarios import FLOOR_WALLS, HORIZON_SLACK, SHOULDER_LIFT, same_floor_band

    s = np.zeros((3, 1, 6))
    g = np.zeros((3, 1, 6))
    s[:, 0, SHOULDER_LIFT] = [-1.0, -1.0, 4.0]
    g[:, 0, SHOULDER_LIFT] = [-2.5, 4.0, 5.5]  # same band / across pi/2 / both in [pi, 2 pi]
    assert same_floor_band(s, g).tolist() == [True, False, True]
    limits = load_arm_model().limits
    long = 0
    for i in range(4):
        p = generate_instance("cell", i, SEED, GeneratorSettings(joint_range="full"))
        starts = np.array([a.start for a in p.arms])
        goals = np.array([a.goal for a in p.arms])
        assert same_floor_band(starts[None], goals[None])[0]
        for a in p.arms:
            lo, hi = sorted((a.start[SHOULDER_LIFT], a.goal[SHOULDER_LIFT]))
            assert not any(lo <= w <= hi for w in FLOOR_WALLS)
        need = float(np.max(limits.min_durations(goals - starts)))
        assert p.horizon >= max(5.0, HORIZON_SLACK * need - p.dt)
        long += p.horizon > 5.0
    assert long > 0  # over +-2 pi most motions need more than 5 s / 1.8


def test_larger_rings_keep_ring4s_neighbour_spacing():
    """ring6 / ring8 (planning time against the number of arms): neighbours 0.85 m apart as in
    ring4, instances drawn like the paper's (clear starts and goals, a colliding straight line)."""
    from planner.scenarios import RING_SPACING, SCALING_SCENARIOS

    ring4 = np.array(get_scenario("ring4").bases)[:, :2]
    assert np.isclose(np.linalg.norm(ring4[0] - ring4[1]), RING_SPACING)
    for name, n in (("ring6", 6), ("ring8", 8)):
        sc = get_scenario(name)
        assert sc is SCALING_SCENARIOS[name] and sc.n_arms == n and name not in SCENARIOS
        xy = np.array(sc.bases)[:, :2]
        assert np.allclose(np.linalg.norm(xy - np.roll(xy, 1, axis=0), axis=1), RING_SPACING)
        p = generate_instance(name, 0, seed=SEED)
        assert p.n_arms == n and _line_min(p).min() < 0
