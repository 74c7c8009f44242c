"""The executor against real adapter processes over real Zenoh on 127.0.0.1.

Adapter nodes (PyBullet) run as subprocesses; the executor runs in the test process, or as an
`ilqarm execute` subprocess where the test must freeze it. Every wait is bounded.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hw_adapters import protocol as P
from hw_adapters import zenoh_session as zs
from hw_adapters.protocol import AdapterStatus, FaultCode
from ilqarm_exec.execution.commands import CommandFrames, CommandTable
from ilqarm_exec.execution.executor import CellLink, Executor
from ilqarm_exec.execution.interpolate import PlanInterpolator
from planner.plan import Plan
from tests.support import end_process, wait_for

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "configs" / "problems" / "dual_ur5e_cross.toml"
CELL_FILE = ROOT / "configs" / "cells" / "dual_ur5e.toml"
CELL = "dual_ur5e"
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def start_node(port: int, arms: str | None = None, listen: int | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "hw_adapters.node", "--cell", str(CELL_FILE), "--problem",
           str(PROBLEM), "--connect", zs.loopback_endpoint(port), "--log-level", "WARNING"]
    if arms:
        cmd += ["--arms", arms]
    if listen:
        cmd += ["--listen", zs.loopback_endpoint(listen)]
    return subprocess.Popen(cmd, env=ENV, stdin=subprocess.DEVNULL)


def stop_process(proc: subprocess.Popen) -> None:
    end_process(proc, resume=True)  # a fault test may have SIGSTOPped it


class Recorder:
    """ExecutionObserver that keeps every command (time, phase, arrays)."""

    def __init__(self):
        self.commands = []
        self.events = []

    def on_event(self, event):
        self.events.append(event)

    def on_command(self, t_ns, phase, q, qd, qdd):
        self.commands.append((t_ns, phase, q.copy(), qd.copy()))

    def on_state(self, report, recv_ns):
        pass


@pytest.fixture
def executor_session():
    port = zs.free_port()
    session = zs.open_session(zs.EXECUTOR_CONFIG, port=port)
    yield port, session
    session.close()


def test_executes_plan_to_goal(cross_and_plan, executor_session):
    problem, result = cross_and_plan
    port, session = executor_session
    node = start_node(port)
    try:
        link = CellLink(session, CELL, result.arm_names)
        res = Executor(link, problem.robot.limits).execute(result, goal=result.goal)
        assert res.outcome == "succeeded", res.summary()
        assert max(res.final_error) <= 0.01
        # 5 s at 500 Hz on one clock for both arms (ticks the loop fell behind on are skipped)
        assert res.ticks + res.deadline_misses >= 2400
        assert res.latency_p50_ms > 0  # the adapters echoed the commands they received
        states = link.states()
        for arm in result.arm_names:
            report = states[arm][0]
            assert report.status != AdapterStatus.FAULT  # no contact in simulation
            assert np.max(np.abs(report.qd)) < 0.01
        link.close()
    finally:
        stop_process(node)


def test_command_table_and_frames(cross_and_plan, executor_session):
    """The precomputed stream is the interpolation then the final approach, and the patched
    wire templates are byte for byte ``JointCommand.encode``."""
    problem, result = cross_and_plan
    limits = problem.robot.limits
    interp = PlanInterpolator(result, limits, 500.0)
    table = CommandTable(interp, result.goal, limits, result.arm_names)
    period = 1.0 / 500.0
    k = table.approach_start
    assert (k - 1) * period < interp.duration <= k * period  # plan ticks: t < duration
    for i in (0, 1, 250, k - 1):
        q, qd, qdd = interp.sample(i * period)
        assert np.array_equal(table.rows[i, :, 0], q) and np.array_equal(table.rows[i, :, 1], qd)
        assert np.array_equal(table.rows[i, :, 2], qdd)
    assert np.allclose(table.rows[k], np.stack(interp.sample(interp.duration), axis=1), atol=1e-12)
    last = table.rows[-1]  # the final approach ends exactly on the goal, at rest
    assert np.max(np.abs(last[:, 0] - np.asarray(result.goal))) < 1e-7
    assert np.max(np.abs(last[:, 1:])) < 1e-9
    assert (len(table) - k - 2) * period < table.approach.duration <= (len(table) - k - 1) * period
    frames = CommandFrames(result.arm_names)
    for i, a, seq in ((0, 0, 1), (777, 1, 2**40), (len(table) - 1, 1, 3)):
        data = frames.frame(a, seq, -5 + i, table.values(i)[a])
        arm = result.arm_names[a]
        assert data == P.JointCommand(arm, seq, -5 + i, *table.rows[i, a]).encode()
        assert P.decode(data) == P.JointCommand(arm, seq, -5 + i, *table.rows[i, a])
    # the general path refuses what a receiver would refuse
    _, session = executor_session
    link = CellLink(session, CELL, result.arm_names)
    bad = np.zeros((2, 6))
    bad[1, 3] = np.nan
    with pytest.raises(ValueError):
        link.send(bad, np.zeros((2, 6)), np.zeros((2, 6)))
    link.close()


def _execute_on_a_thread(problem, result, session):
    """The executor on a thread of its own (its result in ``out["r"]``), once under way:
    (link, recorder, thread, out)."""
    recorder = Recorder()
    link = CellLink(session, CELL, result.arm_names)
    executor = Executor(link, problem.robot.limits, observer=recorder)
    out = {}
    thread = threading.Thread(target=lambda: out.setdefault("r", executor.execute(result, result.goal)))
    thread.start()
    wait_for(lambda: any(c[1] == "plan" for c in recorder.commands[-1:]) and
             len(recorder.commands) > 600, 15, "the motion to be under way")
    return link, recorder, thread, out


def _execute_subprocess(result, tmp_path, port, *extra) -> subprocess.Popen:
    """``ilqarm execute`` of ``result`` in a process of its own (a test may freeze it)."""
    plan_path = tmp_path / "plan.json"
    result.save(plan_path)
    return subprocess.Popen(
        [sys.executable, "-m", "ilqarm_exec", "execute", str(plan_path), "--port", str(port), *extra],
        env=ENV, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_sigkill_one_adapter_stops_the_other_within_50ms(cross_and_plan, executor_session):
    problem, result = cross_and_plan
    port, session = executor_session
    nodes = {"a0": start_node(port, "a0"), "a1": start_node(port, "a1")}
    try:
        link, recorder, thread, out = _execute_on_a_thread(problem, result, session)
        killed_ns = time.monotonic_ns()
        nodes["a1"].kill()
        thread.join(20)
        res = out["r"]
        assert res.outcome == "aborted"
        assert "a1" in res.reason and "lost" in res.reason
        latency_ms = (res.stop_started_ns - killed_ns) / 1e6
        print(f"SIGKILL -> synchronized stop commanded after {latency_ms:.1f} ms")
        assert 0 < latency_ms < 50
        # a0 was commanded to a jerk-limited stop: from the first stop command on, its speed
        # never grows again and it ends at rest
        stop = [c for c in recorder.commands if c[1] == "stopping"]
        assert stop, "no stop commands"
        speeds = [float(np.max(np.abs(c[3][0]))) for c in stop]
        assert speeds[-1] < 1e-6
        assert max(speeds) <= speeds[0] + 1e-3
        wait_for(lambda: link.states()["a0"][0].at_rest, 5, "a0 at rest")
        link.close()
    finally:
        for n in nodes.values():
            stop_process(n)


def test_sigstop_executor_watchdogs_stop_arms_within_100ms(cross_and_plan, tmp_path):
    problem, result = cross_and_plan
    port, observe_port = zs.free_port(), zs.free_port()
    node = start_node(port, listen=observe_port)
    executor = _execute_subprocess(result, tmp_path, port)
    watcher = zs.open_session(zs.ADAPTER_CONFIG, connect=[zs.loopback_endpoint(observe_port)])
    lock = threading.Lock()
    seen: dict[str, dict] = {a: {} for a in result.arm_names}

    def on_state(payload, t, key):
        m = P.decode(payload)
        with lock:
            s = seen[m.arm]
            s["last"] = m
            if m.status == AdapterStatus.OK and m.cmd_seq > 0:
                s["moving"] = True
            if m.status == AdapterStatus.FAULT and "fault_ns" not in s:
                s["fault_ns"], s["fault"] = t, m.fault
            if "fault_ns" in s and m.at_rest and "rest_ns" not in s:
                s["rest_ns"] = t
    sub = zs.declare_state_subscriber(watcher, CELL, None, on_state)
    try:
        wait_for(lambda: all(seen[a].get("moving") for a in seen), 20, "the motion to start")
        time.sleep(1.0)
        stopped_ns = time.monotonic_ns()
        os.kill(executor.pid, signal.SIGSTOP)
        wait_for(lambda: all("rest_ns" in seen[a] for a in seen), 5, "both arms stopped by their watchdog")
        for arm, s in seen.items():
            fault_ms = (s["fault_ns"] - stopped_ns) / 1e6
            rest_ms = (s["rest_ns"] - stopped_ns) / 1e6
            print(f"{arm}: watchdog fault {fault_ms:.1f} ms, at rest {rest_ms:.1f} ms after SIGSTOP")
            assert s["fault"] == FaultCode.WATCHDOG
            assert fault_ms < 100
    finally:
        sub.undeclare()
        watcher.close()
        stop_process(executor)
        stop_process(node)


def test_a_frozen_adapter_node_is_found_by_the_missing_state_check(cross_and_plan, executor_session):
    """The adapters' process frozen (SIGSTOP) mid-motion: its link stays up (no liveliness
    loss), its state reports stop, and the executor stops the motion once no state came for
    100 ms of its own running time."""
    problem, result = cross_and_plan
    port, session = executor_session
    node = start_node(port)
    try:
        link, _, thread, out = _execute_on_a_thread(problem, result, session)
        frozen_ns = time.monotonic_ns()
        os.kill(node.pid, signal.SIGSTOP)
        thread.join(0.4)
        os.kill(node.pid, signal.SIGCONT)
        thread.join(20)
        res = out["r"]
        assert res.outcome == "aborted" and res.reason.startswith("no state from"), res.summary()
        latency_ms = (res.stop_started_ns - frozen_ns) / 1e6
        print(f"SIGSTOP of the adapters -> stop commanded after {latency_ms:.1f} ms")
        assert 90 < latency_ms < 400  # (the last report came a period or so before the freeze)
        wait_for(lambda: all(link.states()[a][0].at_rest for a in result.arm_names), 5, "the arms at rest")
        link.close()
    finally:
        stop_process(node)


def test_a_stall_of_the_whole_host_does_not_stop_the_motion(cross_and_plan, tmp_path):
    """Executor and adapters frozen together for 150 ms (a host that did not schedule either:
    a VM's stolen time): neither blames the other for its own stall. The adapters' watchdog
    and the executor's missing-state check count their loops' running time, so the motion
    goes on and ends at the goal."""
    problem, result = cross_and_plan
    port, observe_port = zs.free_port(), zs.free_port()
    node = start_node(port, listen=observe_port)
    executor = _execute_subprocess(result, tmp_path, port, "--out", str(tmp_path / "run"))
    watcher = zs.open_session(zs.ADAPTER_CONFIG, connect=[zs.loopback_endpoint(observe_port)])
    moving = {a: False for a in result.arm_names}

    def on_state(payload, t, key):
        m = P.decode(payload)
        if m.status == AdapterStatus.OK and m.cmd_seq > 0:
            moving[m.arm] = True
    sub = zs.declare_state_subscriber(watcher, CELL, None, on_state)
    try:
        wait_for(lambda: all(moving.values()), 30, "the motion to start")
        time.sleep(1.0)
        for _ in range(2):  # twice, a second apart
            for proc in (node, executor):
                os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(0.15)
            for proc in (executor, node):
                os.kill(proc.pid, signal.SIGCONT)
            time.sleep(1.0)
        output = executor.communicate(timeout=60)[0]
        execution = json.loads((tmp_path / "run" / "execution.json").read_text())
        assert executor.returncode == 0 and execution["outcome"] == "succeeded", output
        assert max(execution["final_error"]) <= 0.01
        stalls = [e["detail"] for e in execution["events"] if e["kind"] == "stall"]
        assert len([d for d in stalls if int(d.split(" ms")[0].split()[-1]) >= 100]) == 2, stalls
    finally:
        sub.undeclare()
        watcher.close()
        stop_process(executor)
        stop_process(node)


def _violating(plan: Plan, kind: str) -> Plan:
    q, qd, qdd = plan.q.copy(), plan.qd.copy(), plan.qdd.copy()
    if kind == "position":
        q[20:30, 0, 2] = 3.3  # elbow beyond +-pi
    elif kind == "velocity":
        qd[20, 1, 0] = 3.5  # above pi rad/s
    elif kind == "acceleration":
        qdd[20, 0, 1] = 6.0  # above 5 rad/s^2
    elif kind == "jerk":
        qdd[20, 0, 3] += 4.0  # a 4 rad/s^2 jump within one step needs more than 50 rad/s^3
        qdd[21, 0, 3] -= 4.0
    return replace(plan, q=q, qd=qd, qdd=qdd)


def test_bad_plans_rejected_before_any_motion(cross_and_plan, executor_session):
    problem, result = cross_and_plan
    port, session = executor_session
    node = start_node(port)
    try:
        link = CellLink(session, CELL, result.arm_names)
        executor = Executor(link, problem.robot.limits)
        for kind in ("position", "velocity", "acceleration", "jerk"):
            res = executor.execute(_violating(result, kind), goal=result.goal)
            assert res.outcome == "rejected", (kind, res.summary())
            assert kind in json.dumps(res.check), (kind, res.reason)
            assert res.ticks == 0
        # start far from the measured state
        far = replace(result, q=result.q + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.05]))
        res = executor.execute(far, goal=result.goal)
        assert res.outcome == "rejected" and "start" in res.reason
        time.sleep(0.1)
        for arm in result.arm_names:
            report = link.states()[arm][0]
            assert report.accepted == 0 and report.cmd_seq == 0  # not a single command applied
        link.close()
    finally:
        stop_process(node)


def test_malformed_messages_counted_and_ignored(cross_and_plan, executor_session):
    problem, result = cross_and_plan
    port, session = executor_session
    node = start_node(port)
    try:
        link = CellLink(session, CELL, result.arm_names)
        assert link.wait_ready(15) is None
        before = link.states()["a0"][0]
        pub = zs.declare_command_publisher(session, CELL, "a0")
        good = P.JointCommand("a0", 1, time.monotonic_ns(), before.q).encode()
        bad = [good[:-3],  # wrong size
               good[:4] + bytes([99]) + good[5:],  # unknown version
               good[:-8] + struct_nan(),  # NaN in a float field
               b"X" * (P.MAX_MESSAGE_SIZE + 1)]  # oversized
        for payload in bad:
            pub.put(payload)
        wait_for(lambda: link.states()["a0"][0].dropped >= before.dropped + len(bad), 5,
                 "the node to count the malformed messages")
        after = link.states()["a0"][0]
        assert after.accepted == before.accepted
        assert np.allclose(after.q, before.q, atol=1e-4)
        assert after.status in (AdapterStatus.IDLE, AdapterStatus.OK)
        pub.undeclare()
        link.close()
    finally:
        stop_process(node)


def struct_nan() -> bytes:
    import struct
    return struct.pack("<d", float("nan"))


def test_ilqarm_run_cli(tmp_path):
    """The README's main job: plan + check + execute on the embedded PyBullet cell."""
    proc = subprocess.run([sys.executable, "-m", "ilqarm_exec", "run", "--out", str(tmp_path)],
                          env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    execution = json.loads((tmp_path / "execution.json").read_text())
    assert execution["outcome"] == "succeeded"
    assert max(execution["final_error"]) <= 0.01
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan["success"] is True
