"""The URDF of one arm as it is in a cell: the UR5e's, plus its tool.

``configs/robots/ur5e.urdf`` is the bare arm. An arm that carries a tool gets two more links:
``tool`` (fixed to the flange; the tool's visual meshes or primitives and its collision
capsules) and ``tcp`` (fixed to the tool at the TCP). Mesh paths are made absolute so the text
can be written anywhere (PyBullet loads it from a temporary file; the recording logs it).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .robot import TOOL_LINK, ArmModel


def _f(x: float) -> str:
    return repr(float(x))


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(y) Ry(p) Rx(r)) of a rotation matrix."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(np.cos(pitch)) > 1e-9:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    else:  # gimbal lock: put everything in yaw
        roll, yaw = 0.0, float(np.arctan2(-R[0, 1], R[1, 1]))
    return roll, pitch, yaw


def _origin(T: np.ndarray) -> str:
    r, p, y = _rpy(T[:3, :3])
    x, yy, z = T[:3, 3]
    return f'<origin xyz="{_f(x)} {_f(yy)} {_f(z)}" rpy="{_f(r)} {_f(p)} {_f(y)}"/>'


def _axis_pose(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Pose whose z runs from p0 to p1, centred between them."""
    d = p1 - p0
    L = float(np.linalg.norm(d))
    z = d / L if L > 1e-12 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = (p0 + p1) / 2
    return T


def _primitive_visual(p: dict, i: int) -> str:
    if p["type"] == "sphere":
        T, geom = np.eye(4), f'<sphere radius="{_f(p["radius"])}"/>'
        T[:3, 3] = p["center"]
    elif p["type"] == "capsule":
        p0, p1 = np.asarray(p["p0"], float), np.asarray(p["p1"], float)
        T = _axis_pose(p0, p1)
        geom = f'<capsule radius="{_f(p["radius"])}" length="{_f(np.linalg.norm(p1 - p0))}"/>'
    elif p["type"] == "cylinder":
        c = np.asarray(p["center"], float)
        T = _axis_pose(c - p["axis"], c + p["axis"])
        geom = f'<cylinder radius="{_f(p["radius"])}" length="{_f(p["length"])}"/>'
    else:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = p["axes"], p["center"]
        s = p["size"]
        geom = f'<box size="{_f(s[0])} {_f(s[1])} {_f(s[2])}"/>'
    return (f'    <visual name="tool_primitive_{i}">{_origin(T)}<geometry>{geom}</geometry>'
            f'<material name="tool_{i}"><color rgba="0.35 0.35 0.38 1"/></material></visual>\n')


def arm_urdf(arm: ArmModel) -> str:
    """The arm's URDF text: the bare UR5e (mesh paths absolute) plus its tool, if any."""
    text = Path(arm.urdf_path).read_text()
    base = Path(arm.urdf_path).resolve().parent
    text = re.sub(r'filename="(?!/)([^"]+)"', lambda m: f'filename="{(base / m.group(1)).resolve()}"', text)
    tool = arm.tool
    if tool is None:
        return text
    parts = [f'  <link name="{TOOL_LINK}">\n',
             '    <inertial><origin xyz="0 0 0.05" rpy="0 0 0"/><mass value="0.9"/>'
             '<inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>\n']
    for i, (path, rgba) in enumerate(tool.visual):
        color = " ".join(f"{c:g}" for c in rgba)
        parts.append(f'    <visual name="tool_visual_{i}"><origin xyz="0 0 0" rpy="0 0 0"/>'
                     f'<geometry><mesh filename="{Path(path).resolve()}"/></geometry>'
                     f'<material name="tool_visual_{i}"><color rgba="{color}"/></material></visual>\n')
    if not tool.visual:
        for i, p in enumerate(tool.spec.get("primitives", [])):
            parts.append(_primitive_visual(p, i))
    for c in tool.capsules:
        T = _axis_pose(np.asarray(c.p0), np.asarray(c.p1))
        parts.append(f'    <collision name="{c.name}">{_origin(T)}<geometry>'
                     f'<capsule radius="{_f(c.radius)}" length="{_f(c.length)}"/></geometry></collision>\n')
    parts.append("  </link>\n")
    parts.append('  <link name="tcp"/>\n')
    parts.append(f'  <joint name="tool_joint" type="fixed"><parent link="flange"/><child link="{TOOL_LINK}"/>'
                 f'<origin xyz="0 0 0" rpy="0 0 0"/></joint>\n')
    parts.append(f'  <joint name="tcp_joint" type="fixed"><parent link="{TOOL_LINK}"/><child link="tcp"/>'
                 f'{_origin(tool.tcp_pose)}</joint>\n')
    return text.replace("</robot>", "".join(parts) + "</robot>")
