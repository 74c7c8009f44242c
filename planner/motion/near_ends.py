"""The motion checker near a start or goal that the capsules put inside its margin.

The capsules are about a centimetre fatter than UR's meshes (BENCHMARKS.md, "The fine model"),
so a real start can be clear on the meshes and still closer than the margin, even penetrating,
on the capsules. Without help, no edge could leave such a start: the sampling stage and the
baselines would fail a problem the validator and the game accept. So, as the validator does
(``planner/validate.py``), for each entry (capsule pair) closer than the margin at an end:

* the entry is judged on the better of two lower bounds of the meshes' distance, the capsules'
  and the fine model's (``planner/fine.py``), in every state check and along every segment that
  passes through an end's zone, all of it (the capsules that are fatter than the arm at the end
  are so beyond the zone too: on the capsules beyond it, a 2 cm margin 0.2 rad away from a start
  they put at 8 mm failed the baselines on 72 of 165 such instances); a segment that meets no
  zone keeps the capsules' check (``MotionChecker.segment_clear``);
* while every arm of the entry is within ``NEAR_END_RAD`` (every joint) of its configuration at
  that end, it must keep what the end itself allows: the margin if the end keeps it on that
  bound, else the clearance if the end keeps that, else the end's own distance less
  ``END_TOLERANCE``; everywhere else the margin, as every other entry.

Along a straight segment the zone of an end is an interval of the segment (a box in joint space
is convex), and its ends become samples, so no proven interval straddles a zone's border. The
near entries' interval proofs use the larger of the two motion bounds: the capsules'
(``MotionChecker.motion_bounds``) and the fine model's lever bounds (``FineModel.pair_levers``),
both valid for the larger of the two distances. Entries against a moving sphere keep the
capsules' verdict (the checker has no time).
"""

from __future__ import annotations

import numpy as np

from ..fine import refined
from ..validate import END_TOLERANCE, NEAR_END_RAD


class NearEnds:
    """Zones and requirements of the entries a start or goal holds inside the margin (module
    doc); ``None`` from ``for_checker`` when the ends keep the margin on the capsules. With
    ``everywhere``, every entry is judged on the fine bound everywhere (a third zone, the whole
    space, where it keeps the margin): the sampler then sees the passages the real arm has."""

    def __init__(self, checker, ends: np.ndarray, raw: np.ndarray, ref: np.ndarray,
                 layout: list[tuple[str, tuple[int, int]]], entries: np.ndarray, everywhere: bool = False):
        cell, margin = checker.cell, checker.margin
        clearance = checker.problem.clearance
        self.cell, self.margin, self.layout = cell, margin, layout
        self.ends = ends  # (2, N, 6): start, goal
        self.everywhere = everywhere
        self.entries = entries  # flat indices closer than the margin at some end (everywhere: all)
        flagged = raw[:, entries] < margin  # (2, E)
        r = ref[:, entries]
        keep = np.where(r >= margin, margin, np.where(r >= clearance, clearance, np.maximum(r - END_TOLERANCE, 0.0)))
        required = np.where(flagged, keep, np.inf)  # (2, E): inf where that end does not relax it
        if everywhere:
            required = np.concatenate([required, np.full((1, len(entries)), margin)])
        self.required = required  # (zones, E)
        self.arms = [checker_entry_arms(cell, layout, int(f)) for f in entries]
        # ``refined``'s threshold per group entry (G, K): the margin for the near entries
        below_flat = np.full(raw.shape[1], -np.inf)
        below_flat[entries] = margin
        self._below, at = {}, 0
        for name, shape in layout:
            size = int(np.prod(shape))
            self._below[name] = below_flat[at:at + size].reshape(shape)
            at += size
        for name in ("self", "inter", "env"):
            self._below.setdefault(name, -np.inf)
        fine = cell.fine
        self.levers = np.stack([fine.pair_levers(entry_pair(fine, layout, int(f))).ravel() for f in entries])

    @classmethod
    def for_checker(cls, checker, everywhere: bool = False) -> NearEnds | None:
        problem, cell, margin = checker.problem, checker.cell, checker.margin
        ends = np.array([[a.start for a in problem.arms], [a.goal for a in problem.arms]], dtype=float)
        dist = cell.evaluate(ends, gradients=False, exact_below=margin + 1e-3)
        raw = flat(dist)
        layout = [(name, pd.d.shape[1:]) for name, pd in dist.groups().items() if pd.d.size]
        entries = np.arange(raw.shape[1]) if everywhere else np.nonzero(np.any(raw < margin, axis=0))[0]
        entries = np.array([f for f in entries if np.isfinite(raw[:, f]).all()
                            and entry_pair(cell.fine, layout, int(f))[1][0] != "moving"], dtype=int)
        if not len(entries):
            return None
        ref = flat(refined(cell.fine, dist, ends, margin))
        return cls(checker, ends, raw, ref, layout, entries, everywhere)

    # --- where the zones are -----------------------------------------------------------
    def _arm_zones_at(self, q: np.ndarray) -> np.ndarray:
        """(M, zones, N): whether each arm of each configuration (M, N, 6) is near each end (and
        in the whole space, with ``everywhere``)."""
        near = np.max(np.abs(q[:, None] - self.ends[None]), axis=-1) <= NEAR_END_RAD
        if self.everywhere:
            near = np.concatenate([near, np.ones_like(near[:, :1])], axis=1)
        return near

    def _entry_zones(self, arm_zone: np.ndarray) -> np.ndarray:
        """(..., zones, E) from arm zones (..., zones, N): every arm of the entry in the zone."""
        return np.stack([np.all(arm_zone[..., list(arms)], axis=-1) for arms in self.arms], axis=-1)

    def segment_zones(self, a: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (zones, E): the fractions of the segment a + f dq inside each end's
        zone for each entry (lo > hi: nowhere)."""
        lo = np.zeros((2, self.cell.n_arms))
        hi = np.ones((2, self.cell.n_arms))
        for e in range(2):
            c = a - self.ends[e]  # (N, 6): c + f dq within +-R, joint by joint
            with np.errstate(divide="ignore", invalid="ignore"):
                f1, f2 = (-NEAR_END_RAD - c) / dq, (NEAR_END_RAD - c) / dq
            still = dq == 0.0
            outside = still & (np.abs(c) > NEAR_END_RAD)
            f_lo = np.where(still, -np.inf, np.minimum(f1, f2))
            f_hi = np.where(still, np.inf, np.maximum(f1, f2))
            lo[e] = np.maximum(lo[e], f_lo.max(axis=1))
            hi[e] = np.minimum(hi[e], f_hi.min(axis=1))
            hi[e, np.any(outside, axis=1)] = -np.inf
        if self.everywhere:
            lo = np.concatenate([lo, np.zeros_like(lo[:1])])
            hi = np.concatenate([hi, np.ones_like(hi[:1])])
        entry_lo = np.stack([lo[:, list(arms)].max(axis=1) for arms in self.arms], axis=1)
        entry_hi = np.stack([hi[:, list(arms)].min(axis=1) for arms in self.arms], axis=1)
        return entry_lo, entry_hi

    # --- what is measured and required -------------------------------------------------
    def requirements(self, zone: np.ndarray) -> np.ndarray:
        """(..., E): what each entry must keep, for entry zones (..., zones, E)."""
        in_zone = zone & np.isfinite(self.required)
        need = np.min(np.where(in_zone, self.required, np.inf), axis=-2)
        return np.where(np.isfinite(need), need, self.margin)

    def refine(self, dist, q: np.ndarray) -> np.ndarray:
        """Flat distances (M, K) of ``dist`` at q (M, N, 6), the near entries raised to the fine
        model's distance where the capsules put them inside the margin (the capsules fatter
        than the arm at an end are so elsewhere too: these are judged on the better bound all
        along)."""
        return flat(refined(self.cell.fine, dist, q, self._below))

    def config_check(self, raw: np.ndarray, dist, q: np.ndarray) -> np.ndarray:
        """Whether each configuration (M, N, 6) keeps what every entry must (raw: its flat
        capsule distances, (M, K))."""
        need = self.requirements(self._entry_zones(self._arm_zones_at(q)))
        ok = np.all(np.delete(raw, self.entries, axis=1) >= self.margin, axis=1)
        value = raw[:, self.entries]
        if np.any(value < self.margin):
            value = self.refine(dist, q)[:, self.entries]
        return ok & np.all(value >= need, axis=1)

    def fine_motion(self, dq: np.ndarray) -> np.ndarray:
        """(E,): bound on each entry's fine distance change along a segment of joint change dq."""
        return self.levers @ np.abs(dq).ravel()


def flat(dist) -> np.ndarray:
    """(M, K): every group's distances side by side (self, inter, env; empty groups left out)."""
    m = dist.self_.d.shape[0]
    return np.concatenate([g.d.reshape(m, -1) for g in (dist.self_, dist.inter, dist.env) if g.d.size], axis=1)


def _locate(layout: list[tuple[str, tuple[int, int]]], f: int) -> tuple[str, int, int]:
    for name, (G, K) in layout:
        if f < G * K:
            return name, f // K, f % K
        f -= G * K
    raise IndexError(f)


def entry_pair(fine, layout, f: int) -> tuple:
    return fine.entry_pair(*_locate(layout, f))


def checker_entry_arms(cell, layout, f: int) -> tuple[int, ...]:
    """The arms whose joints move a flat entry's pair."""
    name, g, _ = _locate(layout, f)
    if name == "inter":
        return tuple(int(x) for x in cell.arm_pairs[g])
    return (g,)

