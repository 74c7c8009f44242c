"""Planning problems: the TOML/JSON schema, parsed and validated once into frozen values.

Schema (see README): top level ``name`` (optional), ``dt`` (s, default 0.1), ``horizon``
(s, default 5.0), ``clearance`` (m, default 0.01: how close the capsules may come),
``[[arms]]`` with ``name``, ``base`` [x, y, z, yaw], ``start`` and ``goal`` (6 joint angles,
UR order), an optional ``tool`` (planner/tool.py) and an optional ``start_velocity`` (rad/s,
default at rest: what a re-solve from a moving plan writes), and ``[[obstacles]]`` of type box
(center, size), sphere (center, radius) or cylinder (center, radius, length; axis along world
z). The floor z = 0 is always an obstacle. Every error names the offending field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from .fields import ProblemError
from .fields import check_keys as _check_keys
from .fields import number as _number
from .fields import vector as _vector
from .robot import DOF, ArmModel, load_arm_model
from .tool import Tool, parse_tool, tool_to_dict

DEFAULT_DT = 0.1
DEFAULT_HORIZON = 5.0
DEFAULT_CLEARANCE = 0.01  # m (planner.robot.DEFAULT_CLEARANCE)
MAX_CLEARANCE = 0.2  # m
MAX_STEPS = 2000
MAX_ARMS = 8
MAX_OBSTACLES = 256
MAX_OBSTACLE_SPEED = 5.0  # m/s, each component of an obstacle's velocity
MAX_BYTES = 1 << 20  # a problem file is a few hundred bytes; refuse anything absurd


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle in world coordinates (m)."""

    type: str  # "box" | "sphere" | "cylinder"
    center: np.ndarray
    size: np.ndarray | None = None  # box full extents
    radius: float | None = None  # sphere, cylinder
    length: float | None = None  # cylinder, along world z
    id: str = ""  # optional name, unique in a problem: what a world update moves or removes
    # m/s, optional: how it moves (a world update's prediction): the game places a moving
    # sphere where it is at each configuration's time (``CellCollision``); boxes and cylinders
    # are where they are, or swept (``planner.updates.swept``)
    velocity: np.ndarray | None = None

    @property
    def moves(self) -> bool:
        """Has a non-zero velocity."""
        return self.velocity is not None and bool(np.any(self.velocity))

    def bounding_radius(self) -> float:
        if self.type == "box":
            return float(np.linalg.norm(self.size) / 2)
        if self.type == "sphere":
            return float(self.radius)
        return float(math.hypot(self.radius, self.length / 2))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": self.type, "center": self.center.tolist()}
        if self.id:
            out["id"] = self.id
        if self.velocity is not None:
            out["velocity"] = self.velocity.tolist()
        if self.type == "box":
            out["size"] = self.size.tolist()
        else:
            out["radius"] = self.radius
        if self.type == "cylinder":
            out["length"] = self.length
        return out


@dataclass(frozen=True)
class ArmSpec:
    """One arm of the cell: its name, UR base pose [x, y, z, yaw], start and goal (rad), the
    tool on its flange (None: a bare flange) and the joint velocities at the start (rad/s; None:
    at rest, as in every problem file; a re-solve from a moving plan starts with velocity)."""

    name: str
    base: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    tool: Tool | None = None
    start_velocity: np.ndarray | None = None

    @property
    def start_qd(self) -> np.ndarray:
        """The start velocities, zeros when at rest."""
        return np.zeros(DOF) if self.start_velocity is None else self.start_velocity


@dataclass(frozen=True)
class Problem:
    name: str
    dt: float
    horizon: float
    arms: tuple[ArmSpec, ...]
    obstacles: tuple[Obstacle, ...] = ()
    robot: ArmModel = field(default_factory=load_arm_model, compare=False, repr=False)
    clearance: float = DEFAULT_CLEARANCE  # m: how close any two capsules may come
    warnings: tuple[str, ...] = field(default=(), compare=False)  # from loading (start/goal close)

    @cached_property
    def arm_models(self) -> tuple[ArmModel, ...]:
        """Each arm's model: the robot with that arm's tool, checking the pairs this problem's
        clearance needs."""
        bare = (self.robot.bare or self.robot).for_clearance(self.clearance)
        return tuple(bare.with_tool(a.tool) for a in self.arms)

    @property
    def steps(self) -> int:
        """Number of control intervals T; the plan has T + 1 knots."""
        return int(round(self.horizon / self.dt))

    @property
    def n_arms(self) -> int:
        return len(self.arms)

    def to_dict(self) -> dict[str, Any]:
        arms = []
        for a in self.arms:
            arm = {"name": a.name, "base": a.base.tolist(), "start": a.start.tolist(),
                   "goal": a.goal.tolist()}
            if a.tool is not None:
                arm["tool"] = tool_to_dict(a.tool)
            if a.start_velocity is not None:
                arm["start_velocity"] = a.start_velocity.tolist()
            arms.append(arm)
        return {"name": self.name, "dt": self.dt, "horizon": self.horizon,
                "clearance": self.clearance, "arms": arms,
                "obstacles": [o.to_dict() for o in self.obstacles]}

    def to_toml(self) -> str:
        """The problem in the file format (round-trips through ``parse_problem``)."""
        def arr(v) -> str:
            return "[" + ", ".join(repr(float(x)) for x in v) + "]"
        lines = [f"name = {_toml_str(self.name)}", f"dt = {self.dt!r}", f"horizon = {self.horizon!r}",
                 f"clearance = {self.clearance!r}"]
        for a in self.arms:
            lines += ["", "[[arms]]", f"name = {_toml_str(a.name)}", f"base = {arr(a.base)}",
                      f"start = {arr(a.start)}", f"goal = {arr(a.goal)}"]
            if a.tool is not None:
                lines.append(f"tool = {_toml_inline(tool_to_dict(a.tool))}")
            if a.start_velocity is not None:
                lines.append(f"start_velocity = {arr(a.start_velocity)}")
        for o in self.obstacles:
            lines += ["", "[[obstacles]]", f'type = "{o.type}"', f"center = {arr(o.center)}"]
            if o.id:
                lines.append(f"id = {_toml_str(o.id)}")
            if o.velocity is not None:
                lines.append(f"velocity = {arr(o.velocity)}")
            if o.type == "box":
                lines.append(f"size = {arr(o.size)}")
            else:
                lines.append(f"radius = {float(o.radius)!r}")
            if o.type == "cylinder":
                lines.append(f"length = {float(o.length)!r}")
        return "\n".join(lines) + "\n"


def _toml_inline(value: Any) -> str:
    """A value as an inline TOML expression (tables, lists, strings, numbers)."""
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_inline(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_inline(v) for v in value) + "]"
    if isinstance(value, str):
        return _toml_str(value)
    return repr(float(value)) if isinstance(value, float) else repr(value)


def _toml_str(s: str) -> str:
    # JSON string escapes (\\, \", \n, \uXXXX for control characters) are valid TOML.
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")  # TOML forbids raw DEL


def _parse_obstacle(raw: Any, where: str) -> Obstacle:
    if not isinstance(raw, dict):
        raise ProblemError(where, "must be a table")
    kind = raw.get("type")
    shapes = {"box": ({"size"}, set()), "sphere": ({"radius"}, set()),
              "cylinder": ({"radius", "length"}, set())}
    if kind not in shapes:
        raise ProblemError(f"{where}.type", f"must be one of box, sphere, cylinder (got {kind!r})")
    required = {"type", "center"} | shapes[kind][0]
    _check_keys(raw, required | {"id", "velocity"}, required, where)
    ident = raw.get("id", "")
    if not isinstance(ident, str) or (ident and (not ident.strip() or len(ident) > 64)):
        raise ProblemError(f"{where}.id", "must be a non-empty string of at most 64 characters")
    center = _vector(raw["center"], 3, f"{where}.center")
    velocity = (_vector(raw["velocity"], 3, f"{where}.velocity", bound=MAX_OBSTACLE_SPEED)
                if "velocity" in raw else None)
    if kind == "box":
        size = _vector(raw["size"], 3, f"{where}.size")
        if np.any(size <= 0):
            raise ProblemError(f"{where}.size", "extents must be positive")
        return Obstacle("box", center, size=size, id=ident, velocity=velocity)
    radius = _number(raw["radius"], f"{where}.radius", positive=True)
    if kind == "sphere":
        return Obstacle("sphere", center, radius=radius, id=ident, velocity=velocity)
    length = _number(raw["length"], f"{where}.length", positive=True)
    return Obstacle("cylinder", center, radius=radius, length=length, id=ident, velocity=velocity)


def parse_obstacle(raw: Any, where: str) -> Obstacle:
    """One obstacle table (the problem file's ``[[obstacles]]`` entry) -> Obstacle."""
    return _parse_obstacle(raw, where)


def check_obstacle_ids(obstacles: tuple[Obstacle, ...], where: str = "obstacles") -> None:
    """Obstacle ids are unique (unnamed ones excepted)."""
    seen: set[str] = set()
    for i, o in enumerate(obstacles):
        if o.id and o.id in seen:
            raise ProblemError(f"{where}[{i}].id", f"duplicate obstacle id {o.id!r}")
        seen.add(o.id)


def parse_problem(data: dict[str, Any], default_name: str = "problem",
                  robot: ArmModel | None = None) -> Problem:
    """Validate a decoded problem (from TOML or JSON) into a ``Problem``.

    Checks structure, types, finiteness, lengths, limits and names; collisions of the start
    and goal states are checked by ``planner.states.check_states`` (``load_problem``
    does both).
    """
    robot = robot or load_arm_model()
    _check_keys(data, {"name", "dt", "horizon", "clearance", "arms", "obstacles"}, {"arms"}, "")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name.strip():
        raise ProblemError("name", "must be a non-empty string")
    dt = _number(data.get("dt", DEFAULT_DT), "dt", positive=True)
    horizon = _number(data.get("horizon", DEFAULT_HORIZON), "horizon", positive=True)
    clearance = _number(data.get("clearance", DEFAULT_CLEARANCE), "clearance")
    if not 0.0 <= clearance <= MAX_CLEARANCE:
        raise ProblemError("clearance", f"must be between 0 and {MAX_CLEARANCE} m, got {clearance}")
    steps = horizon / dt
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps) or round(steps) < 1:
        raise ProblemError("horizon", f"must be a whole number of dt steps (horizon/dt = {steps:g})")
    if round(steps) > MAX_STEPS:
        raise ProblemError("horizon", f"at most {MAX_STEPS} steps of dt (got {round(steps)})")
    raw_arms = data["arms"]
    if not isinstance(raw_arms, list) or not raw_arms:
        raise ProblemError("arms", "must be a non-empty list of [[arms]] tables")
    if len(raw_arms) > MAX_ARMS:
        raise ProblemError("arms", f"at most {MAX_ARMS} arms (got {len(raw_arms)})")
    limits = robot.limits
    arms = []
    seen: set[str] = set()
    for i, raw in enumerate(raw_arms):
        where = f"arms[{i}]"
        keys = {"name", "base", "start", "goal"}
        _check_keys(raw, keys | {"tool", "start_velocity"}, keys, where)
        arm_name = raw["name"]
        if not isinstance(arm_name, str) or not arm_name.strip() or "/" in arm_name:
            raise ProblemError(f"{where}.name", "must be a non-empty string without '/'")
        if arm_name in seen:
            raise ProblemError(f"{where}.name", f"duplicate arm name {arm_name!r}")
        seen.add(arm_name)
        base = _vector(raw["base"], 4, f"{where}.base")
        states = {}
        for key in ("start", "goal"):
            q = _vector(raw[key], DOF, f"{where}.{key}")
            for j in range(DOF):
                if not limits.position_lower[j] <= q[j] <= limits.position_upper[j]:
                    raise ProblemError(
                        f"{where}.{key}[{j}]",
                        f"{robot.joint_names[j]} = {q[j]:.4f} rad is outside the limits "
                        f"[{limits.position_lower[j]:.4f}, {limits.position_upper[j]:.4f}]")
            states[key] = q
        tool = parse_tool(raw["tool"], f"{where}.tool") if "tool" in raw else None
        start_velocity = None
        if "start_velocity" in raw:
            start_velocity = _vector(raw["start_velocity"], DOF, f"{where}.start_velocity")
            for j in np.flatnonzero(np.abs(start_velocity) > limits.velocity):
                raise ProblemError(f"{where}.start_velocity[{j}]",
                                   f"{robot.joint_names[j]} at {start_velocity[j]:.4f} rad/s is beyond "
                                   f"the velocity limit {limits.velocity[j]:.4f}")
        arms.append(ArmSpec(arm_name, base, states["start"], states["goal"], tool, start_velocity))
    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise ProblemError("obstacles", "must be a list of [[obstacles]] tables")
    if len(raw_obstacles) > MAX_OBSTACLES:
        raise ProblemError("obstacles", f"at most {MAX_OBSTACLES} obstacles")
    obstacles = tuple(_parse_obstacle(o, f"obstacles[{i}]") for i, o in enumerate(raw_obstacles))
    check_obstacle_ids(obstacles)
    return Problem(name=name, dt=dt, horizon=horizon, arms=tuple(arms), obstacles=obstacles,
                   robot=robot, clearance=clearance)


def read_problem_file(path: str | Path) -> dict[str, Any]:
    """Decode a problem file (.toml or .json) without validating it."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ProblemError(str(path), f"cannot read: {exc.strerror}") from exc
    if len(raw) > MAX_BYTES:
        raise ProblemError(str(path), f"file larger than {MAX_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProblemError(str(path), "not UTF-8 text") from exc
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text)
    except ValueError as exc:  # tomllib.TOMLDecodeError and json.JSONDecodeError
        raise ProblemError(str(path), f"syntax error: {exc}") from exc
    if not isinstance(data, dict):
        raise ProblemError(str(path), "top level must be a table")
    return data


def with_clearance(problem: Problem, clearance: float | None) -> Problem:
    """The problem with another clearance (None: unchanged); ProblemError if out of range."""
    if clearance is None:
        return problem
    clearance = _number(clearance, "clearance")
    if not 0.0 <= clearance <= MAX_CLEARANCE:
        raise ProblemError("clearance", f"must be between 0 and {MAX_CLEARANCE} m, got {clearance}")
    return dataclasses.replace(problem, clearance=clearance)


def load_problem(path: str | Path, robot: ArmModel | None = None,
                 clearance: float | None = None) -> Problem:
    """Read, parse and fully validate a problem file: structure, values, and the start and
    goal states (refused if anything touches; closer than the clearance: a warning, kept in
    ``Problem.warnings``). ``clearance`` overrides the file's."""
    from .states import check_states

    path = Path(path)
    problem = parse_problem(read_problem_file(path), default_name=path.stem, robot=robot)
    return check_states(with_clearance(problem, clearance))
