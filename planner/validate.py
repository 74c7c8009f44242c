"""Independent validation of a finished trajectory: pinocchio + coal, continuous in time.

This does not reuse the optimizer's distance code. It builds one pinocchio model of the whole
cell with a coal capsule per link capsule (plus the floor and the obstacles), and checks:

* collisions over the *continuous* motion between knots (constant acceleration per step):
  coal distances at every knot for every pair; a pair is proven clear over a step when
  (d(t) + d(t+1) - delta) / 2 >= clearance, where delta bounds how far the two capsules can
  move during the step (joint path lengths times configuration-independent lever arms, by the
  triangle inequality along the chain). Pairs not proven clear are sampled at
  max(min_substeps, delta / resolution) sub-steps, which with resolution = 2 * clearance
  proves them clear too, or finds the contact;
* position limits over the continuous motion, velocity limits at knots (velocity is linear
  between knots), acceleration limits;
* the goal (every joint within ``goal_tolerance``) and rest at the end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import coal
import numpy as np
import pinocchio as pin

from .problem import Problem
from .robot import DOF, base_transform


@dataclass
class ValidationReport:
    valid: bool
    collision_free: bool
    within_limits: bool
    at_goal: bool
    at_rest: bool
    min_distance: float  # m, over all pairs and the whole motion that was examined
    max_goal_error: float  # rad
    max_final_speed: float  # rad/s
    issues: list[str] = field(default_factory=list)
    pairs_checked: int = 0
    substep_queries: int = 0

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in (
            "valid", "collision_free", "within_limits", "at_goal", "at_rest", "min_distance",
            "max_goal_error", "max_final_speed", "issues", "pairs_checked", "substep_queries")}


class CellValidator:
    """Pinocchio/coal model of a problem's cell, used to validate finished plans."""

    def __init__(self, problem: Problem, clearance: float = 0.005, min_substeps: int = 10,
                 goal_tolerance: float = 0.05, rest_tolerance: float = 0.01):
        self.problem = problem
        self.clearance, self.min_substeps = clearance, min_substeps
        self.resolution = 2.0 * clearance
        self.goal_tolerance, self.rest_tolerance = goal_tolerance, rest_tolerance
        arm = problem.robot
        self.arm = arm
        self.n = problem.n_arms
        model = pin.Model()
        gmodel = pin.GeometryModel()
        self.capsule_owner: list[tuple[int, int]] = []  # geometry id -> (arm, capsule index)
        geom_ids: dict[tuple[int, int], int] = {}
        for a, spec in enumerate(problem.arms):
            parent = 0
            base = pin.SE3(base_transform(spec.base))
            joint_ids = [0]
            for k in range(DOF):
                placement = pin.SE3(arm.joint_placements[k])
                if k == 0:
                    placement = base * placement
                parent = model.addJoint(parent, pin.JointModelRZ(), placement,
                                        f"{spec.name}/{arm.joint_names[k]}")
                model.appendBodyToJoint(parent, pin.Inertia.Zero(), pin.SE3.Identity())
                joint_ids.append(parent)
            for c, cap in enumerate(arm.capsules):
                joint = joint_ids[cap.joint]
                placement = pin.SE3(cap.local_frame)
                if cap.joint == 0:
                    placement = base * placement
                obj = pin.GeometryObject(f"{spec.name}/{cap.name}", joint, placement,
                                         coal.Capsule(float(cap.radius), cap.length))
                geom_ids[(a, c)] = gmodel.addGeometryObject(obj)
                self.capsule_owner.append((a, c))
        env_ids = []
        floor = pin.GeometryObject("floor", 0, pin.SE3.Identity(),
                                   coal.Halfspace(np.array([0.0, 0.0, 1.0]), 0.0))
        env_ids.append(gmodel.addGeometryObject(floor))
        for o, obs in enumerate(problem.obstacles):
            if obs.type == "box":
                shape = coal.Box(*(float(v) for v in obs.size))
            elif obs.type == "sphere":
                shape = coal.Sphere(float(obs.radius))
            else:
                shape = coal.Cylinder(float(obs.radius), float(obs.length))
            obj = pin.GeometryObject(f"obstacle_{o}_{obs.type}", 0,
                                     pin.SE3(np.eye(3), obs.center.astype(float)), shape)
            env_ids.append(gmodel.addGeometryObject(obj))
        pairs: list[tuple[int, int]] = []
        moving = arm.moving_capsules
        for a in range(self.n):
            for i, j in arm.self_pairs:
                pairs.append((geom_ids[(a, i)], geom_ids[(a, j)]))
            for c in moving:
                for e in env_ids:
                    pairs.append((geom_ids[(a, c)], e))
                for b in range(self.n):
                    if b != a:
                        for s in arm.base_capsules:
                            pairs.append((geom_ids[(a, c)], geom_ids[(b, s)]))
            for b in range(a + 1, self.n):
                for c in moving:
                    for c2 in moving:
                        pairs.append((geom_ids[(a, c)], geom_ids[(b, c2)]))
        for g1, g2 in pairs:
            gmodel.addCollisionPair(pin.CollisionPair(g1, g2))
        self.model, self.gmodel = model, gmodel
        self.data, self.gdata = model.createData(), gmodel.createData()
        self.pair_names = [f"{gmodel.geometryObjects[p.first].name} vs "
                           f"{gmodel.geometryObjects[p.second].name}" for p in gmodel.collisionPairs]
        # Per pair: which arm/capsule each side is (or -1 for environment) for motion bounds.
        n_geom = len(gmodel.geometryObjects)
        owner = np.full((n_geom, 2), -1)
        for gid, (a, c) in enumerate(self.capsule_owner):
            owner[gid] = (a, c)
        self.pair_sides = np.array([[owner[p.first], owner[p.second]]
                                    for p in gmodel.collisionPairs])  # (P, 2, 2)
        self.lever = self._lever_arms()  # (C, 6): max lever of joint j for capsule c

    def _lever_arms(self) -> np.ndarray:
        """Configuration-independent bound on the distance from joint j's axis to capsule c."""
        arm = self.arm
        # Distance between consecutive joint origins is fixed by the link geometry.
        steps = [np.linalg.norm(arm.joint_placements[k][:3, 3]) for k in range(DOF)]
        lever = np.zeros((len(arm.capsules), DOF))
        for c, cap in enumerate(arm.capsules):
            if cap.joint == 0:
                continue
            reach = max(np.linalg.norm(cap.p0), np.linalg.norm(cap.p1))  # from joint origin
            for j in range(cap.joint - 1, -1, -1):  # joint j+1 (0-based j)
                lever[c, j] = reach
                reach += steps[j]
        return lever

    def _distances(self, q: np.ndarray) -> np.ndarray:
        pin.computeDistances(self.model, self.data, self.gmodel, self.gdata, q)
        return np.array([r.min_distance for r in self.gdata.distanceResults])

    def validate(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> ValidationReport:
        """q, qd: (T+1, N, 6) knots; qdd: (T, N, 6) constant accelerations between them."""
        problem, lim = self.problem, self.arm.limits
        dt = problem.dt
        issues: list[str] = []
        names = [a.name for a in problem.arms]
        T = qdd.shape[0]

        # Limits (position over the continuous motion: knots and each parabola's vertex).
        tol = 1e-9
        q_ext = [q]
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(np.abs(qdd) > 1e-12, -qd[:-1] / qdd, -1.0)
        inside = (tau > 0) & (tau < dt)
        vertex = q[:-1] + qd[:-1] * tau + 0.5 * qdd * tau * tau
        q_ext.append(np.where(inside, vertex, q[:-1]))
        within = True
        for arr in q_ext:
            bad = np.argwhere((arr < lim.position_lower - tol) | (arr > lim.position_upper + tol))
            if len(bad):
                t, a, j = bad[0]
                issues.append(f"{names[a]} {self.arm.joint_names[j]} leaves its position limits "
                              f"near t = {t * dt:.2f} s")
                within = False
                break
        bad = np.argwhere(np.abs(qd) > lim.velocity + tol)
        if len(bad):
            t, a, j = bad[0]
            issues.append(f"{names[a]} {self.arm.joint_names[j]} velocity {qd[t, a, j]:.3f} rad/s "
                          f"exceeds {lim.velocity[j]:.3f} at t = {t * dt:.2f} s")
            within = False
        bad = np.argwhere(np.abs(qdd) > lim.acceleration + tol)
        if len(bad):
            t, a, j = bad[0]
            issues.append(f"{names[a]} {self.arm.joint_names[j]} acceleration {qdd[t, a, j]:.3f} "
                          f"rad/s^2 exceeds {lim.acceleration[j]:.3f} at t = {t * dt:.2f} s")
            within = False

        goal = np.array([a.goal for a in problem.arms])
        goal_err = float(np.max(np.abs(q[-1] - goal)))
        at_goal = goal_err <= self.goal_tolerance
        if not at_goal:
            issues.append(f"final configuration {goal_err:.3f} rad from the goal "
                          f"(tolerance {self.goal_tolerance})")
        final_speed = float(np.max(np.abs(qd[-1])))
        at_rest = final_speed <= self.rest_tolerance
        if not at_rest:
            issues.append(f"not at rest at the end ({final_speed:.3f} rad/s)")

        # Collisions.
        flat = q.reshape(T + 1, -1)
        knot_d = np.array([self._distances(x) for x in flat])  # (T+1, P)
        min_d = float(knot_d.min())
        collision_free = True
        first_hit: tuple[float, int] | None = None
        if min_d < self.clearance:
            k, p = np.unravel_index(int(knot_d.argmin()), knot_d.shape)
            first_hit = (k * dt, p)
            collision_free = False
        # Motion bound per interval, arm and capsule.
        speed = np.maximum(np.abs(qd[:-1]), np.abs(qd[1:]))  # (T, N, 6)
        path = speed * dt
        move = np.einsum("tnj,cj->tnc", path, self.lever)  # (T, N, C)
        sides = self.pair_sides
        delta = np.zeros((T, len(sides)))
        for s in range(2):
            arm_idx, cap_idx = sides[:, s, 0], sides[:, s, 1]
            ok = arm_idx >= 0
            delta[:, ok] += move[:, arm_idx[ok], cap_idx[ok]]
        bound = 0.5 * (knot_d[:-1] + knot_d[1:] - delta)
        todo = np.argwhere(bound < self.clearance)
        queries = 0
        if collision_free and len(todo):
            by_interval: dict[int, list[int]] = {}
            for t, p in todo:
                by_interval.setdefault(int(t), []).append(int(p))
            for t in sorted(by_interval):
                pairs = by_interval[t]
                n_sub = max(self.min_substeps, int(np.ceil(delta[t, pairs].max() / self.resolution)))
                for s in range(1, n_sub):
                    tau_s = dt * s / n_sub
                    qs = (q[t] + qd[t] * tau_s + 0.5 * qdd[t] * tau_s * tau_s).reshape(-1)
                    pin.updateGeometryPlacements(self.model, self.data, self.gmodel, self.gdata, qs)
                    for p in pairs:
                        d = pin.computeDistance(self.gmodel, self.gdata, p).min_distance
                        queries += 1
                        min_d = min(min_d, d)
                        if d < self.clearance and collision_free:
                            collision_free = False
                            first_hit = (t * dt + tau_s, p)
                if not collision_free:
                    break
        if first_hit is not None:
            issues.append(f"collision {self.pair_names[first_hit[1]]} at t = {first_hit[0]:.3f} s "
                          f"(distance {min_d:.4f} m, clearance {self.clearance} m)")
        return ValidationReport(
            valid=collision_free and within and at_goal and at_rest,
            collision_free=collision_free, within_limits=within, at_goal=at_goal,
            at_rest=at_rest, min_distance=min_d, max_goal_error=goal_err,
            max_final_speed=final_speed, issues=issues, pairs_checked=len(sides),
            substep_queries=queries)
