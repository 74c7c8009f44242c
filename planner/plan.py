"""The planner's output: synchronized per-knot states of every arm, and its JSON form."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


def path_length(q: np.ndarray) -> float:
    """Cumulative joint-space path length of knots q (T+1, N, 6) over all arms (rad)."""
    return float(np.sum(np.linalg.norm(np.diff(q, axis=0), axis=-1)))


@dataclass
class Plan:
    """A plan: knots at t = k dt, k = 0..T, for every arm, plus how it was obtained.

    q, qd: (T+1, N, 6) joint positions (rad) and velocities (rad/s) in UR order;
    qdd: (T, N, 6) the constant joint accelerations between knots (the game's controls).
    """

    problem: str
    dt: float
    arm_names: tuple[str, ...]
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    success: bool
    iterations: int
    planning_time_s: float
    route: str = "ilq"
    converged: bool = False
    message: str = ""
    costs: list[float] = field(default_factory=list)
    validation: dict[str, Any] = field(default_factory=dict)
    goal: np.ndarray | None = None  # (N, 6) the problem's goals (the last knot is within tolerance)

    @property
    def steps(self) -> int:
        return self.qdd.shape[0]

    @property
    def duration(self) -> float:
        return self.steps * self.dt

    def path_length(self) -> float:
        """Cumulative joint-space path length over all arms (rad), the paper's PL."""
        return path_length(self.q)

    def straight_line_length(self) -> float:
        """Joint-space distance from start to end, summed over arms (rad)."""
        return float(np.sum(np.linalg.norm(self.q[-1] - self.q[0], axis=-1)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "problem": self.problem,
            "dt": self.dt,
            "success": bool(self.success),
            "iterations": int(self.iterations),
            "planning_time_s": float(self.planning_time_s),
            "arms": [dict({"name": name, "q": self.q[:, a].tolist(), "qd": self.qd[:, a].tolist(),
                           "qdd": self.qdd[:, a].tolist()},
                          **({"goal": self.goal[a].tolist()} if self.goal is not None else {}))
                     for a, name in enumerate(self.arm_names)],
            "route": self.route,
            "converged": bool(self.converged),
            "message": self.message,
            "costs": [float(c) for c in self.costs],
            "path_length": self.path_length(),
            "validation": self.validation,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(self.to_json())
        tmp.replace(path)  # never leave a half-written plan behind

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Plan:
        """Read a plan written by ``to_dict`` (validating shapes; raises ValueError)."""
        try:
            arms = data["arms"]
            dt = float(data["dt"])
            names = tuple(str(a["name"]) for a in arms)
            q = np.stack([np.asarray(a["q"], dtype=float) for a in arms], axis=1)
            qd = np.stack([np.asarray(a["qd"], dtype=float) for a in arms], axis=1)
            goal = (np.array([np.asarray(a["goal"], dtype=float) for a in arms])
                    if all("goal" in a for a in arms) else None)
            if all("qdd" in a for a in arms):
                qdd = np.stack([np.asarray(a["qdd"], dtype=float) for a in arms], axis=1)
            else:  # plans from other tools: accelerations implied by the velocity knots
                qdd = np.diff(qd, axis=0) / dt
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a plan: {exc}") from exc
        if q.ndim != 3 or q.shape[-1] != 6 or q.shape != qd.shape or qdd.shape[0] != q.shape[0] - 1:
            raise ValueError(f"plan arrays have inconsistent shapes {q.shape}, {qd.shape}, {qdd.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))):
            raise ValueError("plan contains NaN or infinite values")
        if not dt > 0:
            raise ValueError("plan dt must be positive")
        if goal is not None and (goal.shape != q.shape[1:] or not np.all(np.isfinite(goal))):
            raise ValueError(f"plan goal has shape {goal.shape}, expected {q.shape[1:]}")
        return cls(problem=str(data.get("problem", "")), dt=dt, arm_names=names, q=q, qd=qd,
                   qdd=qdd, success=bool(data.get("success", False)),
                   iterations=int(data.get("iterations", 0)),
                   planning_time_s=float(data.get("planning_time_s", 0.0)),
                   route=str(data.get("route", "ilq")), converged=bool(data.get("converged", False)),
                   message=str(data.get("message", "")), costs=list(data.get("costs", [])),
                   validation=dict(data.get("validation", {})), goal=goal)

    @classmethod
    def load(cls, path: str | Path) -> Plan:
        return cls.from_dict(json.loads(Path(path).read_text()))
