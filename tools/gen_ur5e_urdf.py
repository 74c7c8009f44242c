"""Generate configs/robots/ur5e.urdf from UR's published DH table.

The URDF is the single source of truth for the UR5e model: pinocchio, coal, PyBullet and
Rerun all load it. This script only exists so the numbers below can be reviewed in one place;
run it after editing them and commit both files (tests/test_robot_model.py checks that the
committed URDF reproduces UR's DH forward kinematics).

Frames
------
Link k's frame is UR's DH frame k-1 rotated by joint k's angle, so joint k's origin in the
URDF is the fixed part of DH row k-1, ``Tz(d) Tx(a) Rx(alpha)``. With this convention the
joint angles and the zero configuration are exactly the controller's (ur_rtde getActualQ /
servoJ), and ``base_link`` is the controller's base frame (not ROS's base_link, which is
rotated by pi about z). ``flange`` is UR's tool flange (tool0 with no TCP offset).

Collision geometry
------------------
Capsules that enclose the real arm's housings and tubes with at least 5 mm to spare
(checked against a published sphere approximation of UR's meshes, mapped through the ROS
ur_description frames). Capsules keep
distances and their gradients cheap and smooth. Pinocchio ignores URDF ``<capsule>``; the
planner parses these elements itself and adds coal capsules (planner/robot.py).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

# UR5e DH parameters as published by Universal Robots (m, rad).
DH_D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
DH_A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
DH_ALPHA = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]

JOINTS = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
]
LINKS = ["base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link",
         "wrist_3_link"]

# Position limits: +-2 pi, elbow +-pi (UR's mechanical range for the elbow is +-pi in practice).
POS_LIMIT = [2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi]
VEL_LIMIT = math.pi  # 180 deg/s on every joint (UR e-Series datasheet)
# UR5e joint torque capability (N m): size-3 joints for base/shoulder/elbow, size-1 for wrists.
EFFORT = [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]

# UR's published link masses (kg) for the UR5e dynamics model.
MASS = [4.0, 3.761, 8.058, 2.846, 1.37, 1.3, 0.365]

# Capsules per link: (name, p0, p1, radius) in the link frame (m).
CAPSULES: dict[str, list[tuple[str, tuple[float, float, float], tuple[float, float, float], float]]] = {
    # Base Ø149 mm plus the shoulder-pan housing up to the shoulder; the bottom cap reaches
    # below the floor, which is fine: the base is bolted to it.
    "base_link": [("base", (0.0, 0.0, 0.03), (0.0, 0.0, 0.11), 0.080)],
    # Shoulder-lift housing, along the lift axis (-y of this frame) at shoulder height.
    "shoulder_link": [("shoulder", (0.0, 0.015, 0.1625), (0.0, -0.07, 0.1625), 0.105)],
    # Upper-arm tube with both joint housings, offset 0.138 m along the lift axis.
    "upper_arm_link": [("upper_arm", (0.0, 0.0, 0.14), (-0.425, 0.0, 0.14), 0.088)],
    # Elbow housing (along the elbow axis) and the forearm tube, offset 0.007 m.
    "forearm_link": [
        ("elbow", (0.0, 0.0, -0.005), (0.0, 0.0, 0.045), 0.088),
        ("forearm", (-0.05, 0.0, 0.008), (-0.3922, 0.0, 0.0), 0.077),
    ],
    # Wrist 1 housing along its axis up to the wrist-2 axis, which it partly carries.
    "wrist_1_link": [("wrist_1", (0.0, 0.0, 0.07), (0.0, 0.0, 0.13), 0.078)],
    # Wrist 2 housing along its axis up to the wrist-3 axis.
    "wrist_2_link": [("wrist_2", (0.0, 0.0, 0.055), (0.0, 0.0, 0.0997), 0.082)],
    # Wrist 3 housing and tool flange (Ø63 mm) along the tool axis.
    "wrist_3_link": [("wrist_3", (0.0, 0.0, 0.045), (0.0, 0.0, 0.09), 0.050)],
}


def _rpy_z_to(direction: np.ndarray) -> tuple[float, float, float]:
    """Roll-pitch-yaw (URDF convention, R = Rz(y) Ry(p) Rx(r)) that turns +z into direction."""
    d = direction / np.linalg.norm(direction)
    # Rotation about y by pitch then about z by yaw maps z to (sin p cos y, sin p sin y, cos p).
    pitch = math.acos(max(-1.0, min(1.0, float(d[2]))))
    yaw = math.atan2(float(d[1]), float(d[0])) if abs(math.sin(pitch)) > 1e-12 else 0.0
    return 0.0, pitch, yaw


def _f(x: float) -> str:
    return repr(float(x))  # full precision: the URDF must reproduce UR's DH model exactly


def _inertia_xml(mass: float, capsules: list) -> str:
    """Solid-cylinder inertia about the capsules' centroid: a plausible model for PyBullet."""
    pts = np.array([p for _, p0, p1, _ in capsules for p in (p0, p1)])
    com = pts.mean(axis=0)
    r = max(c[3] for c in capsules)
    length = max(float(np.linalg.norm(np.subtract(p1, p0))) for _, p0, p1, _ in capsules) + r
    ixx = mass * (3 * r * r + length * length) / 12.0
    izz = mass * r * r / 2.0
    return (f'    <inertial>\n      <origin xyz="{_f(com[0])} {_f(com[1])} {_f(com[2])}" rpy="0 0 0"/>\n'
            f'      <mass value="{mass}"/>\n'
            f'      <inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(ixx)}" iyz="0" izz="{_f(izz)}"/>\n'
            f'    </inertial>\n')


def _capsule_xml(tag: str, name: str, p0, p1, radius: float) -> str:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    mid = (p0 + p1) / 2
    length = float(np.linalg.norm(p1 - p0))
    r, p, y = _rpy_z_to(p1 - p0)
    color = '\n      <material name="ur_grey"/>' if tag == "visual" else ""
    return (f'    <{tag} name="{name}">\n'
            f'      <origin xyz="{_f(mid[0])} {_f(mid[1])} {_f(mid[2])}" rpy="{_f(r)} {_f(p)} {_f(y)}"/>\n'
            f'      <geometry><capsule radius="{_f(radius)}" length="{_f(length)}"/></geometry>{color}\n'
            f'    </{tag}>\n')


def build_urdf() -> str:
    out = ['<?xml version="1.0"?>\n',
           "<!-- Generated by tools/gen_ur5e_urdf.py from UR's published DH parameters. Do not edit. -->\n",
           '<robot name="ur5e">\n',
           '  <material name="ur_grey"><color rgba="0.7 0.72 0.75 1"/></material>\n']
    for k, link in enumerate(LINKS):
        out.append(f'  <link name="{link}">\n')
        out.append(_inertia_xml(MASS[k], CAPSULES[link]))
        for name, p0, p1, radius in CAPSULES[link]:
            out.append(_capsule_xml("visual", name, p0, p1, radius))
            out.append(_capsule_xml("collision", name, p0, p1, radius))
        out.append("  </link>\n")
    out.append('  <link name="flange"/>\n')
    for k, joint in enumerate(JOINTS):
        if k == 0:
            xyz, rpy = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            xyz, rpy = (DH_A[k - 1], 0.0, DH_D[k - 1]), (DH_ALPHA[k - 1], 0.0, 0.0)
        out.append(
            f'  <joint name="{joint}" type="revolute">\n'
            f'    <parent link="{LINKS[k]}"/>\n    <child link="{LINKS[k + 1]}"/>\n'
            f'    <origin xyz="{_f(xyz[0])} {_f(xyz[1])} {_f(xyz[2])}" rpy="{_f(rpy[0])} {_f(rpy[1])} {_f(rpy[2])}"/>\n'
            f'    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{_f(-POS_LIMIT[k])}" upper="{_f(POS_LIMIT[k])}" effort="{EFFORT[k]}" '
            f'velocity="{_f(VEL_LIMIT)}"/>\n'
            f'  </joint>\n')
    out.append(
        '  <joint name="flange_joint" type="fixed">\n'
        '    <parent link="wrist_3_link"/>\n    <child link="flange"/>\n'
        f'    <origin xyz="{_f(DH_A[5])} 0 {_f(DH_D[5])}" rpy="{_f(DH_ALPHA[5])} 0 0"/>\n'
        '  </joint>\n')
    out.append("</robot>\n")
    return "".join(out)


if __name__ == "__main__":
    target = Path(__file__).resolve().parents[1] / "configs" / "robots" / "ur5e.urdf"
    target.write_text(build_urdf())
    print(f"wrote {target}")
