"""A re-solved plan prepared for the executor to swap in while moving (issue 16).

``prepare_splice`` does the heavy part off the control loop (the Ruckig check of the spliced
plan and its whole command stream); the loop only swaps tables (``Executor.offer_splice``).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from planner.plan import Plan

from .commands import CommandTable
from .interpolate import PlanInterpolator


@dataclass
class PreparedSplice:
    """A spliced plan ready to stream (``prepare_splice``, built off the control loop): the
    running plan up to ``knot``, a re-solve after it. The loop swaps its command table for this
    one while the plan clock is before ``swap_before_s``, where both streams are the same."""

    plan: Plan
    knot: int
    table: CommandTable
    interp: PlanInterpolator
    goal_q: np.ndarray
    swap_before_s: float  # plan time (s): the segment ending at knot - 1 ends here
    detail: str = ""
    # A motion from a standstill (``Replanner`` on a held plan clock): the plan starts where
    # the held arms stand, at rest; the loop takes it only while the clock is held at rate 0,
    # and goes on from this plan time (up to which the plan stands still there).
    restart_s: float | None = None
    taken: threading.Event = field(default_factory=threading.Event)
    verdict: str = ""  # set by the loop: "spliced" or why not

    def settle(self, verdict: str) -> None:
        self.verdict = verdict
        self.taken.set()


def prepare_splice(plan: Plan, knot: int, limits, rate_hz: float, detail: str = "",
                   running: tuple[PlanInterpolator, CommandTable] | None = None) -> PreparedSplice:
    """Check the spliced ``plan`` with Ruckig and compute its whole stream (PlanRejected when it
    violates the limits: a spliced plan cannot be retimed without moving the splice).
    ``running``: the running plan's interpolator and table (``Executor.streamed``): the segments
    and commands before the splice's are theirs (the same, bit for bit), only the rest is
    computed."""
    if not 2 <= knot <= plan.steps:
        raise ValueError(f"splice knot {knot} outside 2..{plan.steps}")
    old_interp, old_table = running if running is not None else (None, None)
    shared = knot - 1  # segments 0 .. knot - 2 end at or before knot - 1: the running plan's
    # (none are taken when ``running`` is another plan's: the executor swapped meanwhile)
    interp = PlanInterpolator(plan, limits, rate_hz, reuse=old_interp, reuse_segments=shared)
    goal = plan.goal if plan.goal is not None else plan.q[-1]
    table = CommandTable(interp, np.asarray(goal, float), limits, plan.arm_names,
                         reuse=old_table if interp.reused_segments else None, reuse_until_s=shared * plan.dt)
    return PreparedSplice(plan, knot, table, interp, np.asarray(goal, float), (knot - 1) * plan.dt, detail)
