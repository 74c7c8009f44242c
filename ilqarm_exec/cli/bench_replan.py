"""``ilqarm bench-replan``: replanning while moving on an embedded PyBullet cell (issue 16).

Every run plans the default problem (or its reverse) from where the arms are, executes it with
a ``Replanner`` (online: checks at 10 Hz) behind the executor's ``update`` queryable, and drives
one scenario over Zenoh, as a client would (``RemoteClient.update``):

* ``goal``     at a random time in the middle of the motion, a random arm's goal moves by up to
  0.3 rad per joint (redrawn until it is clear of everything): the arms must reach the new goals
  without a stop;
* ``crossing`` a sphere (radius 5-10 cm) crosses the shared workspace between the arms along y
  at 0.1-0.3 m/s, its position (where it is when each update is sent) and velocity published at
  10-30 Hz (timed to pass the middle at a random moment of the motion; it comes from outside:
  over the plan's first second it stays 15 cm from the arms).

Per run: outcome (reached the goals without a stop, or stopped), the updates sent, re-solves
spliced, and the measured motion's smallest distance to the sphere where it really was (the
capsules of every arm against its true position at each state report) and between the arms,
against the planner's clearance; the sphere is in the PyBullet cell too (``sim_control.SimWorld``:
the cell moves it on at its velocity, and a contact with an arm faults the arm: counted). A run
that stops is watched on until the sphere has gone its way (a second and a half past the plan's
duration): a sphere that runs into stopped arms counts as much as arms that run into it.
"""

from __future__ import annotations

import collections
import threading
import time

import numpy as np

from .bench_scaling import Tap, bench_inputs, inter_arm_distances
from .common import EXIT_BAD_INPUT, EXIT_OK, err, positive_int
from .executing import add_executor_arguments

SCENARIOS = ("goal", "crossing")
EXIT_UNSOLVED = 3


def add_bench_replan(subparsers) -> None:
    p = subparsers.add_parser(
        "bench-replan", help="replanning while moving on an embedded PyBullet cell: changed goals, "
                             "crossing obstacles (re-solves, stops, distances)",
        description="Execute the default problem (and its reverse) while goals change and spheres "
                    "cross the workspace, updates sent over Zenoh; print per run and in total.")
    p.add_argument("--runs", type=positive_int, default=10, help="runs of every scenario (default 10)")
    p.add_argument("--scenarios", default=",".join(SCENARIOS), help=f"comma-separated subset of {', '.join(SCENARIOS)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--verbose", action="store_true",
                   help="print the execution's events (times from its start) of every run that stopped or "
                        "came closer than the clearance")
    add_executor_arguments(p)
    p.set_defaults(func=cmd_bench_replan)


def _crossing(rng, duration: float):
    """(centre at t = 0, velocity, radius, publish rate Hz) of a sphere crossing between the arms."""
    speed = rng.uniform(0.1, 0.3)
    side = rng.choice([-1.0, 1.0])
    t_mid = rng.uniform(0.3, 0.8) * duration
    x, z = rng.uniform(-0.15, 0.15), rng.uniform(0.35, 0.7)
    velocity = np.array([0.0, -side * speed, 0.0])
    centre = np.array([x, side * speed * t_mid, z])
    return centre, velocity, float(rng.uniform(0.05, 0.1)), float(rng.uniform(10.0, 30.0))


def _publish(tap: Tap, port: int, messages, stop: threading.Event, counts: dict, sim_world) -> None:
    """Send ``messages`` ((seconds after the first command, update)) to the executor's
    ``update`` queryable over Zenoh, as a client would, until ``stop``; a moving sphere is also
    placed in the PyBullet cell (``sim_world``: it moves it on, and faults an arm it touches)."""
    from hw_adapters import zenoh_session

    from ..execution.cell import SIM_CELL_NAME
    from ..remote.client import RemoteClient, RemoteError, ServiceUnavailable

    try:  # connected before the motion starts: the first update goes out with it
        client = RemoteClient(SIM_CELL_NAME, zenoh_session.loopback_endpoint(port), connect_timeout=5.0,
                              wait_for="update")
    except ServiceUnavailable as exc:
        err(f"no update endpoint: {exc}")
        return
    with client:
        if not tap.started.wait(30):
            return
        t0 = tap.started_ns * 1e-9  # the sphere's clock (time.monotonic's)
        for at_s, message in messages:
            left = t0 + at_s - time.monotonic()
            if (left > 0 and stop.wait(left)) or stop.is_set():
                return
            if isinstance(message, tuple):  # a moving sphere: where it is now, as a sensor sees it
                centre, velocity, radius = message
                sphere = {"id": "crossing", "type": "sphere", "radius": radius,
                          "center": (centre + velocity * (time.monotonic() - t0)).tolist(),
                          "velocity": velocity.tolist()}
                sim_world.place(sphere)
                message = {"obstacles": [sphere]}
            try:
                client.update(message, timeout=5.0)
                counts["sent"] += 1
            except (RemoteError, ServiceUnavailable):
                counts["refused"] += 1


def cmd_bench_replan(args) -> int:
    from hw_adapters import zenoh_session
    from hw_adapters.sim_control import SimWorld
    from planner.collision import CellCollision
    from planner.fields import ProblemError
    from planner.states import check_states, with_starts
    from planner.strategy import plan as run_planner
    from planner.updates import apply_update, parse_update

    from ..execution.cell import DEFAULT_PROBLEM, SIM_CELL_NAME, embedded_cell, executor_link
    from ..execution.executor import Executor
    from ..execution.replanning import Replanner
    from ..execution.solve_worker import SolveWorker
    from ..remote.updates import UpdateEndpoint

    inputs = bench_inputs(args, SCENARIOS)
    if inputs is None:
        return EXIT_BAD_INPUT
    scenarios, problems, config = inputs
    forward = problems[0]
    rng = np.random.default_rng([args.seed, 16])
    names = tuple(a.name for a in forward.arms)
    limits = forward.robot.limits
    port = args.port or zenoh_session.free_port()
    rows: dict[str, list[dict]] = {s: [] for s in scenarios}
    worker = SolveWorker()
    try:
        with embedded_cell(problem=DEFAULT_PROBLEM, cell=None, cell_name=SIM_CELL_NAME, port=port), \
                executor_link(SIM_CELL_NAME, names, port, args.zenoh_config) as link:
            worker.wait_ready()
            assert link.wait_ready(config.ready_timeout) is None
            sim_world = SimWorld(link.session, SIM_CELL_NAME)
            k = 0
            for _ in range(args.runs):
                for scenario in scenarios:
                    q_meas, _ = link.measured()
                    problem = with_starts(problems[k % 2], q_meas)
                    plan = run_planner(problem)
                    if not plan.success:
                        err(f"run {k + 1}: not solved from the measured states: {plan.message}")
                        return EXIT_UNSOLVED
                    tap = Tap(names)
                    executor = Executor(link, limits, config, observer=tap)
                    link.observer = tap
                    replanner = Replanner(executor, problem, limits, config.rate_hz, worker=worker)
                    replanner.start_online()
                    endpoint = UpdateEndpoint(link.session, SIM_CELL_NAME, replanner)
                    counts = {"sent": 0, "refused": 0}
                    stop_sending = threading.Event()
                    sphere = None
                    if scenario == "goal":
                        for _ in range(50):  # a new goal clear of everything
                            arm = int(rng.integers(len(names)))
                            goal = np.clip(problem.arms[arm].goal + rng.uniform(-0.3, 0.3, 6),
                                           limits.position_lower, limits.position_upper)
                            update = {"goals": {names[arm]: goal.tolist()}}
                            try:
                                check_states(apply_update(problem, parse_update(update, problem)))
                                break
                            except ProblemError:
                                continue
                        at = rng.uniform(0.2, 0.7) * plan.duration
                        messages = [(at, update)]
                    else:
                        cell = CellCollision(problem)
                        first = plan.q[:min(plan.steps, int(round(1.0 / plan.dt))) + 1]  # the first second
                        for _ in range(50):  # a sphere that comes from outside: clear of that
                            centre, velocity, radius, rate = _crossing(rng, plan.duration)
                            path = centre[None] + velocity[None] * (np.arange(len(first)) * plan.dt)[:, None]
                            if cell.sphere_distances(first, path, radius).min() > 0.15:
                                break
                        sphere = (centre, velocity, radius)
                        # (the sphere's position is taken when each update is sent: _publish)
                        messages = [(i / rate, (centre, velocity, radius))
                                    for i in range(int((plan.duration + 1.0) * rate))]

                    thread = threading.Thread(target=_publish, daemon=True,
                                              args=(tap, port, messages, stop_sending, counts, sim_world))
                    thread.start()
                    t_start = time.monotonic_ns()
                    res = executor.execute(plan)
                    if sphere is not None:
                        # the sphere goes on after a stop: watched (measured states, contacts)
                        # until it has gone its way, as a stopped arm in a real cell would see it
                        thread.join(max(0.0, (t_start * 1e-9 + plan.duration + 1.5) - time.monotonic()))
                    stop_sending.set()
                    thread.join(10)
                    sim_world.remove("crossing")  # (nothing to remove after a goal run)
                    endpoint.close()
                    replanner.close()
                    link.observer = None
                    times, q = tap.measured()
                    row = {"run": k + 1, "outcome": res.outcome, "reason": res.reason,
                           "duration_s": res.duration_s, "splices": res.splices,
                           "refused": res.splices_refused, "updates": counts["sent"],
                           "updates_failed": counts["refused"], "misses": res.deadline_misses,
                           "ticks": res.ticks, "checks": replanner.checks,
                           "stopped": any(e.kind in ("abort", "cancel") for e in res.events),
                           "sim_contact": "CONTACT" in res.reason or "CONTACT" in tap.fault_codes.values(),
                           "verdicts": dict(collections.Counter(o.verdict for o in replanner.outcomes)),
                           "events": sorted([(e.t_ns, e.kind, e.detail) for e in res.events] +
                                            [(t_ns, "fault", f"{arm} {tap.fault_codes.get(arm, '')} (measured)")
                                             for arm, t_ns in tap.first_fault.items()])}
                    if len(q):
                        row["inter_arm_mm"] = 1e3 * float(inter_arm_distances(problem, q).min())
                        if sphere is not None:
                            centre, velocity, radius = sphere
                            start_ns = tap.started_ns or t_start
                            t_rel = (times - start_ns) * 1e-9
                            centres = centre[None] + velocity[None] * t_rel[:, None]
                            near = CellCollision(problem).sphere_distances(q, centres, radius)
                            row["sphere_mm"] = 1e3 * float(near.min())
                    if scenario == "goal":
                        arm_goal = np.array(next(iter(update["goals"].values())))
                        arm = names.index(next(iter(update["goals"])))
                        row["new_goal_error"] = float(np.max(np.abs(q[-1, arm] - arm_goal))) if len(q) else 1.0
                    rows[scenario].append(row)
                    _print_run(scenario, row, problem.clearance, args.verbose, tap.started_ns or t_start)
                    k += 1
                    if not res.succeeded:  # go on from wherever the arms stopped
                        time.sleep(0.3)
            _print_table(rows, forward.clearance)
    finally:
        worker.close()
    return EXIT_OK


def _print_run(scenario: str, r: dict, clearance: float, verbose: bool = False, start_ns: int = 0) -> None:
    extra = ""
    if "sphere_mm" in r:
        extra += f", sphere {r['sphere_mm']:.1f} mm"
    if "new_goal_error" in r:
        extra += f", new goal error {r['new_goal_error']:.4f} rad"
    print(f"run {r['run']} {scenario:<8}: {r['outcome']} ({r['reason']}), {r['duration_s']:.2f} s, "
          f"{r['updates']} updates ({r['updates_failed']} not answered or refused), {r['checks']} online checks, "
          f"{r['splices']} splices "
          f"({r['refused']} late), inter-arm {r.get('inter_arm_mm', float('nan')):.1f} mm{extra}, "
          f"{r['misses']}/{r['ticks']} misses; verdicts {r['verdicts']}", flush=True)
    close = min(r.get("sphere_mm", np.inf), r.get("inter_arm_mm", np.inf)) < clearance * 1e3
    if verbose and (r["stopped"] or close or r["outcome"] != "succeeded"):
        for t_ns, kind, detail in r["events"]:
            if not (kind == "resolve" and detail.startswith("kept: the running plan clears")):  # (the many no-ops)
                print(f"    {(t_ns - start_ns) * 1e-9:7.3f} s {kind}: {detail[:300]}")


def _print_table(rows: dict[str, list[dict]], clearance: float) -> None:
    print(f"\nclearance {clearance * 1e3:.0f} mm")
    print("| scenario | runs | reached the goals without a stop | stopped | splices (median, max) | "
          "min distance to the sphere mm | min inter-arm mm | runs closer than the clearance | "
          "PyBullet contacts | deadline misses |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for scenario, rs in rows.items():
        if not rs:
            continue
        ok = sum(r["outcome"] == "succeeded" and not r["stopped"] for r in rs)
        sph = [r["sphere_mm"] for r in rs if "sphere_mm" in r]
        inter = [r["inter_arm_mm"] for r in rs if "inter_arm_mm" in r]
        close = sum((r.get("sphere_mm", np.inf) < clearance * 1e3) or (r.get("inter_arm_mm", np.inf) < clearance * 1e3)
                    for r in rs)
        splices = [r["splices"] for r in rs]
        print(f"| {scenario} | {len(rs)} | {ok} ({100.0 * ok / len(rs):.0f} %) | "
              f"{sum(r['stopped'] for r in rs)} | {np.median(splices):.0f}, {max(splices)} | "
              f"{min(sph):.1f} | " if sph else
              f"| {scenario} | {len(rs)} | {ok} ({100.0 * ok / len(rs):.0f} %) | "
              f"{sum(r['stopped'] for r in rs)} | {np.median(splices):.0f}, {max(splices)} | - | ", end="")
        print(f"{min(inter):.1f} | {close} | {sum(r['sim_contact'] for r in rs)} | "
              f"{sum(r['misses'] for r in rs)}/{sum(r['ticks'] for r in rs)} |")
