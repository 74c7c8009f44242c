"""Cut the UR5e's and the Robotiq 2F-85's CAD meshes into convex pieces: the fine model.

    pip install -e '.[cad]'
    python tools/fit_pieces.py              # writes configs/robots/ur5e_pieces.json and
                                            # configs/tools/robotiq_2f85_pieces.json
    python tools/fit_pieces.py --pieces 8 --no-write

The capsules (``tools/fit_capsules.py``) are the planner's smooth surrogate: they enclose the
meshes but cannot follow a flat joint cap (their round end sticks out by up to its radius).
The fine model (``planner/fine.py``) judges what the capsules cannot prove: a start, a goal or
a plan step where two capsules come closer than the clearance is measured again on convex
pieces of the meshes.

Each link's triangles are split recursively in two, the piece with the largest hull volume
first, by the median plane (along x, y or z of the link frame, whichever leaves the smallest
hull volume) of the triangles' centroids, until the link has ``--pieces`` pieces. A piece is
the convex hull of every vertex of its triangles, so every triangle lies inside one piece:
the pieces enclose the meshes by construction (tests/test_fine_model.py checks it, to the
micrometre the vertices are written with: rounded away from the piece's centroid).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from planner import cad  # noqa: E402
from planner.fine import ARM_PIECES, GRIPPER_PIECES  # noqa: E402

PIECES = 6  # per link: the gap to the meshes is under 1 mm at the median with 6 (BENCHMARKS.md)


def _hull_volume(V: np.ndarray, F: np.ndarray, tris: np.ndarray) -> float:
    return float(ConvexHull(V[np.unique(F[tris])]).volume)


def split(V: np.ndarray, F: np.ndarray, n_pieces: int) -> list[np.ndarray]:
    """Triangle index sets, ``n_pieces`` of them, by recursive median cuts (module doc)."""
    pieces = [np.arange(len(F))]
    volumes = [_hull_volume(V, F, pieces[0])]
    while len(pieces) < n_pieces:
        i = int(np.argmax(volumes))
        tris = pieces[i]
        centroids = V[F[tris]].mean(axis=1)
        best = None
        for axis in range(3):
            s = centroids[:, axis]
            cut = np.median(s)
            left, right = tris[s <= cut], tris[s > cut]
            if len(left) < 4 or len(right) < 4:
                continue
            vl, vr = _hull_volume(V, F, left), _hull_volume(V, F, right)
            if best is None or vl + vr < best[0]:
                best = (vl + vr, left, right, vl, vr)
        if best is None:  # nothing left to cut
            break
        pieces[i:i + 1] = [best[1], best[2]]
        volumes[i:i + 1] = [best[3], best[4]]
    return pieces


def hulls(V: np.ndarray, F: np.ndarray, n_pieces: int) -> list[list[list[float]]]:
    """The pieces' hull vertices (micrometres, rounded outward), one list per piece."""
    out = []
    for tris in split(V, F, n_pieces):
        pts = V[np.unique(F[tris])]
        hv = pts[ConvexHull(pts).vertices]
        c = hv.mean(axis=0)
        rounded = np.where(hv >= c, np.ceil(hv * 1e6), np.floor(hv * 1e6)) / 1e6
        out.append(rounded.tolist())
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pieces", type=int, default=PIECES, help="convex pieces per link")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    t0 = time.time()
    arm = {"source": "MuJoCo Menagerie UR5e (ROS-Industrial ur_description meshes, BSD-3)",
           "frames": "the planner's link frames (UR's DH frames), m", "links": {}}
    for link, mesh in cad.ur5e_link_meshes().items():
        arm["links"][link] = hulls(np.asarray(mesh.vertices), np.asarray(mesh.faces), args.pieces)
    gripper = {"source": "MuJoCo Menagerie Robotiq 2F-85 (BSD-2)",
               "frames": "the flange frame, m", "states": {}}
    for state in cad.GRIPPER_STATES:
        mesh = cad.merged(cad.gripper_parts(state))
        gripper["states"][state] = hulls(np.asarray(mesh.vertices), np.asarray(mesh.faces), args.pieces)
    for what, data in (("arm", arm["links"]), ("gripper", gripper["states"])):
        print(what, {k: (len(v), sum(len(p) for p in v)) for k, v in data.items()}, "(pieces, vertices)")
    if not args.no_write:
        for path, data in ((ARM_PIECES, arm), (GRIPPER_PIECES, gripper)):
            path.write_text(json.dumps(data, separators=(",", ":")) + "\n")
            print(f"wrote {path.relative_to(ROOT)} ({path.stat().st_size // 1024} KiB)")
    print(f"({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
