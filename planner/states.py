"""The last step of loading a problem: its start and goal states against the cell.

A state that touches or penetrates anything (any capsule pair at distance <= 0) is refused
with the closest pair named; one that is only closer than the problem's clearance is kept,
with a warning in ``Problem.warnings`` (the validator lets the plan be that close near it).
Kept apart from ``problem`` so that reading a file does not need the collision model.
"""

from __future__ import annotations

import dataclasses

from .collision import check_problem_states
from .problem import Problem


def check_states(problem: Problem) -> Problem:
    """``problem`` with the start/goal warnings attached; ProblemError if either touches."""
    warnings = tuple(check_problem_states(problem))
    return problem if warnings == problem.warnings else dataclasses.replace(problem, warnings=warnings)
