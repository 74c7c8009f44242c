"""The committed UR5e model (URDF + collision pairs + limits) against UR's published numbers."""

from __future__ import annotations

import importlib.util
import math
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from planner.robot import DEFAULT_COLLISION, DEFAULT_URDF, UR_JOINT_NAMES, load_arm_model

REPO = Path(__file__).resolve().parents[1]

# UR5e DH table as published by Universal Robots (m, rad), typed in here independently of
# tools/gen_ur5e_urdf.py so that a typo there cannot hide itself.
UR5E_D = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
UR5E_A = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
UR5E_ALPHA = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]


def _rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rx(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _trans(x: float, y: float, z: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def dh_flange(q: np.ndarray) -> np.ndarray:
    """UR's standard-DH forward kinematics: base -> tool flange, T_i = Rz Tz Tx Rx."""
    pose = np.eye(4)
    for i in range(6):
        pose = pose @ _rz(q[i]) @ _trans(0, 0, UR5E_D[i]) @ _trans(UR5E_A[i], 0, 0) @ _rx(UR5E_ALPHA[i])
    return pose


def pin_flange(arm, q: np.ndarray) -> np.ndarray:
    model = arm.pin_model
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
    return data.oMf[model.getFrameId("flange")].homogeneous.copy()


def _load_generator():
    spec = importlib.util.spec_from_file_location("gen_ur5e_urdf", REPO / "tools" / "gen_ur5e_urdf.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _random_configs(rng, count: int) -> np.ndarray:
    lim = load_arm_model().limits
    return rng.uniform(lim.position_lower, lim.position_upper, size=(count, 6))


# --- forward kinematics --------------------------------------------------------------------

def test_dh_reference_itself_is_ur_zero_pose():
    # Sanity check of the test's own DH code: at q = 0 the UR5e flange is at
    # x = a2 + a3, y = -(d4 + d6), z = d1 - d5 with the tool axis along -y.
    pose = dh_flange(np.zeros(6))
    np.testing.assert_allclose(pose[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 2], [0.0, -1.0, 0.0], atol=1e-12)


def test_urdf_flange_matches_ur_dh_exactly(arm, rng):
    for q in np.vstack([np.zeros((1, 6)), _random_configs(rng, 200)]):
        np.testing.assert_allclose(pin_flange(arm, q), dh_flange(q), atol=1e-9, rtol=0)


def test_urdf_flange_matches_ur_dh_to_rounding(arm, rng):
    # Guards the structure of the chain (frames, axes, signs, offsets) while the exact test
    # above fails: with rounded numbers the error is a few micrometres/microradians, any
    # structural mistake is centimetres/radians.
    worst = 0.0
    for q in np.vstack([np.zeros((1, 6)), _random_configs(rng, 200)]):
        worst = max(worst, float(np.abs(pin_flange(arm, q) - dh_flange(q)).max()))
    assert worst < 2e-5


def test_zero_configuration_flange_position(arm):
    np.testing.assert_allclose(pin_flange(arm, np.zeros(6))[:3, 3], [-0.8172, -0.2329, 0.0628],
                               atol=2e-6, rtol=0)


def test_flange_placement_is_d6_along_wrist3_axis(arm):
    np.testing.assert_allclose(arm.flange_placement[:3, 3], [0.0, 0.0, 0.0996], atol=1e-12)
    np.testing.assert_allclose(arm.flange_placement[:3, :3], np.eye(3), atol=1e-12)


# --- joints and limits ---------------------------------------------------------------------

def test_joint_names_and_order_are_urs(arm):
    expected = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
    assert UR_JOINT_NAMES == expected
    assert arm.joint_names == expected
    model = arm.pin_model
    assert model.nq == 6 and model.nv == 6
    assert tuple(model.names[i] for i in range(1, model.njoints)) == expected
    # In the file itself: the revolute joints form one chain base_link -> wrist_3_link in order.
    root = ET.fromstring(DEFAULT_URDF.read_text())
    revolute = [j for j in root.findall("joint") if j.get("type") == "revolute"]
    assert tuple(j.get("name") for j in revolute) == expected
    links = ["base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
             "wrist_2_link", "wrist_3_link"]
    for k, joint in enumerate(revolute):
        assert joint.find("parent").get("link") == links[k]
        assert joint.find("child").get("link") == links[k + 1]
        assert joint.find("axis").get("xyz").split() == ["0", "0", "1"]


def test_limits_load_with_urs_values(arm):
    lim = arm.limits
    two_pi = 2 * math.pi
    np.testing.assert_allclose(lim.position_upper, [two_pi, two_pi, math.pi, two_pi, two_pi, two_pi],
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(lim.position_lower, -lim.position_upper, rtol=0, atol=0)
    np.testing.assert_allclose(lim.velocity, np.full(6, math.pi), rtol=0, atol=1e-12)
    assert np.all(lim.acceleration > 0) and np.all(lim.jerk > 0)
    assert all(v.shape == (6,) for v in (lim.position_lower, lim.position_upper, lim.velocity,
                                          lim.acceleration, lim.jerk))


def test_urdf_limits_agree_with_limits_file(arm):
    # The URDF's <limit> elements are what PyBullet/Rerun see; they must be the same numbers
    # (to the URDF's printed precision) as configs/limits/ur5e.toml that the planner uses.
    model = arm.pin_model
    np.testing.assert_allclose(model.upperPositionLimit, arm.limits.position_upper, atol=1e-5, rtol=0)
    np.testing.assert_allclose(model.lowerPositionLimit, arm.limits.position_lower, atol=1e-5, rtol=0)
    np.testing.assert_allclose(model.velocityLimit, arm.limits.velocity, atol=1e-5, rtol=0)


def test_limits_file_rejects_bad_values(tmp_path):
    from planner.robot import ArmLimits

    good = tomllib.loads((REPO / "configs" / "limits" / "ur5e.toml").read_text())

    def write(**changes) -> Path:
        data = {**good, **changes}
        path = tmp_path / "limits.toml"
        path.write_text("\n".join(f"{k} = {[float(x) for x in v]!r}" for k, v in data.items()))
        return path

    assert np.allclose(ArmLimits.from_toml(write()).velocity, math.pi)
    with pytest.raises(ValueError, match="velocity"):
        ArmLimits.from_toml(write(velocity=[1.0] * 5))
    with pytest.raises(ValueError, match="position_lower"):
        ArmLimits.from_toml(write(position_lower=good["position_upper"]))
    with pytest.raises(ValueError, match="jerk"):
        ArmLimits.from_toml(write(jerk=[-1.0] * 6))


# --- the generator -------------------------------------------------------------------------

def test_generated_urdf_equals_committed_file():
    generator = _load_generator()
    assert generator.build_urdf() == DEFAULT_URDF.read_text(), (
        "configs/robots/ur5e.urdf is stale: run python tools/gen_ur5e_urdf.py")


def test_generator_dh_table_is_urs():
    generator = _load_generator()
    assert generator.DH_D == UR5E_D
    assert generator.DH_A == UR5E_A
    assert generator.DH_ALPHA == UR5E_ALPHA
    assert tuple(generator.JOINTS) == UR_JOINT_NAMES


# --- capsules and self-collision pairs -----------------------------------------------------

def _capsule_file() -> list[dict]:
    return tomllib.loads((REPO / "configs" / "robots" / "ur5e_capsules.toml").read_text())["capsules"]


def test_capsules_parsed(arm):
    caps = arm.capsules
    table = _capsule_file()
    assert len(caps) == len(table) >= 14  # several per link: housings, stubs, tubes
    names = [c.name for c in caps]
    assert len(set(names)) == len(names)
    links = ["base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
             "wrist_2_link", "wrist_3_link"]
    for c in caps:
        assert c.link in links and c.joint == links.index(c.link)
        assert c.name.startswith(c.link.removesuffix("_link") + ".")
        assert c.radius > 0 and c.length >= 0
        frame = c.local_frame
        np.testing.assert_allclose(frame[:3, :3].T @ frame[:3, :3], np.eye(3), atol=1e-12)
        assert np.linalg.det(frame[:3, :3]) == pytest.approx(1.0)
        # The capsule frame's z axis runs from p0 to p1 and its origin is the midpoint.
        np.testing.assert_allclose(frame[:3, 3] + frame[:3, 2] * c.length / 2, c.p1, atol=1e-12)
        np.testing.assert_allclose(frame[:3, 3] - frame[:3, 2] * c.length / 2, c.p0, atol=1e-12)
    assert {c.link for c in caps} == set(links)  # every link has capsules
    np.testing.assert_array_equal(arm.base_capsules, [i for i, c in enumerate(caps) if c.joint == 0])
    np.testing.assert_array_equal(arm.moving_capsules, [i for i, c in enumerate(caps) if c.joint > 0])


def test_capsules_match_the_fitted_file(arm):
    # The URDF stores centre + rpy + length; parsing must give back the fitted end points (up to
    # the URDF's rounding), with the right radius and link.
    by_name = {c.name: c for c in arm.capsules}
    for entry in _capsule_file():
        cap = by_name[entry["name"]]
        assert cap.link == entry["link"]
        assert cap.radius == pytest.approx(entry["radius"], abs=1e-9)
        # a zero-length capsule (a sphere) has no direction to keep: compare its centre
        np.testing.assert_allclose((cap.p0 + cap.p1) / 2, (np.add(entry["p0"], entry["p1"])) / 2, atol=5e-6)
        if cap.length > 1e-6:
            np.testing.assert_allclose(cap.p0, entry["p0"], atol=5e-6)
            np.testing.assert_allclose(cap.p1, entry["p1"], atol=5e-6)


def test_urdf_visuals_are_the_cad_meshes():
    root = ET.fromstring(DEFAULT_URDF.read_text())
    files = [m.get("filename") for m in root.iter("mesh")]
    assert len(files) >= 7
    for f in files:
        assert (DEFAULT_URDF.parent / f).is_file(), f
    assert (DEFAULT_URDF.parent / "meshes" / "ur5e" / "LICENSE").is_file()
    # every visual has a colour; collision elements are capsules only
    for link in root.findall("link"):
        for v in link.findall("visual"):
            assert v.find("geometry/mesh") is not None and v.find("material/color") is not None
        for c in link.findall("collision"):
            assert c.find("geometry/capsule") is not None


def test_self_pairs_exclude_same_adjacent_and_disabled(arm):
    caps = arm.capsules
    names = [c.name for c in caps]
    pairs = {frozenset((names[i], names[j])) for i, j in arm.self_pairs}
    assert len(pairs) == len(arm.self_pairs)  # no duplicates
    assert all(i < j for i, j in arm.self_pairs)
    data = tomllib.loads(DEFAULT_COLLISION.read_text())
    entries = data["disabled_pairs"]
    disabled = {frozenset((e["a"], e["b"])) for e in entries}
    assert all(e["reason"].split(":")[0] in ("always", "fixed", "fixed (meshes)", "never") for e in entries)
    # pairs that never come within the default clearance + 5 mm are not checked either
    apart = {frozenset((e["a"], e["b"])) for e in data.get("apart_pairs", []) if e["min"] >= 0.015}
    disabled |= apart
    for i, j in arm.self_pairs:
        assert abs(caps[i].joint - caps[j].joint) > 1, (names[i], names[j])
        assert frozenset((names[i], names[j])) not in disabled
    # Every other pair is checked: the complement is exactly same/adjacent links + disabled.
    for i in range(len(caps)):
        for j in range(i + 1, len(caps)):
            key = frozenset((names[i], names[j]))
            excluded = abs(caps[i].joint - caps[j].joint) <= 1 or key in disabled
            assert (key in pairs) != excluded, (names[i], names[j])
    # the pairs that collide in practice are checked
    for a, b in (("forearm.forearm_tube", "wrist_3.flange"), ("base.base_body", "wrist_2.wrist_3_housing"),
                 ("shoulder.pan_housing", "wrist_3.flange"),
                 ("upper_arm.upper_arm_tube", "wrist_2.wrist_3_housing")):
        assert frozenset((a, b)) in pairs, (a, b)


def test_disabled_pairs_are_what_the_derivation_finds():
    """The committed list is what tools/derive_disabled_pairs.py derives (fewer samples here:
    the "never" and "fixed" verdicts hold on any subset of the committed evidence)."""
    spec = importlib.util.spec_from_file_location("derive", REPO / "tools" / "derive_disabled_pairs.py")
    derive = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(derive)
    bare = load_arm_model(DEFAULT_URDF, None)
    found, warnings, _ = derive.derive(bare, 4000, 1)
    entries = tomllib.loads(DEFAULT_COLLISION.read_text())["disabled_pairs"]
    # the pairs disabled from the CAD meshes are tested in tests/test_cad_geometry.py
    committed = {frozenset((e["a"], e["b"])) for e in entries if not e["reason"].startswith("fixed (meshes)")}
    assert committed <= {frozenset((e["a"], e["b"])) for e in found}
    assert not warnings


def test_apart_pairs_are_checked_when_the_clearance_needs_them(arm):
    """A pair never closer than d is skipped at clearance c only when d >= c + 5 mm."""
    data = tomllib.loads(DEFAULT_COLLISION.read_text())
    names = [c.name for c in arm.capsules]
    entry = min(data["apart_pairs"], key=lambda e: -e["min"])
    key = frozenset((entry["a"], entry["b"]))

    def checked(model):
        return key in {frozenset((names[i], names[j])) for i, j in model.self_pairs}

    assert not checked(arm.for_clearance(entry["min"] - 0.006))
    assert checked(arm.for_clearance(entry["min"] - 0.004))
    assert checked(arm.for_clearance(0.2))


def test_unknown_disabled_pair_is_rejected(tmp_path):
    bad = tmp_path / "collision.toml"
    bad.write_text('[[disabled_pairs]]\na = "base.base_body"\nb = "no_such_capsule"\n')
    with pytest.raises(ValueError, match="no_such_capsule"):
        load_arm_model(DEFAULT_URDF, bad)
