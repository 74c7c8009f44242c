"""The Rerun view of a run, rebuilt from its MCAP (``run.mcap`` is the source of truth).

Entity layout (``/`` is the world, z up, metres):

- ``/world/floor``, ``/world/obstacles/<i>``: static scene (boxes, ellipsoids, cylinders).
- ``/<arm>/ur5e/...``: each arm's URDF (``configs/robots/ur5e.urdf``: UR's CAD meshes, plus the
  arm's tool, ``planner.urdf.arm_urdf``; the collision capsules hidden by the blueprint) loaded
  with ``rerun.urdf.UrdfTree`` under frame prefix ``<arm>/``; ``/<arm>/base_pose`` places
  ``<arm>/base_link`` in ``tf#/world``; ``/<arm>/joint_transforms/<joint>`` moves the joints
  (Transform3D between the named frames ``<arm>/<parent link>`` -> ``<arm>/<child link>``): the
  start pose on ``iteration``, the planned knots on ``plan_time``, the measured states on
  ``exec_time``.
- ``/plan/iterations/<arm>/flange_path`` and ``/plan/iterations/<arm>/skeleton`` on
  ``iteration``: every solver iterate's flange path and the arm's link chain at every knot (so
  the planned trajectory of each iteration is scrubbable), and one step after the last the
  plan's (the strategy shortens or replaces the game's last iterate; its costs and smallest
  distance go on the plots there too); ``/plan/final/<arm>/flange_path`` (static): the plan.
- ``/exec/<arm>/commanded_flange`` on ``exec_time``: where the command puts the flange (50 Hz).
- ``/plots/planner/{cost/<arm>,total_cost,step_size,convergence,min_distance,collision_scale}``
  on ``iteration``; ``/plots/joints/<arm>/{planned,commanded,measured}`` (6 series, UR joint
  order) on ``plan_time`` / ``exec_time``; ``/plots/tracking/<arm>`` (max |commanded - measured|
  per tick, rad) on ``exec_time``; ``/events`` (TextLog) on ``exec_time``.

Timelines: ``iteration`` (sequence), ``plan_time`` (duration, s since the plan's first knot),
``exec_time`` (duration, s since the execution began) and ``wall_time`` (timestamp, the MCAP log
time) on the iteration and execution data.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import ros2_msgs as M
from .reader import RunData, read_run
from .scene import UR_JOINTS, LinkFrames, Scene

ARM_COLORS = [(66, 133, 244), (234, 67, 53), (52, 168, 83), (251, 188, 5), (171, 71, 188),
              (0, 172, 193), (255, 112, 67), (158, 157, 36)]


def _default_urdf() -> Path:
    from planner.robot import DEFAULT_URDF

    return DEFAULT_URDF


def scene_from_run(data: RunData) -> Scene | None:
    problems = data.get(M.TOPIC_PROBLEM)
    if not problems:
        return None
    p = problems[-1][1]
    n = len(p.arm_names)
    obstacles = []
    for o in p.obstacles:
        d: dict[str, Any] = {"type": o.type, "center": list(o.center)}
        if o.type == "box":
            d["size"] = list(o.size)
        else:
            d["radius"] = float(o.radius)
        if o.type == "cylinder":
            d["length"] = float(o.length)
        obstacles.append(d)
    urdf = p.urdf_path if p.urdf_path and Path(p.urdf_path).exists() else str(_default_urdf())
    return Scene(tuple(p.arm_names), np.array(p.bases, float).reshape(n, 4), tuple(obstacles), urdf,
                 urdf_texts=_arm_urdfs(p.problem_toml, urdf, n))


def _arm_urdfs(problem_toml: str, urdf: str, n: int) -> tuple[str, ...]:
    """Each arm's URDF text (with its tool) from the recorded problem; () if it cannot be
    rebuilt (an older recording, a preset that is gone): the bare arm is drawn then."""
    import tomllib

    from planner.problem import ProblemError, parse_problem
    from planner.robot import load_arm_model
    from planner.urdf import arm_urdf

    try:
        problem = parse_problem(tomllib.loads(problem_toml), robot=load_arm_model(Path(urdf)))
    except (ProblemError, ValueError, OSError):
        return ()
    if problem.n_arms != n:
        return ()
    return tuple(arm_urdf(m) for m in problem.arm_models)


def _rz(yaw: float) -> list[list[float]]:
    c, s = math.cos(yaw), math.sin(yaw)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def blueprint(arm_names: Sequence[str], has_iterations: bool, has_execution: bool):
    import rerun.blueprint as rrb

    contents = ["+ /**", "- /plots/**", "- /events/**"]
    contents += [f"- /{arm}/ur5e/collision_geometries/**" for arm in arm_names]
    planner = rrb.Vertical(
        rrb.TimeSeriesView(name="per-player cost", origin="/plots/planner/cost"),
        rrb.TimeSeriesView(name="step size, convergence", contents=[
            "/plots/planner/step_size", "/plots/planner/convergence"]),
        rrb.TimeSeriesView(name="min distance (m)", origin="/plots/planner/min_distance"),
        name="planner")
    execution = rrb.Vertical(
        rrb.TimeSeriesView(name="tracking error (rad)", origin="/plots/tracking"),
        rrb.TextLogView(name="events", origin="/events"),
        name="execution")
    joints = rrb.Vertical(*[rrb.TimeSeriesView(name=f"{arm} joints (rad)", origin=f"/plots/joints/{arm}")
                            for arm in arm_names], name="joints")
    tabs = ([planner, execution, joints] if not has_execution or has_iterations
            else [execution, joints, planner])
    timeline = "iteration" if has_iterations else ("exec_time" if has_execution else "plan_time")
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(name="cell", origin="/", contents=contents),
                       rrb.Tabs(*tabs), column_shares=[3, 2]),
        rrb.TimePanel(timeline=timeline),
        collapse_panels=False)


class _Arms:
    """Per-arm URDF trees and their joint objects."""

    def __init__(self, rec, scene: Scene):
        from rerun.urdf import UrdfTree

        self.rec, self.scene = rec, scene
        self.trees = {}
        with tempfile.TemporaryDirectory() as tmp:
            for a, arm in enumerate(scene.arm_names):
                path = scene.urdf_path
                if scene.urdf_texts:  # the arm with its tool
                    path = str(Path(tmp) / f"{arm}.urdf")
                    Path(path).write_text(scene.urdf_texts[a])
                tree = UrdfTree.from_file_path(path, entity_path_prefix=arm, frame_prefix=f"{arm}/")
                tree.log_urdf_to_recording(rec)
                self._place(rec, arm, tree, scene.bases[a])
                self.trees[arm] = tree

    @staticmethod
    def _place(rec, arm: str, tree, base) -> None:
        """The arm's root link at its base pose in the world frame."""
        import rerun as rr

        root = f"{arm}/{tree.root_link().name}"
        x, y, z, yaw = (float(v) for v in base)
        rec.log(f"{arm}/base_pose", rr.Transform3D(translation=[x, y, z], mat3x3=_rz(yaw),
                                                   parent_frame="tf#/world", child_frame=root),
                static=True)

    def send(self, arm: str, timeline_columns: list, q: np.ndarray) -> None:
        """Joint transforms for q (rows, 6) at the given index columns."""
        import rerun as rr

        tree = self.trees[arm]
        for j, name in enumerate(UR_JOINTS):
            joint = tree.get_joint_by_name(name)
            if joint is None:
                continue
            cols = joint.compute_transform_columns(q[:, j].tolist(), clamp=False)
            rr.send_columns(f"{arm}/joint_transforms/{name}", indexes=timeline_columns,
                            columns=cols, recording=self.rec)


def _log_iterate_paths(rec, msg, arm_names: Sequence[str], frames: LinkFrames,
                       colors: dict[str, tuple[int, int, int]]) -> None:
    """A solver iterate's or a plan's (``msg``: q, knots, arms, dof) flange path and link chain
    per arm under ``/plan/iterations``, at the recording's current time."""
    import rerun as rr

    q = np.array(msg.q, float).reshape(msg.knots, msg.arms, msg.dof)
    pts = frames.poses(q)[..., :3, 3]  # (K, N, L, 3)
    for a, arm in enumerate(arm_names):
        col = colors[arm]
        rec.log(f"plan/iterations/{arm}/flange_path", rr.LineStrips3D([pts[:, a, -1]], radii=0.004, colors=[col]))
        rec.log(f"plan/iterations/{arm}/skeleton",
                rr.LineStrips3D(list(pts[:, a]), radii=0.002, colors=[(col[0], col[1], col[2], 90)]))


def _log_plan_as_last_iteration(rec, plan, step: int, frames: LinkFrames,
                                colors: dict[str, tuple[int, int, int]]) -> None:
    """The plan after the solver's last iterate on the ``iteration`` timeline (its paths,
    costs and smallest distance): the strategy shortens (or replaces) the game's last iterate,
    and scrubbing to the end should show what the arms will do."""
    import rerun as rr

    rec.set_time("iteration", sequence=step)
    _log_iterate_paths(rec, plan, plan.arm_names, frames, colors)
    if len(plan.costs) == len(plan.arm_names):
        for a, arm in enumerate(plan.arm_names):
            rec.log(f"plots/planner/cost/{arm}", rr.Scalars(float(plan.costs[a])))
        rec.log("plots/planner/total_cost", rr.Scalars(float(np.sum(plan.costs))))
    validation = json.loads(plan.validation_json) if plan.validation_json else {}
    if validation.get("min_distance") is not None:
        rec.log("plots/planner/min_distance", rr.Scalars(float(validation["min_distance"])))


def log_run(rec, data: RunData) -> dict[str, Any]:
    """Log everything of a decoded run to the RecordingStream ``rec``; returns what was logged."""
    import rerun as rr

    info: dict[str, Any] = {"iterations": 0, "planned_knots": 0, "commanded": 0, "measured": 0}
    scene = scene_from_run(data)
    iterations = data.get(M.TOPIC_ITERATION)
    plans = data.get(M.TOPIC_PLAN)
    plan = plans[-1][1] if plans else None
    arm_names: tuple[str, ...] = scene.arm_names if scene else (tuple(plan.arm_names) if plan else ())
    has_exec = any(t.endswith("/joint_states/commanded") for t in data.topics)
    if scene is None and plan is not None:
        info["note"] = "no problem/cell message: no 3D scene"
    colors = {arm: ARM_COLORS[a % len(ARM_COLORS)] for a, arm in enumerate(arm_names)}

    rec.send_blueprint(blueprint(arm_names, bool(iterations), has_exec))

    # ---- static scene
    arms = frames = None
    if scene is not None:
        rec.log("world/floor", rr.Boxes3D(centers=[[0.0, 0.0, -0.005]], half_sizes=[[1.5, 1.5, 0.005]],
                                          colors=[(200, 200, 200)], fill_mode="solid"), static=True)
        for i, o in enumerate(scene.obstacles):
            path, c = f"world/obstacles/{i}", [o["center"]]
            color = [(255, 160, 40)]
            if o["type"] == "box":
                rec.log(path, rr.Boxes3D(centers=c, half_sizes=[np.asarray(o["size"]) / 2], colors=color,
                                         fill_mode="solid"), static=True)
            elif o["type"] == "sphere":
                r = o["radius"]
                rec.log(path, rr.Ellipsoids3D(centers=c, half_sizes=[[r, r, r]], colors=color,
                                              fill_mode="solid"), static=True)
            else:
                rec.log(path, rr.Cylinders3D(lengths=[o["length"]], radii=[o["radius"]], centers=c,
                                             colors=color, fill_mode="solid"), static=True)
        arms = _Arms(rec, scene)
        frames = LinkFrames(scene)

    # ---- solver iterations (timeline: iteration)
    if iterations:
        seq = np.array([m.iteration for _, m in iterations], dtype=np.int64)
        wall = np.array([lt for lt, _ in iterations], dtype=np.int64)
        idx = [rr.TimeColumn("iteration", sequence=seq), rr.TimeColumn("wall_time", timestamp=wall * 1e-9)]
        names = list(iterations[0][1].arm_names)
        costs = np.array([list(m.costs) for _, m in iterations], dtype=float)
        for a, arm in enumerate(names):
            rec.log(f"plots/planner/cost/{arm}",
                    rr.SeriesLines(names=[arm], colors=[colors.get(arm, (90, 90, 90))]), static=True)
            rr.send_columns(f"plots/planner/cost/{arm}", indexes=idx,
                            columns=rr.Scalars.columns(scalars=costs[:, a]), recording=rec)
        for key in ("total_cost", "step_size", "convergence", "min_distance", "collision_scale"):
            vals = np.array([float(getattr(m, key)) for _, m in iterations])
            rec.log(f"plots/planner/{key}", rr.SeriesLines(names=[key]), static=True)
            rr.send_columns(f"plots/planner/{key}", indexes=idx, columns=rr.Scalars.columns(scalars=vals),
                            recording=rec)
        if frames is not None and tuple(names) == tuple(arm_names):
            for lt, m in iterations:
                rec.set_time("iteration", sequence=int(m.iteration))
                rec.set_time("wall_time", timestamp=lt * 1e-9)
                _log_iterate_paths(rec, m, arm_names, frames, colors)
            if plan is not None and tuple(plan.arm_names) == tuple(arm_names):
                _log_plan_as_last_iteration(rec, plan, int(seq[-1]) + 1, frames, colors)
            rec.reset_time()
            if arms is not None:  # the arms at the start on the iteration timeline
                q0 = np.array(iterations[0][1].q, float).reshape(
                    iterations[0][1].knots, iterations[0][1].arms, iterations[0][1].dof)[0]
                for a, arm in enumerate(arm_names):
                    arms.send(arm, [rr.TimeColumn("iteration", sequence=[int(seq[0])])], q0[a:a + 1])
        info["iterations"] = len(iterations)

    # ---- the plan (timeline: plan_time)
    if plan is not None:
        q = np.array(plan.q, float).reshape(plan.knots, plan.arms, plan.dof)
        times = np.arange(plan.knots) * plan.dt
        idx = [rr.TimeColumn("plan_time", duration=times)]
        for a, arm in enumerate(plan.arm_names):
            rec.log(f"plots/joints/{arm}/planned", rr.SeriesLines(names=[f"{j} planned" for j in UR_JOINTS]),
                    static=True)
            rr.send_columns(f"plots/joints/{arm}/planned", indexes=idx,
                            columns=rr.Scalars.columns(scalars=q[:, a].ravel()).partition([6] * plan.knots),
                            recording=rec)
            if arms is not None and arm in arms.trees:
                arms.send(arm, idx, q[:, a])
        if frames is not None and tuple(plan.arm_names) == tuple(arm_names):
            pts = frames.poses(q)[..., :3, 3]
            for a, arm in enumerate(arm_names):
                rec.log(f"plan/final/{arm}/flange_path",
                        rr.LineStrips3D([pts[:, a, -1]], radii=0.006, colors=[colors[arm]]), static=True)
        info["planned_knots"] = int(plan.knots)

    # ---- the plan in force while executing (timeline: exec_time): from each splice on, the
    # re-solved plan's flange paths (lighter) beside the plan the execution started with
    spliced = data.get(M.TOPIC_SPLICED)
    if frames is not None and plan is not None and spliced:
        for t, p in [(0.0, plan)] + [(M.stamp_to_s(m.header.stamp), m) for _, m in spliced]:
            if tuple(p.arm_names) != tuple(arm_names):
                continue
            pts = frames.poses(np.array(p.q, float).reshape(p.knots, p.arms, p.dof))[..., :3, 3]
            rec.set_time("exec_time", duration=t)
            for a, arm in enumerate(arm_names):
                light = tuple(min(255, c + 100) for c in colors[arm])
                rec.log(f"plan/in_force/{arm}/flange_path", rr.LineStrips3D([pts[:, a, -1]], radii=0.004,
                                                                            colors=[light]))
        rec.reset_time()
        info["spliced_plans"] = len(spliced)

    # ---- execution (timeline: exec_time)
    for arm in arm_names:
        for kind in ("commanded", "measured"):
            msgs = data.get(M.joint_state_topic(arm, kind))
            if not msgs:
                continue
            t = np.array([M.stamp_to_s(m.header.stamp) for _, m in msgs])
            wall = np.array([lt for lt, _ in msgs], dtype=np.int64)
            q = np.array([list(m.position) for _, m in msgs], dtype=float)
            idx = [rr.TimeColumn("exec_time", duration=t), rr.TimeColumn("wall_time", timestamp=wall * 1e-9)]
            rec.log(f"plots/joints/{arm}/{kind}", rr.SeriesLines(names=[f"{j} {kind}" for j in UR_JOINTS]),
                    static=True)
            rr.send_columns(f"plots/joints/{arm}/{kind}", indexes=idx,
                            columns=rr.Scalars.columns(scalars=q.ravel()).partition([6] * len(q)),
                            recording=rec)
            if kind == "measured" and arms is not None and arm in arms.trees:
                arms.send(arm, idx, q)
            info[kind] += len(msgs)
    tracking = data.get(M.TOPIC_TRACKING)
    if tracking:
        t = np.array([M.stamp_to_s(m.header.stamp) for _, m in tracking])
        wall = np.array([lt for lt, _ in tracking], dtype=np.int64)
        err = np.array([list(m.max_abs) for _, m in tracking], dtype=float)
        idx = [rr.TimeColumn("exec_time", duration=t), rr.TimeColumn("wall_time", timestamp=wall * 1e-9)]
        for a, arm in enumerate(tracking[0][1].arm_names):
            rec.log(f"plots/tracking/{arm}",
                    rr.SeriesLines(names=[arm], colors=[colors.get(arm, (90, 90, 90))]), static=True)
            rr.send_columns(f"plots/tracking/{arm}", indexes=idx,
                            columns=rr.Scalars.columns(scalars=err[:, a]), recording=rec)
        info["tracking"] = len(tracking)
    clock = data.get(M.TOPIC_CLOCK)
    if clock:  # the shared plan clock and every arm's speed scaling, on the execution timeline
        t = np.array([M.stamp_to_s(m.header.stamp) for _, m in clock])
        wall = np.array([lt for lt, _ in clock], dtype=np.int64)
        idx = [rr.TimeColumn("exec_time", duration=t), rr.TimeColumn("wall_time", timestamp=wall * 1e-9)]
        series = {"plots/clock/rate": ("plan clock rate", [m.rate for _, m in clock], (20, 20, 20)),
                  "plots/clock/target": ("slowest speed scaling", [m.target for _, m in clock],
                                         (200, 120, 0)),
                  "plots/plan_time": ("plan time (s)", [m.plan_time for _, m in clock], (20, 20, 20))}
        scaling = np.array([list(m.speed_scaling) for _, m in clock], dtype=float)
        for a, arm in enumerate(clock[0][1].arm_names):
            series[f"plots/speed_scaling/{arm}"] = (f"{arm} speed scaling", scaling[:, a],
                                                    colors.get(arm, (90, 90, 90)))
        for path, (name, values, color) in series.items():
            rec.log(path, rr.SeriesLines(names=[name], colors=[color]), static=True)
            rr.send_columns(path, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(values, float)),
                            recording=rec)
        info["clock"] = len(clock)
    tf_cmd = data.get(M.TOPIC_TF_COMMANDED)
    if tf_cmd:
        t = np.array([M.stamp_to_s(m.transforms[0].header.stamp) for _, m in tf_cmd])
        idx = [rr.TimeColumn("exec_time", duration=t)]
        for arm in arm_names:
            child = f"{M.TF_FRAME_PREFIX['commanded']}{arm}/flange"
            pos = []
            for _, m in tf_cmd:
                tr = next((x.transform.translation for x in m.transforms if x.child_frame_id == child), None)
                pos.append([tr.x, tr.y, tr.z] if tr is not None else [math.nan] * 3)
            rec.log(f"exec/{arm}/commanded_flange",
                    rr.Points3D.from_fields(colors=[colors[arm]], radii=0.012), static=True)
            rr.send_columns(f"exec/{arm}/commanded_flange", indexes=idx,
                            columns=rr.Points3D.columns(positions=np.array(pos)), recording=rec)
    for lt, e in data.get(M.TOPIC_EVENTS):
        rec.set_time("exec_time", duration=M.stamp_to_s(e.header.stamp))
        rec.set_time("wall_time", timestamp=lt * 1e-9)
        level = rr.TextLogLevel.INFO
        if e.kind in ("abort", "fault", "reject"):
            level = rr.TextLogLevel.ERROR
        elif e.kind in ("cancel", "pause", "safety") or (e.kind == "finish" and e.outcome != "succeeded"):
            level = rr.TextLogLevel.WARN
        text = f"{e.kind}: {e.detail}" + (f" [{e.arm}]" if e.arm else "")
        rec.log("events", rr.TextLog(text, level=level))
    rec.reset_time()
    info["events"] = len(data.get(M.TOPIC_EVENTS))
    info["complete_mcap"] = data.complete
    return info


def _recording(run_name: str):
    import rerun as rr

    rec = rr.RecordingStream("ilqarm", recording_id=run_name)
    rec.set_log_time_enabled(False)  # "when it happened" is the MCAP log time (wall_time)
    rec.set_log_tick_enabled(False)
    return rec


def build_rrd(mcap_path: Path | str, rrd_path: Path | str, data: RunData | None = None) -> dict[str, Any]:
    """Write ``rrd_path`` from the run's MCAP (atomically: a temporary file, then renamed)."""
    mcap_path, rrd_path = Path(mcap_path), Path(rrd_path)
    data = data if data is not None else read_run(mcap_path)
    rec = _recording(mcap_path.parent.name)
    tmp = rrd_path.with_name(rrd_path.name + ".tmp")
    rec.save(tmp)
    try:
        info = log_run(rec, data)
        rec.flush()
    finally:
        rec.disconnect()
    tmp.replace(rrd_path)
    info["bytes"] = rrd_path.stat().st_size
    return info


def have_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def spawn_viewer(mcap_path: Path | str, data: RunData | None = None) -> dict[str, Any]:
    """Open a Rerun viewer (``spawn``) and stream the run's recording to it."""
    mcap_path = Path(mcap_path)
    data = data if data is not None else read_run(mcap_path)
    rec = _recording(mcap_path.parent.name)
    rec.spawn()
    info = log_run(rec, data)
    rec.flush()
    return info


def make_rrd(mcap_path: Path, rrd_path: Path) -> dict[str, Any]:
    """Build the .rrd from the MCAP; returns {"ok", "path", "seconds", "error"?} (never raises)."""
    t0 = time.perf_counter()
    try:
        info = build_rrd(mcap_path, rrd_path)
        return {"ok": True, "path": rrd_path.name, "seconds": round(time.perf_counter() - t0, 3), **info}
    except Exception as exc:  # noqa: BLE001 - the MCAP is the source of truth; report, go on
        return {"ok": False, "path": rrd_path.name, "error": f"{type(exc).__name__}: {exc}"}
