"""Collision models kept between the re-solves of one execution (issue 16).

A ``CellCollision`` takes about as long to build as a goal change takes to re-solve (its pair
tables, broad-phase groups and obstacle shapes: 0.5-0.8 ms for two to four arms), and every
re-solve of one execution asks for the model of nearly the same cell. ``CellModels`` keeps the
last few, found by what they are built from (``geometry_key``): the arms' models (tools
included) and bases, the clearance, the obstacles. A world whose moving spheres only moved
(the 10-30 Hz updates of an obstacle crossing the cell) gets the kept model with its spheres
moved (``CellCollision.with_moving_spheres``), not a new one; anything else that differs is a
new model.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING

from .collision import CellCollision

if TYPE_CHECKING:
    from .problem import Obstacle, Problem
    from .robot import ArmModel


def _moving_sphere(o: Obstacle) -> bool:
    return o.type == "sphere" and o.moves


def _model_key(m: ArmModel) -> tuple:
    return (m.name, m.clearance, m.self_pairs.tobytes(),
            tuple((c.name, c.joint, c.p0.tobytes(), c.p1.tobytes(), c.radius) for c in m.capsules))


def _obstacle_key(o: Obstacle) -> tuple:
    size = None if o.size is None else o.size.tobytes()
    velocity = None if o.velocity is None else o.velocity.tobytes()
    return (o.type, o.id, o.center.tobytes(), size, o.radius, o.length, velocity)


def geometry_key(problem: Problem) -> tuple[tuple, tuple]:
    """(what the model's structure is built from, where its moving spheres are): two problems
    with equal keys have the same collision model; with the first alone equal, the same but for
    the moving spheres."""
    fixed = (problem.clearance, tuple(a.base.tobytes() for a in problem.arms),
             tuple(_model_key(m) for m in problem.arm_models),
             tuple(("moving sphere",) if _moving_sphere(o) else _obstacle_key(o) for o in problem.obstacles))
    moving = tuple(_obstacle_key(o) for o in problem.obstacles if _moving_sphere(o))
    return fixed, moving


class CellModels:
    """The collision models of the last ``keep`` cells asked for (module doc)."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._models: OrderedDict[tuple, tuple[tuple, CellCollision]] = OrderedDict()
        self.built = self.moved = self.reused = 0  # how each request was met

    def get(self, problem: Problem) -> CellCollision:
        """The collision model of ``problem``'s cell."""
        fixed, moving = geometry_key(problem)
        kept = self._models.get(fixed)
        if kept is not None and kept[0] == moving:
            self.reused += 1
            cell = kept[1]
        elif kept is not None:
            self.moved += 1
            cell = kept[1].with_moving_spheres([o for o in problem.obstacles if _moving_sphere(o)])
        else:
            self.built += 1
            cell = CellCollision(problem)
        self._models[fixed] = (moving, cell)
        self._models.move_to_end(fixed)
        while len(self._models) > self.keep:
            self._models.popitem(last=False)
        return cell
