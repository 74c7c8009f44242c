"""How far the planner's capsule model is from UR's CAD meshes: distances side by side.

    pip install -e '.[cad]'
    python tools/geometry_gap.py                      # the committed model
    python tools/geometry_gap.py --urdf OLD.urdf --collision OLD.toml --label before
    python tools/geometry_gap.py --tool robotiq_2f85:closed   # both arms carry the gripper
    python tools/geometry_gap.py --json out.json      # every figure, and the samples

Random configurations, every joint uniform over [-pi, pi] (the geometry is 2 pi periodic in
every joint): one arm alone, and the default dual cell (bases 0.8 m apart). For every pair the
planner checks (self pairs of non-adjacent links that the disabled-pair list keeps, every link
of one arm against every moving link of the other, every moving link against the floor), it
computes the model's distance (the closest pair of the two links' capsules) and the meshes'
(coal on the CAD triangles), and reports, for the pairs whose meshes are closer than 10 cm:

* violations: the model farther than the meshes (must be none: the capsules enclose the meshes);
* the gap, meshes minus model: median, p90, p99, max, and the share above 10 mm (separation
  distances: capsules that overlap count as 0, not as their signed overlap);
* the pairs with the largest gaps;
* the same for what the planner's verdicts use where the capsules say "closer than allowed":
  the larger of the capsules' and the fine model's distance (``planner/fine.py``: convex pieces
  of the meshes), "capsules + pieces";

and what ``load_problem`` does (capsules, refined by the pieces) with the states whose meshes
are all at least 2 cm apart (refused: the model says they touch) and with states whose meshes touch (accepted: must be
none). (UR's base and the upper arm's shoulder housing are 17 mm apart whatever the joints: that
pair does not count against "2 cm apart".)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from planner import cad  # noqa: E402
from planner.collision import CellCollision  # noqa: E402
from planner.fine import FineModel, refined  # noqa: E402
from planner.geometry import capsule_capsule  # noqa: E402
from planner.kinematics import forward_kinematics, transform_points  # noqa: E402
from planner.problem import ArmSpec, Problem  # noqa: E402
from planner.robot import DEFAULT_COLLISION, DEFAULT_URDF, DOF, load_arm_model  # noqa: E402
from planner.tool import parse_tool  # noqa: E402

NEAR = 0.10  # m: pairs whose meshes are closer than this are reported
FREE = 0.02  # m: a state "with meshes >= 2 cm apart"
# Link pairs whose meshes are never 2 cm apart, whatever the joints: UR's base and the upper
# arm's shoulder housing stay 17 mm apart by construction. They do not make a state "not free".
ALWAYS_CLOSE = {frozenset(("base_link", "upper_arm_link"))}
CELL_BASES = (np.array([-0.4, 0.0, 0.0, 0.0]), np.array([0.4, 0.0, 0.0, math.pi]))


def _link_of_capsules(arm) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, c in enumerate(arm.capsules):
        out.setdefault(c.link, []).append(i)
    return out


class Judge:
    """Model and mesh distances of the checked link pairs of one cell."""

    def __init__(self, arms, bases: list[np.ndarray], fine: FineModel):
        self.arms = arms
        self.fine = fine  # one ArmModel per arm (with its tool, if any)
        self.bases = [np.asarray(b, float) for b in bases]
        self.base_T = [_base(b) for b in self.bases]
        meshes = cad.ur5e_link_meshes()
        per_arm = []
        for arm in arms:
            links = {link: meshes[link] for link in cad.UR5E_LINKS}
            if arm.tool is not None:
                links["tool"] = arm.tool.mesh()
            per_arm.append(links)
        self.mesh = cad.MeshCell(arms[0], np.array(self.base_T), per_arm)
        self.caps = [_link_of_capsules(a) for a in arms]
        self.pairs = self._pairs()

    def _pairs(self) -> list[tuple[str, int, str, int, str]]:
        """(group, arm a, link a, arm b, link b) for every checked link pair; link b "floor"."""
        out = []
        for a, arm in enumerate(self.arms):
            linked = {}
            for i, j in arm.self_pairs:
                la, lb = arm.capsules[i].link, arm.capsules[j].link
                linked[tuple(sorted((la, lb)))] = True
            out += [("self", a, la, a, lb) for la, lb in linked]
            # the base and the shoulder never change their height: nothing to check
            out += [("floor", a, link, a, "floor") for link in self.caps[a]
                    if link not in ("base_link", "shoulder_link")]
        for a in range(len(self.arms)):
            for b in range(a + 1, len(self.arms)):
                for la in self.caps[a]:
                    for lb in self.caps[b]:
                        if la == "base_link" and lb == "base_link":
                            continue
                        out.append(("inter", a, la, b, lb))
        return out

    def capsule_axes(self, a: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        arm = self.arms[a]
        poses = forward_kinematics(arm, self.base_T[a], q).poses
        T = poses[[c.joint for c in arm.capsules]]
        p0 = transform_points(T, np.array([c.p0 for c in arm.capsules]))
        p1 = transform_points(T, np.array([c.p1 for c in arm.capsules]))
        return p0, p1, np.array([c.radius for c in arm.capsules])

    def distances(self, qs: list[np.ndarray]) -> list[tuple[str, float, float, str, float]]:
        """(group, model, mesh, pair, capsules + pieces) for every checked pair at one
        configuration of every arm; the mesh and piece distances are computed only where the
        model's is below ``NEAR`` (it is a lower bound of both)."""
        axes = [self.capsule_axes(a, q) for a, q in enumerate(qs)]
        poses = [self.mesh.link_poses(a, q) for a, q in enumerate(qs)]
        fine_poses = self.fine.cell.frames(np.array([qs])).poses[0]
        out = []
        for group, a, la, b, lb in self.pairs:
            p0, p1, r = axes[a]
            ia = self.caps[a][la]
            if lb == "floor":
                model = float(np.min(np.minimum(p0[ia, 2], p1[ia, 2]) - r[ia]))
                mesh = self.mesh.floor_distance(a, la, poses[a][la]) if model < NEAR else np.inf
            else:
                q0, q1, s = axes[b]
                ib = self.caps[b][lb]
                A, B = np.repeat(ia, len(ib)), np.tile(ib, len(ia))
                model = float(capsule_capsule(p0[A], p1[A], r[A], q0[B], q1[B], s[B])[0].min())
                mesh = (self.mesh.distance(a, la, poses[a][la], b, lb, poses[b][lb])
                        if model < NEAR else np.inf)
            other = ("floor",) if lb == "floor" else (b, lb)
            fine = max(model, self.fine.distance(((a, la), other), fine_poses)) if model < NEAR else np.inf
            out.append((group, model, mesh, f"a{a}.{la}-a{b}.{lb}" if lb != "floor" else f"a{a}.{la}-floor",
                        fine))
        return out


def _base(b: np.ndarray) -> np.ndarray:
    from planner.robot import base_transform
    return base_transform(b)


def run(arms, bases, samples: int, seed: int, label: str, free_states: int) -> dict:
    """Tightness over ``samples`` random configurations; refusals over random configurations
    until ``free_states`` of them have meshes >= 2 cm apart (and touching ones are counted)."""
    rng = np.random.default_rng(seed)
    problem = Problem("gap", 0.1, 0.1, tuple(
        ArmSpec(f"a{k}", b, np.zeros(DOF), np.zeros(DOF), tool=arms[k].tool)
        for k, b in enumerate(bases)), robot=arms[0].bare or arms[0])
    cell = CellCollision(problem)
    judge = Judge(arms, bases, cell.fine)
    rows, states = [], []
    drawn = 0
    while drawn < samples or sum(m >= FREE for m, _ in states) < free_states:
        qs = [rng.uniform(-np.pi, np.pi, DOF) for _ in bases]
        d = judge.distances(qs)
        if drawn < samples:
            rows += d
        drawn += 1
        mesh_min = min(m for (_, _, la, _, lb), (_, _, m, _, _) in zip(judge.pairs, d)
                       if frozenset((la, lb)) not in ALWAYS_CLOSE)
        # what load_problem refuses: touching on the capsules, and on the pieces where they touch
        q = np.array([qs])
        model_cell = refined(cell.fine, cell.evaluate(q, gradients=False), q, 1e-9).minimum()
        states.append((mesh_min, model_cell))
        if drawn > 200 * max(samples, free_states):
            break  # bounded: a cell where free states are that rare
    groups = sorted({r[0] for r in rows})
    report = {"label": label, "arms": len(bases), "samples": samples, "drawn": drawn}
    for key, col in (("groups", 1), ("groups_fine", 4)):
        report[key] = {}
        for g in groups + ["all"]:
            sel = [(r[col], r[2]) for r in rows if (r[0] == g or g == "all") and 0 < r[2] < NEAR]
            if not sel:
                continue
            model, mesh = np.array(sel).T
            # Separation distances: overlapping capsules are "in contact" (0); their signed overlap
            # is a penetration measure, not a distance the meshes could be compared with.
            gap = mesh - np.maximum(model, 0.0)
            report[key][g] = {
                "pairs": int(len(gap)), "violations": int((gap < -1e-6).sum()),
                "median_mm": float(np.median(gap) * 1e3), "p90_mm": float(np.percentile(gap, 90) * 1e3),
                "p99_mm": float(np.percentile(gap, 99) * 1e3), "max_mm": float(gap.max() * 1e3),
                "over_10mm": float((gap > 0.010).mean())}
        near = sorted((r[2] - max(r[col], 0.0), r[3], r[col], r[2]) for r in rows if 0 < r[2] < NEAR)
        report["worst" if col == 1 else "worst_fine"] = [
            {"pair": name, "gap_mm": 1e3 * g, "model_mm": 1e3 * mo, "mesh_mm": 1e3 * me}
            for g, name, mo, me in near[::-1][:5]]
    mesh_min, model_min = np.array(states).T
    free, touching = mesh_min >= FREE, mesh_min <= 0
    report["states"] = {
        "free": int(free.sum()), "free_refused": int((free & (model_min <= 0)).sum()),
        "touching": int(touching.sum()), "touching_accepted": int((touching & (model_min > 0)).sum())}
    return report


def print_report(rep: dict) -> None:
    print(f"{rep['label']}: {rep['arms']} arm(s), {rep['samples']} random configurations")
    for key, worst, what in (("groups", "worst", "capsules"), ("groups_fine", "worst_fine", "capsules + pieces")):
        print(f"  {what}")
        print("  group   pairs<10cm  violations  gap median   p90    p99    max  (mm)  share>10mm")
        for g, s in rep[key].items():
            print(f"  {g:6s} {s['pairs']:10d} {s['violations']:11d} {s['median_mm']:10.1f} {s['p90_mm']:6.1f} "
                  f"{s['p99_mm']:6.1f} {s['max_mm']:6.1f}       {100 * s['over_10mm']:5.1f} %")
        print("  largest gaps: " + "; ".join(f"{w['pair']} {w['gap_mm']:.0f} mm (model {w['model_mm']:.0f}, "
                                             f"meshes {w['mesh_mm']:.0f})" for w in rep[worst][:3]))
    st = rep["states"]
    print(f"  of {rep['drawn']} random states, with meshes >= 2 cm apart: {st['free']}, refused as "
          f"touching by the model: {st['free_refused']} "
          f"({100 * st['free_refused'] / max(st['free'], 1):.1f} %); "
          f"states whose meshes touch: {st['touching']}, accepted: {st['touching_accepted']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--urdf", type=Path, default=DEFAULT_URDF)
    ap.add_argument("--collision", type=Path, default=DEFAULT_COLLISION)
    ap.add_argument("--tool", default=None, help="preset[:state] every arm carries")
    ap.add_argument("--samples", type=int, default=1000, help="configurations per cell (tightness)")
    ap.add_argument("--free-states", type=int, default=200,
                    help="states with meshes >= 2 cm apart to draw per cell (refusals)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--label", default="model")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    arm = load_arm_model(args.urdf, args.collision)
    if args.tool:
        preset, _, state = args.tool.partition(":")
        spec = {"preset": preset}
        if state:
            spec["state"] = state
        arm = arm.with_tool(parse_tool(spec, "tool"))
    t0 = time.time()
    reports = [run([arm], [np.zeros(4)], args.samples, args.seed, f"{args.label}, one arm",
                   args.free_states),
               run([arm, arm], list(CELL_BASES), args.samples, args.seed + 1,
                   f"{args.label}, dual cell", args.free_states)]
    for rep in reports:
        print_report(rep)
    print(f"({time.time() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(reports, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
