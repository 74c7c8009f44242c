"""Warm re-solve from a running plan vs a cold solve of the same problem (issue 16).

For each instance of a scenario: plan it (the strategy), pick a splice knot at random, change
the world (``goal``: one arm's goal moved by up to ``--goal-step`` rad per joint; ``obstacle``: a
sphere placed on the running plan's remaining path, at a link of one arm some knots after the
splice; ``moved``: a sphere the running plan already avoids -- an ``obstacle`` update re-solved
and spliced in first -- moved 1-3 cm, as a sphere at 0.1-0.3 m/s published at 10 Hz is from
one update to the next, the splice one update later), then solve the tail problem warm
(``planner.replan.replan``) and cold (the same tail problem from the solver's default
initializations), interleaved, ``--repeat`` times each,
keeping each one's fastest time; and warm in a ``ReplanSession`` that has the running world's
collision models (as the solve worker has them: the update's world differs from it in goals
or obstacles). Prints per update kind: solved, median times, median of the
per-instance ratio warm / cold, iterations, and whether every spliced plan passes the
executor's Ruckig check and streams, before the splice, exactly what the running plan streams.

    python tools/bench_replan.py ring2 ring4 --count 30 --seed 0
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ilqarm_exec.execution.interpolate import PlanInterpolator  # noqa: E402
from planner.collision import CellCollision  # noqa: E402
from planner.fields import ProblemError  # noqa: E402
from planner.problem import Obstacle, Problem  # noqa: E402
from planner.replan import ReplanOptions, ReplanSession, replan  # noqa: E402
from planner.scenarios import generate_instance  # noqa: E402
from planner.strategy import StrategyOptions  # noqa: E402
from planner.strategy import plan as strategy_plan  # noqa: E402

KINDS = ("goal", "obstacle", "moved")
UPDATE_PERIOD_S = 0.1  # "moved": the time between two updates of a moving sphere (10 Hz)


def changed_world(kind: str, problem: Problem, running, knot: int, rng: np.random.Generator,
                  goal_step: float) -> Problem | None:
    """The world after one update, or None when the draw is not a usable update."""
    if kind == "goal":
        arm = int(rng.integers(problem.n_arms))
        lim = problem.robot.limits
        goal = np.clip(problem.arms[arm].goal + rng.uniform(-goal_step, goal_step, 6),
                       lim.position_lower, lim.position_upper)
        arms = list(problem.arms)
        arms[arm] = dataclasses.replace(arms[arm], goal=goal)
        return dataclasses.replace(problem, arms=tuple(arms))
    # obstacle: a sphere where one arm's forearm/wrist will be a few knots after the splice
    later = min(running.steps, knot + int(rng.integers(5, 15)))
    cell = CellCollision(problem)
    poses = cell.frames(running.q[later][None]).poses[0]  # (N, 7, 4, 4)
    arm = int(rng.integers(problem.n_arms))
    link = int(rng.integers(3, 6))
    centre = poses[arm, link, :3, 3] + rng.normal(0.0, 0.03, 3)
    if centre[2] < 0.15:
        return None
    sphere = Obstacle("sphere", centre, radius=float(rng.uniform(0.04, 0.08)))
    return dataclasses.replace(problem, obstacles=problem.obstacles + (sphere,))


def moved_update(problem: Problem, running, rng: np.random.Generator, options: ReplanOptions,
                 goal_step: float):
    """A sphere the arms already avoid, moved: the ``obstacle`` update re-solved and spliced
    in first (the running plan now passes it; the executor's check must take that splice),
    then the sphere where it is ``UPDATE_PERIOD_S`` later at 0.1-0.3 m/s in a random
    direction, the next splice one update later. Returns
    (running plan, its world, the moved world, splice knot) or None (not usable)."""
    knot = int(rng.integers(2, max(3, running.steps - 8)))
    first_world = changed_world("obstacle", problem, running, knot, rng, goal_step)
    if first_world is None:
        return None
    try:
        first = replan(running, first_world, knot, options)
    except ProblemError:
        return None
    if not first.success:
        return None
    try:
        PlanInterpolator(first.plan)  # the executor would have spliced it in
    except Exception:  # noqa: BLE001 - rejected (e.g. the jerk limit): it would not be running
        return None
    sphere = first_world.obstacles[-1]
    direction = rng.normal(size=3)
    step = direction / np.linalg.norm(direction) * rng.uniform(0.1, 0.3) * UPDATE_PERIOD_S
    moved = dataclasses.replace(first_world, obstacles=first_world.obstacles[:-1] + (
        dataclasses.replace(sphere, center=sphere.center + step),))
    later = knot + max(1, round(UPDATE_PERIOD_S / problem.dt))
    if later > first.plan.steps - 2:
        return None
    return first.plan, first_world, moved, later


def kept_models_solve(running, problem: Problem, world: Problem, knot: int, options: ReplanOptions) -> float:
    """The warm re-solve's time in a session that knows the running world (what the solve
    worker has when the update comes: ``SolveWorker.prepare`` built its models)."""
    session = ReplanSession()
    session.models.get(problem)
    return session.replan(running, world, knot, options).solve_time_s


def stream_matches(running, spliced, knot: int) -> tuple[bool, bool]:
    """(Ruckig-checked, identical stream before knot - 1) for the spliced plan."""
    try:
        new = PlanInterpolator(spliced)
    except Exception:  # noqa: BLE001 - a rejected plan is a result here
        return False, False
    try:
        old = PlanInterpolator(running)
    except Exception:  # noqa: BLE001 - a running plan over the jerk limit: nothing to compare with
        return True, False
    t_end = (knot - 1) * running.dt
    times = np.arange(0.0, t_end + 1e-9, old.period)
    same = all(np.allclose(np.concatenate(old.sample(t)), np.concatenate(new.sample(t)), atol=1e-12)
               for t in times)
    return True, same


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", nargs="+")
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--goal-step", type=float, default=0.5)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--no-stream-check", action="store_true")
    args = ap.parse_args(argv)
    kinds = args.kinds.split(",")
    options = ReplanOptions()
    for scenario in args.scenarios:
        rows = {k: [] for k in kinds}
        for index in range(args.count):
            problem = generate_instance(scenario, index, args.seed)
            running = strategy_plan(problem, StrategyOptions(time_limit=10.0))
            if not running.success:
                continue
            running_ok = True
            if not args.no_stream_check:
                try:
                    PlanInterpolator(running)
                except Exception:  # noqa: BLE001 - the planner's plan may exceed the jerk limit
                    running_ok = False
            rng = np.random.default_rng([args.seed, index, 16])
            for kind in kinds:
                base, base_world = running, problem  # the plan running when the update comes
                for _ in range(20):  # draws until the update is usable
                    if kind == "moved":
                        drawn = moved_update(problem, running, rng, options, args.goal_step)
                        if drawn is None:
                            continue
                        base, base_world, world, knot = drawn
                    else:
                        knot = int(rng.integers(2, max(3, running.steps - 5)))
                        world = changed_world(kind, problem, running, knot, rng, args.goal_step)
                        if world is None:
                            continue
                    try:
                        warm = replan(base, world, knot, options)
                    except ProblemError:
                        continue  # the new goal / obstacle touches: not an update to plan for
                    break
                else:
                    continue
                cold = replan(base, world, knot, options, warm=False)
                tw, tc, tk = [warm.solve_time_s], [cold.solve_time_s], []
                for rep in range(args.repeat):
                    if rep:
                        tw.append(replan(base, world, knot, options).solve_time_s)
                        tc.append(replan(base, world, knot, options, warm=False).solve_time_s)
                    tk.append(kept_models_solve(base, base_world, world, knot, options))
                checked, same = (True, True) if args.no_stream_check else stream_matches(
                    base, warm.plan, knot) if warm.success else (False, False)
                rows[kind].append(dict(index=index, running_checked=running_ok, knot=knot,
                                       warm_ok=warm.success, cold_ok=cold.success,
                                       warm_s=min(tw), cold_s=min(tc), kept_s=min(tk), warm_it=warm.iterations,
                                       cold_it=cold.iterations, used_warm=warm.warm,
                                       checked=checked, same=same, arms=problem.n_arms))
                print(f"{scenario}-{index:04d} {kind:8s} knot {knot:2d}: warm {warm.success} "
                      f"{min(tw) * 1e3:7.1f} ms {warm.iterations:3d} it{'' if warm.warm else ' (cold fallback)'}"
                      f" (models kept {min(tk) * 1e3:7.1f} ms)"
                      f" | cold {cold.success} {min(tc) * 1e3:7.1f} ms {cold.iterations:3d} it"
                      f" | Ruckig {checked} stream kept {same}", flush=True)
        for kind, r in rows.items():
            if not r:
                continue
            ratio = [x["warm_s"] / x["cold_s"] for x in r]
            kept = [x["kept_s"] / x["cold_s"] for x in r]
            med = {key: np.median([x[key] for x in r]) for key in ("warm_s", "cold_s", "kept_s", "warm_it", "cold_it")}
            print(f"\n{scenario} {kind}: {len(r)} updates, solved warm {sum(x['warm_ok'] for x in r)}"
                  f" / cold {sum(x['cold_ok'] for x in r)}; median warm {med['warm_s'] * 1e3:.1f} ms, "
                  f"cold {med['cold_s'] * 1e3:.1f} ms; median ratio warm/cold {np.median(ratio):.2f} "
                  f"(p25 {np.percentile(ratio, 25):.2f}, p75 {np.percentile(ratio, 75):.2f}); with the "
                  f"models kept {med['kept_s'] * 1e3:.1f} ms, ratio {np.median(kept):.2f} "
                  f"(p25 {np.percentile(kept, 25):.2f}, p75 {np.percentile(kept, 75):.2f}); iterations "
                  f"median {med['warm_it']:.0f} vs {med['cold_it']:.0f}; spliced plans Ruckig-checked "
                  f"{sum(x['checked'] for x in r)} (running plans {sum(x['running_checked'] for x in r)}), "
                  f"stream kept before the splice {sum(x['same'] for x in r)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
