"""Adapters in process: the PyBullet cell (tracking, contacts, obstacles, watchdog, limits), the
common state machine, and the UR RTDE adapter against the FAKE RTDE interfaces.

The PyBullet cell runs on its own simulated clock here (stepped as fast as it goes), so every
timing (watchdog 50 ms) is exact and independent of the machine's load.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from hw_adapters.base import AdapterConfig, Watchdog, check_command
from hw_adapters.cellspec import ArmSetup, load_setup
from hw_adapters.loop_stalls import LoopStalls
from hw_adapters.protocol import (
    AdapterStatus,
    ControlCode,
    ControlRequest,
    DropReason,
    FaultCode,
    JointCommand,
    RuntimeState,
    SafetyMode,
    StateFlags,
)
from hw_adapters.pybullet_cell import PyBulletCell
from planner.problem import Obstacle
from planner.robot import load_arm_model
from tests.fakes import fake_rtde
from tests.fakes.fake_rtde import FakeRTDEControlInterface, FakeRTDEReceiveInterface, fake_robot

CELL = "configs/cells/dual_ur5e.toml"
CROSS = "configs/problems/dual_ur5e_cross.toml"
PERIOD = 0.002
HOME = np.array([0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0])


def quintic(q0, q1, T):
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    d = q1 - q0

    def f(t):
        s = min(max(t / T, 0.0), 1.0)
        a = 10 * s**3 - 15 * s**4 + 6 * s**5
        da = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
        dda = (60 * s - 180 * s**2 + 120 * s**3) / T**2
        return q0 + a * d, da * d, dda * d
    return f


def stream(cell, arms_traj: dict, duration: float, seq0: int = 1, stop_on_fault: bool = False):
    """Send every arm its trajectory sample each control cycle; returns per-cycle max errors."""
    errors = {arm: [] for arm in arms_traj}
    n = int(round(duration / PERIOD))
    for k in range(n):
        t = k * PERIOD
        for arm, traj in arms_traj.items():
            q, qd, qdd = traj(t)
            cell.adapter(arm).send_command(JointCommand(arm, seq0 + k, cell.clock(), q, qd, qdd))
        cell.run_cycle()
        for arm, traj in arms_traj.items():
            measured = np.array(cell.adapter(arm).read_state().q)
            errors[arm].append(float(np.max(np.abs(measured - traj(t + PERIOD)[0]))))
        if stop_on_fault and any(cell.adapter(a).status == AdapterStatus.FAULT for a in arms_traj):
            break
    return errors


def run(cell, seconds: float) -> None:
    for _ in range(int(round(seconds / PERIOD))):
        cell.run_cycle()


@pytest.fixture
def dual():
    with PyBulletCell.from_setup(load_setup(CELL)) as cell:
        yield cell


@pytest.fixture
def single():
    with PyBulletCell([ArmSetup("a0", (0.0, 0.0, 0.0, 0.0), tuple(HOME))]) as cell:
        yield cell


# ---------------------------------------------------------------------------------------------
# PyBullet cell

def test_world_is_built(dual):
    assert set(dual.arms) == {"a0", "a1"}
    assert dual.floor_id is not None and dual.substeps == 2 and dual.physics_rate_hz == 1000
    for name, base in (("a0", (-0.4, 0.0, 0.0)), ("a1", (0.4, 0.0, 0.0))):
        import pybullet as p

        body = dual.adapter(name).body
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=dual.client)  # of the COM
        com = p.getDynamicsInfo(body, -1, physicsClientId=dual.client)[3]  # in the base frame
        R = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        assert np.allclose(np.array(pos) - R @ np.array(com), base)
        report = dual.adapter(name).read_state()
        assert report.status == AdapterStatus.IDLE and np.allclose(report.q, HOME)
        assert report.flags & StateFlags.SIMULATED
    run(dual, 0.5)  # standing still: no contact, no drift
    for a in dual.adapters():
        r = a.read_state()
        assert r.status == AdapterStatus.IDLE and r.at_rest, r.message
        assert np.max(np.abs(np.array(r.q) - HOME)) < 1e-4


def test_tracks_a_smooth_trajectory(dual):
    q0 = HOME.copy()
    q1 = q0 + np.array([1.0, 0.5, -0.8, 0.7, 1.0, 1.0])
    traj = quintic(q0, q1, 1.1)  # peak 1.7 rad/s and 4.8 rad/s^2 (limits: pi, 5)
    errors = stream(dual, {"a0": traj}, 2.0)["a0"]
    a0 = dual.adapter("a0")
    assert a0.status == AdapterStatus.OK
    assert max(errors) < 0.01, f"tracking error {max(errors):.4f} rad"
    a0.control(ControlRequest("a0", 1, dual.clock(), ControlCode.HOLD))
    run(dual, 0.1)
    r = a0.read_state()
    assert r.status == AdapterStatus.IDLE and r.at_rest and not r.flags & StateFlags.WATCHDOG_ARMED
    assert np.max(np.abs(np.array(r.q) - q1)) < 1e-3
    assert r.accepted == 1000 and r.dropped == 0 and r.rejected == 0
    assert np.max(np.abs(np.array(dual.adapter("a1").read_state().q) - HOME)) < 1e-4
    print(f"\nPyBullet tracking: max error {max(errors) * 1e3:.2f} mrad at up to 1.7 rad/s; "
          f"physics capacity {dual.physics_capacity_hz:.0f} steps/s (2 arms, needs 1000)")
    assert dual.physics_capacity_hz > 1000  # faster than real time at 1 kHz


def test_contact_between_arms_is_a_fault():
    setup = load_setup(CELL, CROSS)  # moved straight, the grippers collide halfway
    with PyBulletCell.from_setup(setup) as cell:
        goal = np.array([3.942, -1.9, 1.9, -1.571, -1.571, 0.0])
        trajs = {a.name: quintic(a.start, goal, 2.5) for a in setup.arms}
        stream(cell, trajs, 2.5, stop_on_fault=True)
        for a in cell.adapters():
            r = a.read_state()
            assert r.status == AdapterStatus.FAULT and r.fault == FaultCode.CONTACT
            assert "a0:" in r.message and "a1:" in r.message
        assert cell.contacts and set(cell.contacts[0].arms) == {"a0", "a1"}
        run(cell, 0.5)  # both brake to rest
        for a in cell.adapters():
            r = a.read_state()
            assert r.status == AdapterStatus.FAULT and r.at_rest
            # a fault is never resumed: commands are refused until a reset
            res = a.send_command(JointCommand(a.arm, 10_000, cell.clock(), r.q))
            assert not res.accepted and res.reason == DropReason.NOT_ACCEPTING


def test_obstacles_loaded_and_contact_reported():
    import pybullet as p

    obstacles = (Obstacle("box", np.array([0.5, 0.5, 0.3]), size=np.array([0.1, 0.2, 0.3])),
                 Obstacle("sphere", np.array([-0.5, 0.5, 0.4]), radius=0.07),
                 Obstacle("cylinder", np.array([0.0, -0.6, 0.4]), radius=0.05, length=0.4))
    with PyBulletCell([ArmSetup("a0", (0.0, 0.0, 0.0, 0.0), tuple(HOME))], obstacles) as cell:
        assert len(cell.obstacle_ids) == 3
        for ob, body in zip(obstacles, cell.obstacle_ids):
            pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=cell.client)
            assert np.allclose(pos, ob.center)
        lo, hi = p.getAABB(cell.obstacle_ids[0], physicsClientId=cell.client)
        assert np.allclose(np.array(hi) - np.array(lo), [0.1, 0.2, 0.3], atol=0.01)
        lo, hi = p.getAABB(cell.obstacle_ids[2], physicsClientId=cell.client)
        assert np.allclose(np.array(hi) - np.array(lo), [0.1, 0.1, 0.4], atol=0.01)
        run(cell, 0.2)
        assert cell.adapter("a0").status == AdapterStatus.IDLE  # nothing touched yet
    # the tool of an arm in the home pose sits at about (0, -0.23, 1.08): put a sphere there
    model = load_arm_model()
    assert model is not None
    sphere = (Obstacle("sphere", np.array([0.0, -0.19, 1.05]), radius=0.05),)
    with PyBulletCell([ArmSetup("a0", (0.0, 0.0, 0.0, 0.0), tuple(HOME))], sphere) as cell:
        run(cell, 0.02)
        r = cell.adapter("a0").read_state()
        assert r.fault == FaultCode.CONTACT and "obstacle[0]:sphere" in r.message, r.message


def test_floor_and_self_contact(single):
    a0 = single.adapter("a0")
    # upper arm horizontal, forearm folded down through the floor
    single.reset_arm("a0", [0.0, 0.0, 1.7, 0.0, 0.0, 0.0])
    run(single, 0.02)
    assert a0.fault == FaultCode.CONTACT and "floor" in a0.fault_message, a0.fault_message
    run(single, 0.1)
    single.reset_arm("a0", HOME)  # clears the fault: IDLE at home
    assert a0.status == AdapterStatus.IDLE
    run(single, 0.05)
    assert a0.status == AdapterStatus.IDLE
    # elbow folded onto the upper arm: contact between links of the same arm
    single.reset_arm("a0", [0.0, -math.pi / 2, 3.0, 0.0, 0.0, 0.0])
    run(single, 0.02)
    assert a0.fault == FaultCode.CONTACT
    assert a0.fault_message.count("a0:") == 2 and "floor" not in a0.fault_message, a0.fault_message


def test_reset_to_a_configuration(single):
    q = np.array([0.3, -1.2, 1.1, -1.4, -1.5, 0.2])
    single.reset_arm("a0", q)
    run(single, 0.2)
    r = single.adapter("a0").read_state()
    assert r.status == AdapterStatus.IDLE and np.max(np.abs(np.array(r.q) - q)) < 1e-4
    with pytest.raises(ValueError):
        single.reset_arm("a0", [0, 0, 4.0, 0, 0, 0])  # elbow beyond pi
    single.adapter("a0").send_command(JointCommand("a0", 1, single.clock(), q))
    with pytest.raises(RuntimeError):
        single.reset_arm("a0", HOME)  # not while streaming


def test_watchdog_stops_and_faults_after_50_ms(single):
    a0 = single.adapter("a0")
    q1 = HOME + np.array([1.0, 0, 0, 0, 0, 0])
    traj = quintic(HOME, q1, 1.2)
    stream(single, {"a0": traj}, 0.5)  # mid-motion, ~1.5 rad/s on joint 0
    last_cmd_ns = a0._cmd_recv_ns
    v_before = abs(a0.read_state().qd[0])
    assert v_before > 1.0
    fault_at = None
    for _ in range(200):
        t_update = single.clock()  # the cycle's update runs at this time
        single.run_cycle()
        r = a0.read_state()
        if r.status == AdapterStatus.FAULT and fault_at is None:
            fault_at = (t_update - last_cmd_ns) / 1e6
        if fault_at is not None and r.at_rest:
            break
    assert r.fault == FaultCode.WATCHDOG and "watchdog" in r.message
    assert 50.0 < fault_at <= 50.0 + PERIOD * 1e3 + 1e-6, fault_at  # first cycle past 50 ms
    stop_time = (single.clock() - last_cmd_ns) / 1e6 - fault_at
    # synchronized stop at 10 rad/s^2 from ~1.5 rad/s: ~0.15 s
    assert r.at_rest and stop_time < 250, stop_time
    print(f"\nwatchdog: fault {fault_at:.1f} ms after the last command, at rest {stop_time:.0f} ms later "
          f"(from {v_before:.2f} rad/s)")
    # commands refused until reset; reset needs rest; then a new stream must start at the state
    res = a0.send_command(JointCommand("a0", 10_000, single.clock(), r.q))
    assert res.reason == DropReason.NOT_ACCEPTING
    assert a0.control(ControlCode.RESET).accepted and a0.status == AdapterStatus.IDLE
    far = np.array(r.q) + np.array([0.2, 0, 0, 0, 0, 0])
    assert a0.send_command(JointCommand("a0", 1, single.clock(), far)).reason == DropReason.DEVIATION
    assert a0.send_command(JointCommand("a0", 1, single.clock(), r.q)).accepted


def test_no_watchdog_fault_when_idle_or_after_hold(single):
    a0 = single.adapter("a0")
    run(single, 0.2)
    assert a0.status == AdapterStatus.IDLE
    stream(single, {"a0": quintic(HOME, HOME + 0.1, 0.4)}, 0.5)
    a0.hold()
    run(single, 0.3)
    assert a0.status == AdapterStatus.IDLE and a0.fault == FaultCode.NONE


def test_out_of_limit_commands_are_rejected_and_never_applied(single):
    a0 = single.adapter("a0")
    limits = a0.limits
    now = single.clock
    q = HOME.copy()

    zero = np.zeros(6)

    def cmd(seq, q=q, qd=zero, qdd=zero):
        return JointCommand("a0", seq, now(), q, qd, qdd)

    assert a0.send_command(cmd(1)).accepted  # a stream at the measured state
    single.run_cycle()
    cases = {
        DropReason.LIMIT_POSITION: cmd(2, q=np.r_[q[:2], [limits.position_upper[2] + 0.01], q[3:]]),
        DropReason.LIMIT_VELOCITY: cmd(3, qd=np.r_[[limits.velocity[0] * 1.05], np.zeros(5)]),
        DropReason.LIMIT_ACCELERATION: cmd(4, qdd=np.r_[np.zeros(5), [-limits.acceleration[5] * 1.5]]),
        DropReason.DEVIATION: cmd(5, q=q + np.r_[[0.05], np.zeros(5)]),  # a 50 mrad jump in 2 ms
        DropReason.STALE: cmd(1),
        DropReason.WRONG_ARM: JointCommand("a1", 6, now(), q),
    }
    for reason, c in cases.items():
        res = a0.send_command(c)
        assert not res.accepted and res.reason == reason, (reason, res)
        single.run_cycle()
        sp_q, sp_qd = a0.setpoint
        assert np.allclose(sp_q, q, atol=1e-9) and np.allclose(sp_qd, 0)  # never applied
        assert a0.read_state().message.startswith(f"rejected {reason.name.lower()}")
    for reason in cases:
        assert a0.stats.count(reason) == 1
    r = a0.read_state()
    assert r.accepted == 1 and r.rejected == len(cases) and r.dropped == 0
    assert check_command(cmd(9, qd=np.full(6, limits.velocity[0] * 1.005)), limits) is None  # 1 % slack
    # the rejected stream is still watched: no valid command for 50 ms -> fault
    run(single, 0.06)
    assert a0.fault == FaultCode.WATCHDOG


def test_stop_and_reset(single):
    a0 = single.adapter("a0")
    stream(single, {"a0": quintic(HOME, HOME + 0.5, 0.8)}, 0.4)
    assert a0.status == AdapterStatus.OK
    a0.stop("test")
    assert a0.status == AdapterStatus.STOPPING
    assert a0.reset() == "still stopping"
    run(single, 0.3)
    r = a0.read_state()
    assert r.status == AdapterStatus.STOPPED and r.at_rest and r.message == "test"
    assert a0.send_command(JointCommand("a0", 99, single.clock(), r.q)).reason == DropReason.NOT_ACCEPTING
    assert a0.reset() is None and a0.status == AdapterStatus.IDLE


def make_stub(values):
    """A minimal hardware for the base class: perfect tracking, optional bad readings."""
    from hw_adapters.base import Adapter

    class Stub(Adapter):
        def _hw_connect(self):
            self.q = HOME.copy()

        def _hw_disconnect(self):
            pass

        def _hw_measure(self):
            if values:
                return values.pop(0)
            return self.q, np.zeros(6)

        def _hw_servo(self, q, qd, qdd):
            self.q = np.array(q)
    return Stub("a0", clock=lambda: 0)


def test_bad_measurement_is_a_fault_not_a_crash():
    readings = []
    stub = make_stub(readings)
    stub.connect()
    stub.update()
    assert stub.status == AdapterStatus.IDLE
    readings.append((np.full(6, np.nan), np.zeros(6)))
    stub.update()
    r = stub.read_state()  # still a valid report, with the last good values
    assert r.status == AdapterStatus.FAULT and r.fault == FaultCode.INTERNAL
    assert np.allclose(r.q, HOME)


def test_watchdog_unit():
    t = [0]
    w = Watchdog(50, clock=lambda: t[0])
    assert not w.armed and not w.expired()
    w.kick()
    t[0] = 50_000_000
    assert not w.expired()
    t[0] = 50_000_001
    assert w.expired()
    w.disarm()
    assert not w.expired()
    with pytest.raises(ValueError):
        Watchdog(0)
    with pytest.raises(ValueError):
        AdapterConfig(watchdog_ms=-1)


def test_watchdog_counts_the_loops_running_time_not_its_own_stalls():
    """A loop cycling at 500 Hz fires 50 ms after the last command; a 150 ms stall of the loop
    itself (its host not scheduling it) is not the sender's silence: the command sent meanwhile
    lands at the next cycle and nothing fires; a sender that stays silent is found after 50 ms
    of the loop's running time."""
    period = 2_000_000
    t = [0]
    stalls = LoopStalls(5 * period)
    w = Watchdog(50, clock=lambda: t[0], stalls=stalls)

    def run_until(end_ns):
        while t[0] < end_ns:
            t[0] += period
            stalls.cycle(t[0])
            if w.expired():
                return t[0]
        return None

    stalls.cycle(t[0])
    w.kick()
    assert run_until(40_000_000) is None
    t[0] += 150_000_000  # the loop's stall
    stalls.cycle(t[0])
    assert not w.expired()
    assert stalls.worst_ns == 150_000_000 and stalls.total_ns == 140_000_000
    w.kick(t[0] - 1_000_000)  # the command the executor sent meanwhile, stamped on receipt
    assert run_until(t[0] + 30_000_000) is None
    kicked = t[0]
    w.kick()
    fired = run_until(kicked + 200_000_000)
    assert fired is not None and 50_000_000 < fired - kicked <= 52_000_000
    # silent through a stall: the stall does not count, the running time before and after does
    t[0] += 10 * period
    w.kick()
    assert run_until(t[0] + 30_000_000) is None
    t[0] += 100_000_000
    stalls.cycle(t[0])
    assert not w.expired()
    fired = run_until(t[0] + 100_000_000)
    assert fired is not None and w.elapsed_ns() > w.timeout_ns
    with pytest.raises(ValueError):
        LoopStalls(0)


# ---------------------------------------------------------------------------------------------
# UR RTDE adapter against the fakes

@pytest.fixture
def ur(request):
    from hw_adapters.ur_rtde_adapter import URRTDEAdapter

    fake_rtde.forget_robots()
    clock = [1_000_000_000]
    host = f"fake-ur-{request.node.name}"
    robot = fake_robot(host)

    def make(**kw):
        adapter = URRTDEAdapter("a0", host, control_cls=FakeRTDEControlInterface,
                                receive_cls=FakeRTDEReceiveInterface, clock=lambda: clock[0], **kw)
        adapter.connect()
        return adapter

    def tick(adapter, n=1):
        for _ in range(n):
            clock[0] += 2_000_000
            adapter.update()
    yield make, tick, robot, clock
    fake_rtde.forget_robots()


def ur_stream(adapter, tick, clock, traj, n, seq0=1):
    for k in range(n):
        q, qd, qdd = traj((seq0 - 1 + k) * PERIOD)
        res = adapter.send_command(JointCommand("a0", seq0 + k, clock[0], q, qd, qdd))
        tick(adapter)
        if not res.accepted:
            return res
    return None


def test_ur_servoj_uses_the_configured_lookahead_and_gain(ur):
    make, tick, robot, clock = ur
    adapter = make(lookahead_time=0.05, gain=500)
    assert robot.calls_of("setWatchdog") == [("setWatchdog", 10.0)]
    q0 = np.array(robot.q)
    traj = quintic(q0, q0 + 0.2, 0.5)
    assert ur_stream(adapter, tick, clock, traj, 300) is None
    calls = robot.calls_of("servoJ")
    assert len(calls) == 300
    for _name, _q, _speed, _acc, t, lookahead, gain in calls:
        assert (t, lookahead, gain) == (0.002, 0.05, 500.0)
    assert np.allclose(calls[-1][1], q0 + 0.2)
    r = adapter.read_state()
    assert r.status == AdapterStatus.OK and np.max(np.abs(np.array(r.q) - (q0 + 0.2))) < 0.01
    assert not r.flags & StateFlags.SIMULATED


def test_ur_defaults_and_argument_checks(ur):
    from hw_adapters.ur_rtde_adapter import URRTDEAdapter

    make, tick, robot, clock = ur
    adapter = make()
    adapter.send_command(JointCommand("a0", 1, clock[0], robot.q))
    tick(adapter)
    assert robot.calls_of("servoJ")[-1][4:] == (0.002, 0.1, 300.0)
    with pytest.raises(ValueError):
        URRTDEAdapter("a0", "h", lookahead_time=0.5)
    with pytest.raises(ValueError):
        URRTDEAdapter("a0", "h", gain=50)


def test_ur_protective_stop_aborts_and_never_resumes(ur):
    make, tick, robot, clock = ur
    adapter = make()
    q0 = np.array(robot.q)
    traj = quintic(q0, q0 + 0.5, 1.0)
    ur_stream(adapter, tick, clock, traj, 100)
    n_servo = len(robot.calls_of("servoJ"))
    robot.trigger_protective_stop()
    res = ur_stream(adapter, tick, clock, traj, 50, seq0=101)  # the executor keeps streaming
    assert res is not None and res.reason == DropReason.NOT_ACCEPTING
    for k in range(20):  # and keeps trying
        adapter.send_command(JointCommand("a0", 1000 + k, clock[0], traj(0.3)[0]))
        tick(adapter)
    r = adapter.read_state()
    assert r.status == AdapterStatus.FAULT and r.fault == FaultCode.PROTECTIVE_STOP
    assert len(robot.calls_of("servoJ")) == n_servo  # not a single servoJ after the stop
    assert adapter.reset() is not None  # still protective stopped on the robot
    robot.unlock()  # cleared on the pendant; the control script is not running any more
    assert adapter.reset() is None and adapter.status == AdapterStatus.IDLE
    assert robot.calls_of("reuploadScript")
    # a new stream starts at the measured state, not where the old motion was going
    assert adapter.send_command(JointCommand("a0", 1, clock[0], traj(1.0)[0])).reason == DropReason.DEVIATION
    assert adapter.send_command(JointCommand("a0", 1, clock[0], robot.q)).accepted


def test_ur_emergency_stop_and_lost_connection(ur):
    make, tick, robot, clock = ur
    adapter = make()
    adapter.send_command(JointCommand("a0", 1, clock[0], robot.q))
    tick(adapter)
    robot.trigger_emergency_stop()
    tick(adapter)
    assert adapter.fault == FaultCode.EMERGENCY_STOP
    robot.unlock()
    adapter.reset()
    robot.drop_connection()
    tick(adapter)
    assert adapter.fault == FaultCode.DISCONNECTED


def test_ur_connect_to_a_stopped_robot_is_a_fault(ur):
    make, tick, robot, clock = ur
    robot.trigger_protective_stop()
    adapter = make()
    assert adapter.status == AdapterStatus.FAULT and adapter.fault == FaultCode.PROTECTIVE_STOP


def test_ur_speed_scaling_is_reported(ur):
    make, tick, robot, clock = ur
    adapter = make()
    robot.set_speed_scaling(0.5)
    tick(adapter)
    r = adapter.read_state()
    assert r.speed_scaling == 0.5 and r.flags & StateFlags.SPEED_SCALED and "speed scaling 0.50" in r.message
    robot.set_speed_scaling(1.0)
    tick(adapter)
    assert not adapter.read_state().flags & StateFlags.SPEED_SCALED


def test_ur_watchdog_uses_servostop(ur):
    make, tick, robot, clock = ur
    adapter = make()
    adapter.send_command(JointCommand("a0", 1, clock[0], robot.q))
    tick(adapter, 25)  # 50 ms: not yet
    assert adapter.status == AdapterStatus.OK
    tick(adapter)
    assert adapter.fault == FaultCode.WATCHDOG
    assert robot.calls_of("servoStop")
    n = len(robot.calls_of("servoJ"))
    tick(adapter, 10)
    assert len(robot.calls_of("servoJ")) == n


def test_ur_disconnect_calls_servostop_and_stopscript(ur):
    make, tick, robot, clock = ur
    adapter = make()
    q0 = np.array(robot.q)
    ur_stream(adapter, tick, clock, quintic(q0, q0 + 0.3, 0.5), 50)
    adapter.disconnect()
    names = [c[0] for c in robot.calls]
    assert "servoStop" in names and "stopScript" in names and "disconnect" in names
    assert names.index("stopScript") > names.index("servoStop")
    assert not adapter.connected


def test_ur_missing_library_gives_a_clear_error(monkeypatch):
    from hw_adapters.ur_rtde_adapter import URRTDEAdapter, URRTDEMissing

    monkeypatch.setitem(sys.modules, "rtde_control", None)
    monkeypatch.setitem(sys.modules, "rtde_receive", None)
    adapter = URRTDEAdapter("a0", "192.0.2.1")
    with pytest.raises(URRTDEMissing, match=r"ilqarm\[ur\]"):
        adapter.connect()


# ---------------------------------------------------------------------------------------------
# protocol v2: speed slider, safety mode and runtime state, and every stop cause of a UR

def test_ur_reports_slider_scaling_safety_and_runtime_state(ur):
    make, tick, robot, clock = ur
    adapter = make()
    tick(adapter)
    r = adapter.read_state()
    assert (r.safety_mode, r.runtime_state, r.target_speed_fraction, r.speed_scaling) == (
        SafetyMode.NORMAL, RuntimeState.PLAYING, 1.0, 1.0)
    robot.set_speed_slider(0.3)  # the pendant's slider sets both
    tick(adapter)
    r = adapter.read_state()
    assert r.target_speed_fraction == 0.3 and r.speed_scaling == 0.3 and r.flags & StateFlags.SPEED_SCALED
    robot.set_speed_slider(1.0)
    robot.set_speed_scaling(0.6)  # the controller slows down on its own (e.g. near a limit)
    tick(adapter)
    r = adapter.read_state()
    assert r.target_speed_fraction == 1.0 and r.speed_scaling == 0.6
    assert r.status == AdapterStatus.IDLE and "speed scaling 0.60" in r.message


@pytest.mark.parametrize("mode, fault, text", [
    (3, FaultCode.PROTECTIVE_STOP, "protective stop (safety mode 3)"),
    (4, FaultCode.SAFETY, "RECOVERY (safety mode 4)"),
    (5, FaultCode.SAFETY, "SAFEGUARD_STOP (safety mode 5)"),
    (6, FaultCode.EMERGENCY_STOP, "emergency stop: SYSTEM_EMERGENCY_STOP (safety mode 6)"),
    (7, FaultCode.EMERGENCY_STOP, "emergency stop: ROBOT_EMERGENCY_STOP (safety mode 7)"),
    (8, FaultCode.SAFETY, "VIOLATION (safety mode 8)"),
    (9, FaultCode.SAFETY, "FAULT (safety mode 9)"),
    (12, FaultCode.SAFETY, "AUTOMATIC_MODE_SAFEGUARD_STOP (safety mode 12)"),
    (13, FaultCode.SAFETY, "SYSTEM_THREE_POSITION_ENABLING_STOP (safety mode 13)"),
])
def test_ur_every_safety_mode_is_a_named_fault(ur, mode, fault, text):
    make, tick, robot, clock = ur
    adapter = make()
    adapter.send_command(JointCommand("a0", 1, clock[0], robot.q))
    tick(adapter)
    robot.safety_mode = mode
    tick(adapter)
    r = adapter.read_state()
    assert r.status == AdapterStatus.FAULT and r.fault == fault and r.message == text
    assert r.safety_mode == SafetyMode(mode)


def test_ur_safeguard_stop_then_reset_after_it_is_cleared(ur):
    make, tick, robot, clock = ur
    adapter = make()
    q0 = np.array(robot.q)
    traj = quintic(q0, q0 + 0.3, 0.6)
    ur_stream(adapter, tick, clock, traj, 50)
    n_servo = len(robot.calls_of("servoJ"))
    robot.trigger_safeguard_stop()  # a light curtain: the arm stops, the program pauses
    res = ur_stream(adapter, tick, clock, traj, 20, seq0=51)
    assert res is not None and res.reason == DropReason.NOT_ACCEPTING
    r = adapter.read_state()
    assert r.fault == FaultCode.SAFETY and r.message == "SAFEGUARD_STOP (safety mode 5)"
    assert r.safety_mode == SafetyMode.SAFEGUARD_STOP and r.runtime_state == RuntimeState.PAUSED
    assert len(robot.calls_of("servoJ")) == n_servo
    assert "SAFEGUARD_STOP" in adapter.reset()  # not while the safeguard is open
    robot.unlock()
    assert adapter.reset() is None and adapter.status == AdapterStatus.IDLE
    assert robot.calls_of("reuploadScript")  # the paused program is replaced by a fresh script
    assert adapter.read_state().runtime_state == RuntimeState.PLAYING


def test_ur_paused_program_faults_a_stream_but_not_an_idle_arm(ur):
    make, tick, robot, clock = ur
    adapter = make()
    robot.pause_program()
    tick(adapter, 10)
    r = adapter.read_state()
    assert r.status == AdapterStatus.IDLE and r.runtime_state == RuntimeState.PAUSED
    # a stream on a paused program: FAULT at the first cycle, no servoJ at all
    assert adapter.send_command(JointCommand("a0", 1, clock[0], robot.q)).accepted
    tick(adapter)
    r = adapter.read_state()
    assert r.status == AdapterStatus.FAULT and r.fault == FaultCode.ROBOT_MODE
    assert r.message == "program PAUSED (runtime state 4)"
    assert not robot.calls_of("servoJ")
    assert adapter.reset() is None and adapter.read_state().runtime_state == RuntimeState.PLAYING
    # paused in the middle of a stream
    q0 = np.array(robot.q)
    ur_stream(adapter, tick, clock, quintic(q0, q0 + 0.2, 0.5), 20)
    assert adapter.status == AdapterStatus.OK
    robot.pause_program()
    tick(adapter)
    assert adapter.fault == FaultCode.ROBOT_MODE and adapter.fault_message == "program PAUSED (runtime state 4)"
    # a stopped script (runtime STOPPED) while streaming
    adapter.reset()
    adapter.send_command(JointCommand("a0", 1, clock[0], robot.q))
    tick(adapter)
    robot.program_running = False
    tick(adapter)
    assert adapter.fault_message == "program STOPPED (runtime state 1)"


def test_a_failing_or_wrong_safety_hook_still_gives_a_report():
    stub = make_stub([])
    stub.connect()
    stub.update()
    r = stub.read_state()
    assert (r.safety_mode, r.runtime_state, r.target_speed_fraction) == (SafetyMode.NORMAL, RuntimeState.PLAYING, 1.0)

    def broken():
        raise RuntimeError("driver gone")
    stub._hw_safety = broken
    r = stub.read_state()
    assert (r.safety_mode, r.runtime_state, r.target_speed_fraction) == (
        SafetyMode.UNDEFINED_SAFETY_MODE, RuntimeState.STOPPED, 0.0)
    stub._hw_safety = lambda: (77, 9, 1.2)
    r = stub.read_state()
    assert (r.safety_mode, r.runtime_state, r.target_speed_fraction) == (
        SafetyMode.UNDEFINED_SAFETY_MODE, RuntimeState.STOPPED, 1.0)
    stub._hw_safety = lambda: (2, 4, math.nan)
    r = stub.read_state()
    assert (r.safety_mode, r.runtime_state, r.target_speed_fraction) == (SafetyMode.REDUCED, RuntimeState.PAUSED, 0.0)
