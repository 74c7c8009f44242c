"""planner.kinematics (batched FK and point Jacobians) against pinocchio."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from planner.kinematics import forward_kinematics, point_jacobian_dot, transform_points
from planner.robot import base_transform


def _random_q(arm, rng, shape=()) -> np.ndarray:
    lim = arm.limits
    return rng.uniform(lim.position_lower, lim.position_upper, size=tuple(shape) + (6,))


def _random_base(rng) -> np.ndarray:
    return np.array([*rng.uniform(-1.5, 1.5, 2), rng.uniform(0.0, 0.8), rng.uniform(-np.pi, np.pi)])


def _world_model(arm, base: np.ndarray) -> pin.Model:
    """A copy of the arm's pinocchio model standing at ``base`` (first joint placement moved)."""
    model = pin.Model(arm.pin_model)
    model.jointPlacements[1] = pin.SE3(base_transform(base)) * model.jointPlacements[1]
    return model


def test_base_transform():
    pose = base_transform([0.3, -0.2, 0.5, np.pi / 2])
    np.testing.assert_allclose(pose[:3, 3], [0.3, -0.2, 0.5])
    np.testing.assert_allclose(pose[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(pose[:3, :3] @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(pose[3], [0, 0, 0, 1])


def test_link_poses_match_pinocchio(arm, rng):
    for _ in range(40):
        base = _random_base(rng)
        q = _random_q(arm, rng)
        frames = forward_kinematics(arm, base_transform(base), q)
        assert frames.poses.shape == (7, 4, 4)
        # pinocchio, arm at the origin, base applied afterwards
        data = arm.pin_model.createData()
        pin.forwardKinematics(arm.pin_model, data, q)
        world = base_transform(base)
        np.testing.assert_allclose(frames.poses[0], world, atol=1e-12)
        for k in range(1, 7):
            np.testing.assert_allclose(frames.poses[k], world @ data.oMi[k].homogeneous,
                                       atol=1e-12, rtol=0)
        # pinocchio with the base inside the model gives the same frames
        model = _world_model(arm, base)
        data = model.createData()
        pin.forwardKinematics(model, data, q)
        for k in range(1, 7):
            np.testing.assert_allclose(frames.poses[k], data.oMi[k].homogeneous, atol=1e-12, rtol=0)
            np.testing.assert_allclose(frames.axes[k - 1], data.oMi[k].rotation[:, 2], atol=1e-12)
            np.testing.assert_allclose(frames.origins[k - 1], data.oMi[k].translation, atol=1e-12)


def test_flange_from_link_poses_matches_pinocchio(arm, rng):
    model = arm.pin_model
    data = model.createData()
    fid = model.getFrameId("flange")
    for _ in range(20):
        q = _random_q(arm, rng)
        frames = forward_kinematics(arm, np.eye(4), q)
        pin.framesForwardKinematics(model, data, q)
        np.testing.assert_allclose(frames.poses[6] @ arm.flange_placement, data.oMf[fid].homogeneous,
                                   atol=1e-12)


def test_batched_fk_equals_one_at_a_time(arm, rng):
    # The collision model calls FK with q (M, N, 6) and bases (N, 4, 4).
    bases = np.array([base_transform(_random_base(rng)) for _ in range(3)])
    q = _random_q(arm, rng, (5, 3))
    batched = forward_kinematics(arm, bases, q).poses
    assert batched.shape == (5, 3, 7, 4, 4)
    for m in range(5):
        for n in range(3):
            single = forward_kinematics(arm, bases[n], q[m, n]).poses
            np.testing.assert_allclose(batched[m, n], single, atol=1e-14, rtol=0)


def test_transform_points(rng):
    poses = np.array([base_transform(_random_base(rng)) for _ in range(4)])
    pts = rng.normal(size=(4, 3))
    expected = np.array([(p @ np.append(x, 1.0))[:3] for p, x in zip(poses, pts)])
    np.testing.assert_allclose(transform_points(poses, pts), expected, atol=1e-14)


def _pinocchio_point_jacobians(arm, base, q, points):
    """Linear Jacobians (world frame) of points fixed to links, via frames added to a model copy.

    ``points``: list of (joint index 0..6, offset in that joint's frame (3,)).
    """
    model = _world_model(arm, base)
    ids = []
    for n, (joint, offset) in enumerate(points):
        placement = pin.SE3(np.eye(3), np.asarray(offset, float))
        if joint == 0:  # the universe: the model's base placement lives in joint 1's placement
            placement = pin.SE3(base_transform(base)) * placement
        frame = pin.Frame(f"probe_{n}", joint, placement, pin.FrameType.OP_FRAME)
        ids.append(model.addFrame(frame))
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    out = []
    for fid in ids:
        jac = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        out.append((data.oMf[fid].translation.copy(), jac[:3].copy()))
    return out


def test_point_jacobian_matches_pinocchio(arm, rng):
    checked_fixed = 0
    for _ in range(15):
        base = _random_base(rng)
        q = _random_q(arm, rng)
        frames = forward_kinematics(arm, base_transform(base), q)
        points = [(int(j), rng.normal(scale=0.2, size=3)) for j in range(7) for _ in range(3)]
        reference = _pinocchio_point_jacobians(arm, base, q, points)
        for (joint, offset), (p_world, j_lin) in zip(points, reference):
            p = transform_points(frames.poses[joint], offset)
            np.testing.assert_allclose(p, p_world, atol=1e-12)
            for _ in range(3):
                direction = rng.normal(size=3)
                ours = point_jacobian_dot(frames.axes, frames.origins, np.array(joint), p, direction)
                assert ours.shape == (6,)
                np.testing.assert_allclose(ours, direction @ j_lin, atol=1e-11, rtol=0)
            if joint == 0:
                checked_fixed += 1
                np.testing.assert_array_equal(
                    point_jacobian_dot(frames.axes, frames.origins, np.array(0), p, direction), 0.0)
    assert checked_fixed > 0


def test_point_jacobian_batched(arm, rng):
    # Batch dims as the collision code uses them: (M, N, K) points against (M, N, 1, 6, 3) axes.
    bases = np.array([base_transform(_random_base(rng)) for _ in range(2)])
    q = _random_q(arm, rng, (3, 2))
    frames = forward_kinematics(arm, bases, q)
    joints = rng.integers(0, 7, size=5)
    offsets = rng.normal(scale=0.2, size=(5, 3))
    points = transform_points(frames.poses[:, :, joints], offsets)  # (3, 2, 5, 3)
    dirs = rng.normal(size=(3, 2, 5, 3))
    batched = point_jacobian_dot(frames.axes[:, :, None], frames.origins[:, :, None], joints,
                                 points, dirs)
    assert batched.shape == (3, 2, 5, 6)
    for m in range(3):
        for n in range(2):
            for k in range(5):
                single = point_jacobian_dot(frames.axes[m, n], frames.origins[m, n],
                                            np.array(joints[k]), points[m, n, k], dirs[m, n, k])
                np.testing.assert_allclose(batched[m, n, k], single, atol=1e-15)


def test_point_rates_at_gathers_like_point_rates(arm, rng):
    """The compiled pass the cost's gradients use: each entry's rates from its configuration's
    and arm's frames, equal to point_rates on the gathered axes and moments."""
    from planner.kinematics import cross, point_rates, point_rates_at

    bases = np.array([base_transform(_random_base(rng)) for _ in range(3)])
    q = _random_q(arm, rng, (4, 3))
    frames = forward_kinematics(arm, bases, q)
    moments = cross(frames.axes, frames.origins)  # (4, 3, 6, 3)
    E = 40
    sample, which, joint = rng.integers(0, 4, E), rng.integers(0, 3, E), rng.integers(0, 7, E)
    points, dirs = rng.normal(size=(E, 3)), rng.normal(size=(E, 3))
    got = point_rates_at(frames.poses, np.ascontiguousarray(moments), sample, which, joint, points, dirs)
    want = point_rates(frames.axes[sample, which], moments[sample, which], joint, points, dirs)
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.all(got[joint == 0] == 0) and np.all(got[np.arange(6)[None] >= joint[:, None]] == 0)


@pytest.mark.parametrize("joint", [1, 3, 6])
def test_point_jacobian_matches_finite_differences(arm, rng, joint):
    # Independent of pinocchio: move the joints, watch the point.
    base = base_transform(_random_base(rng))
    q = _random_q(arm, rng)
    offset = rng.normal(scale=0.3, size=3)
    direction = rng.normal(size=3)
    frames = forward_kinematics(arm, base, q)
    p = transform_points(frames.poses[joint], offset)
    ours = point_jacobian_dot(frames.axes, frames.origins, np.array(joint), p, direction)
    h = 1e-6
    fd = np.empty(6)
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        plus = transform_points(forward_kinematics(arm, base, q + dq).poses[joint], offset)
        minus = transform_points(forward_kinematics(arm, base, q - dq).poses[joint], offset)
        fd[j] = direction @ (plus - minus) / (2 * h)
    np.testing.assert_allclose(ours, fd, atol=1e-8)
    assert np.all(ours[joint:] == 0.0)
