"""The adapter node as a real process behind real Zenoh on 127.0.0.1 (random free ports).

The test plays the executor: its session listens on a free loopback port, the node connects.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hw_adapters import protocol as P
from hw_adapters import zenoh_session as zs
from hw_adapters.node import node_command
from hw_adapters.protocol import (
    AdapterStatus,
    ControlCode,
    ControlRequest,
    DropReason,
    FaultCode,
    JointCommand,
)
from tests.support import wait_for

ROOT = Path(__file__).resolve().parents[1]
CELL = "dual_ur5e"
HOME = np.array([0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0])


class FakeExecutor:
    """The executor's side of the wire, enough to drive and observe a node."""

    def __init__(self):
        self.port = zs.free_port()
        self.session = zs.open_session(zs.EXECUTOR_CONFIG, port=self.port)
        self.lock = threading.Lock()
        self.alive: list[tuple[str, bool, int]] = []
        self.states: dict[str, P.JointStateReport] = {}
        self.state_count: dict[str, int] = {}
        self.state_recv: dict[str, int] = {}
        self.stats: dict[str, P.AdapterStats] = {}
        self.first_fault_ns: dict[str, int] = {}
        self.echo: list[tuple[int, int]] = []  # (cmd_stamp_ns, state receipt ns) of new cmd_seq
        self._last_cmd_seq: dict[str, int] = {}
        self.subs = [
            zs.declare_alive_subscriber(self.session, CELL, self._on_alive),
            zs.declare_state_subscriber(self.session, CELL, None, self._on_state),
            zs.declare_payload_subscriber(self.session, P.cell_wildcard(CELL, "stats"), self._on_stats),
        ]
        self.pubs = {}

    def _on_alive(self, arm, alive, t):
        with self.lock:
            self.alive.append((arm, alive, t))

    def _on_state(self, payload, t, key):
        m = P.decode(payload)
        with self.lock:
            self.states[m.arm] = m
            self.state_recv[m.arm] = t
            self.state_count[m.arm] = self.state_count.get(m.arm, 0) + 1
            if m.status == AdapterStatus.FAULT and m.arm not in self.first_fault_ns:
                self.first_fault_ns[m.arm] = t
            if m.cmd_seq and m.cmd_seq != self._last_cmd_seq.get(m.arm):
                self._last_cmd_seq[m.arm] = m.cmd_seq
                self.echo.append((m.cmd_stamp_ns, m.cmd_recv_ns, t))

    def _on_stats(self, payload, t, key):
        m = P.decode(payload)
        with self.lock:
            self.stats[m.arm] = m

    def is_alive(self, arm) -> bool:
        with self.lock:
            events = [e for e in self.alive if e[0] == arm]
        return bool(events) and events[-1][1]

    def delete_time(self, arm) -> int | None:
        with self.lock:
            for a, alive, t in self.alive:
                if a == arm and not alive:
                    return t
        return None

    def pub(self, arm):
        if arm not in self.pubs:
            self.pubs[arm] = zs.declare_command_publisher(self.session, CELL, arm)
        return self.pubs[arm]

    def control(self, arm):
        key = ("control", arm)
        if key not in self.pubs:
            self.pubs[key] = zs.declare_control_publisher(self.session, CELL, arm)
        return self.pubs[key]

    def close(self):
        self.session.close()


def start_node(port: int, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    argv = node_command("configs/cells/dual_ur5e.toml", connect=[f"tcp/127.0.0.1:{port}"], extra=extra)
    log = tempfile.TemporaryFile(mode="w+")  # not a pipe: a full pipe would block the node
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log, text=True)
    proc.log = log
    return proc


def node_log(proc: subprocess.Popen) -> str:
    proc.log.seek(0)
    return proc.log.read()


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)
    proc.log.close()


@pytest.fixture
def executor():
    ex = FakeExecutor()
    yield ex
    ex.close()


def test_node_end_to_end(executor):
    ex = executor
    proc = start_node(ex.port)
    try:
        # -- liveliness tokens of both arms, then state reports at the control rate
        wait_for(lambda: ex.is_alive("a0") and ex.is_alive("a1"), 30, "both liveliness tokens")
        wait_for(lambda: len(ex.states) == 2, 5, "state reports")
        n0, t0 = ex.state_count["a0"], time.monotonic()
        time.sleep(0.5)
        rate = (ex.state_count["a0"] - n0) / (time.monotonic() - t0)
        assert rate > 300, f"state reports at {rate:.0f} Hz"
        for arm in ("a0", "a1"):
            s = ex.states[arm]
            assert s.status == AdapterStatus.IDLE and np.allclose(s.q, HOME, atol=1e-4)
        stats_start = wait_for(lambda: ex.stats.get("a0"), 2, "stats")

        # -- a command stream is applied: the measured state follows
        q0 = np.array(ex.states["a0"].q)
        d = np.array([0.4, -0.2, 0.3, 0.0, 0.0, 0.5])
        T = 1.0
        pub = ex.pub("a0")
        t_next = time.perf_counter()
        n = 600
        for k in range(n):
            s = min(k * 0.002 / T, 1.0)
            q = q0 + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
            qd = d * (30 * s**2 - 60 * s**3 + 30 * s**4) / T
            qdd = d * (60 * s - 180 * s**2 + 120 * s**3) / T**2
            pub.put(JointCommand("a0", k + 1, time.monotonic_ns(), q, qd, qdd).encode())
            t_next += 0.002
            time.sleep(max(0.0, t_next - time.perf_counter()))
        ex.control("a0").put(ControlRequest("a0", 1, time.monotonic_ns(), ControlCode.HOLD).encode())
        try:
            wait_for(lambda: ex.states["a0"].status == AdapterStatus.IDLE and ex.states["a0"].at_rest,
                     5, "a0 idle after HOLD")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; last state {ex.states['a0']}; "
                                 f"node log: {node_log(proc)[-2000:]}") from None
        s = ex.states["a0"]
        assert np.max(np.abs(np.array(s.q) - (q0 + d))) < 0.01
        assert s.accepted == n and s.dropped == 0 and s.rejected == 0
        with ex.lock:
            echo = np.array(ex.echo[-n:], dtype=float)
        transport = (echo[:, 1] - echo[:, 0]) / 1e3  # us, executor publish -> node callback
        state_back = (echo[:, 2] - echo[:, 0]) / 1e3  # us, publish -> state report carrying it
        print(f"\nnode: state reports {rate:.0f} Hz; command transport p50 "
              f"{np.percentile(transport, 50):.0f} us p99 {np.percentile(transport, 99):.0f} us; "
              f"command -> state echo p50 "
              f"{np.percentile(state_back, 50):.0f} us p99 {np.percentile(state_back, 99):.0f} us")
        # every command came back in a state report (timing figures belong to bench-exec)
        assert np.all(state_back > 0) and np.all(transport > 0)

        # -- malformed / unwanted messages on the command key: counted and ignored
        q_before = np.array(ex.states["a0"].q)
        good = JointCommand("a0", 10_000, time.monotonic_ns(), q_before).encode()
        nan = bytearray(good)
        struct.pack_into("<d", nan, 12 + 48, math.nan)
        wrong_version = bytearray(good)
        wrong_version[4] = 9
        bad_magic = bytearray(good)
        bad_magic[:4] = b"JUNK"
        unknown_type = bytearray(good)
        unknown_type[5] = 77
        far = q_before + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # a stream may not start 1 rad away
        expected = {
            DropReason.NON_FINITE: bytes(nan),
            DropReason.UNKNOWN_VERSION: bytes(wrong_version),
            DropReason.BAD_MAGIC: bytes(bad_magic),
            DropReason.UNKNOWN_TYPE: bytes(unknown_type),
            DropReason.OVERSIZED: good + b"\0" * 4000,
            DropReason.BAD_SIZE: good[:-10],
            DropReason.WRONG_TYPE: ex.states["a1"].encode(),  # a state report on a command key
            DropReason.WRONG_ARM: JointCommand("a1", 1, time.monotonic_ns(), q_before).encode(),
            DropReason.LIMIT_VELOCITY: JointCommand("a0", 2, time.monotonic_ns(), q_before,
                                                    qd=(9.0, 0, 0, 0, 0, 0)).encode(),
            DropReason.DEVIATION: JointCommand("a0", 3, time.monotonic_ns(), far).encode(),
        }
        stats_before = ex.stats["a0"]
        for payload in expected.values():
            pub.put(payload)
        pub.put(b"random garbage that is not a message")  # BAD_MAGIC too
        pub.put(b"short")  # BAD_SIZE too (shorter than a header)
        twice = (DropReason.BAD_MAGIC, DropReason.BAD_SIZE)

        def counted():
            st = ex.stats.get("a0")
            if st is None or st.seq <= stats_before.seq:
                return False
            return all(st.count(r) - stats_before.count(r) >= (2 if r in twice else 1) for r in expected)
        try:
            wait_for(counted, 3, "every drop reason counted in the stats")
        except AssertionError:
            st = ex.stats["a0"]
            raise AssertionError({r.name: st.count(r) - stats_before.count(r) for r in DropReason}) from None
        st = ex.stats["a0"]
        for r in DropReason:
            assert st.count(r) - stats_before.count(r) == (2 if r in twice else int(r in expected)), r
        assert st.accepted == n
        time.sleep(0.05)
        s = ex.states["a0"]
        assert s.status == AdapterStatus.IDLE and s.accepted == n  # nothing was applied
        assert np.max(np.abs(np.array(s.q) - q_before)) < 1e-4
        assert s.dropped == 8 and s.rejected == 4  # wrong type, wrong arm, velocity, deviation
        window_s = (st.stamp_ns - stats_start.stamp_ns) / 1e9
        loop_hz = (st.cycles - stats_start.cycles) / window_s
        assert window_s > 1.0 and loop_hz > 400, (window_s, loop_hz)  # real time, even on a busy machine
        assert st.physics_rate_hz > 0
        print(f"node: loop {loop_hz:.0f} Hz over {window_s:.2f} s, physics {st.physics_rate_hz:.0f} steps/s, "
              f"{st.deadline_misses} deadline misses in {st.cycles} cycles, worst cycle "
              f"{st.worst_cycle_us} us")

        # -- watchdog: a stream that stops without HOLD faults within ~50 ms
        pub1 = ex.pub("a1")
        q1 = np.array(ex.states["a1"].q)
        sent_ns = []
        for k in range(100):
            pub1.put(JointCommand("a1", k + 1, time.monotonic_ns(), q1).encode())
            sent_ns.append(time.monotonic_ns())
            time.sleep(0.002)
        wait_for(lambda: "a1" in ex.first_fault_ns, 2, "watchdog fault of a1")
        s = ex.states["a1"]
        assert s.fault == FaultCode.WATCHDOG
        # Measured from the last command sent before the fault: a test process stalled mid-stream on a
        # busy machine (a gap > 50 ms) is a real stop of the stream, and the watchdog is right to fire.
        last = max(t for t in sent_ns if t < ex.first_fault_ns["a1"])
        detect_ms = (ex.first_fault_ns["a1"] - last) / 1e6
        print(f"node: watchdog fault reported {detect_ms:.1f} ms after the last command")
        assert 45 < detect_ms < 150
        ex.control("a1").put(ControlRequest("a1", 1, time.monotonic_ns(), ControlCode.RESET).encode())
        wait_for(lambda: ex.states["a1"].status == AdapterStatus.IDLE, 2, "a1 reset to IDLE")

        # -- SIGTERM: clean exit, tokens undeclared
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        wait_for(lambda: ex.delete_time("a0") and ex.delete_time("a1"), 3, "liveliness DELETE")
        err = node_log(proc)
        assert "stopped:" in err and "Traceback" not in err, err
    finally:
        stop_process(proc)


def test_sigkill_is_seen_as_liveliness_loss_quickly(executor):
    ex = executor
    proc = start_node(ex.port, "--arms", "a0")
    try:
        wait_for(lambda: ex.is_alive("a0"), 30, "a0 liveliness token")
        assert not ex.is_alive("a1")
        time.sleep(0.2)
        t_kill = time.monotonic_ns()
        proc.kill()
        t_delete = wait_for(lambda: ex.delete_time("a0"), 3, "liveliness DELETE after SIGKILL")
        loss_ms = (t_delete - t_kill) / 1e6
        print(f"\nnode: liveliness DELETE {loss_ms:.1f} ms after SIGKILL")
        assert loss_ms < 500
        proc.wait(5)
    finally:
        stop_process(proc)


def _thread_policies(pid: int) -> dict[str, tuple[int, int]]:
    """Thread name -> (policy, priority) of every thread of a process."""
    out = {}
    for tid in map(int, os.listdir(f"/proc/{pid}/task")):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
            out[name] = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
        except OSError:
            continue
    return out


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0,
                    reason="SCHED_FIFO needs root / CAP_SYS_NICE")
def test_node_receive_threads_real_time_above_the_loop(executor):
    """With --rt-priority, Zenoh's receive/transmit threads run SCHED_FIFO 5 above the loop
    (the receive thread decodes and stamps commands while the loop steps the physics)."""
    ex = executor
    proc = start_node(ex.port, "--arms", "a0", "--rt-priority", "10", "--log-level", "INFO")
    try:
        wait_for(lambda: ex.is_alive("a0") and "a0" in ex.states, 30, "a0 token and state")
        wait_for(lambda: any(n.startswith("rx-") and p == (os.SCHED_FIFO, 15)
                             for n, p in _thread_policies(proc.pid).items()), 5,
                 "the node's zenoh receive threads SCHED_FIFO 15")
        main = (os.sched_getscheduler(proc.pid), os.sched_getparam(proc.pid).sched_priority)
        assert main == (os.SCHED_FIFO, 10)  # the loop
        assert all(p == (os.SCHED_FIFO, 15) for n, p in _thread_policies(proc.pid).items()
                   if n.startswith(("rx-", "tx-")))
        # commands still go through (decoded on the receive thread) and are echoed
        q0 = np.array(ex.states["a0"].q)
        for k in range(20):
            ex.pub("a0").put(JointCommand("a0", k + 1, time.monotonic_ns(), q0).encode())
            time.sleep(0.002)
        wait_for(lambda: ex.states["a0"].accepted == 20, 2, "20 commands accepted")
        ex.control("a0").put(ControlRequest("a0", 1, time.monotonic_ns(), ControlCode.HOLD).encode())
        assert "SCHED_FIFO priority 15" in node_log(proc)
    finally:
        stop_process(proc)


def test_bad_arguments_exit_2():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    run = subprocess.run([sys.executable, "-m", "hw_adapters.node", "--cell",
                          "configs/cells/dual_ur5e.toml", "--arms", "a7"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "a7" in run.stderr
    run = subprocess.run([sys.executable, "-m", "hw_adapters.node", "--cell",
                          "configs/cells/dual_ur5e.toml", "--connect", "not-an-endpoint"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "endpoint" in run.stderr


def test_frozen_node_is_noticed_after_the_lease_and_problem_start(executor):
    ex = executor
    proc = start_node(ex.port, "--arms", "a0", "--problem", "configs/problems/dual_ur5e_cross.toml")
    try:
        wait_for(lambda: ex.is_alive("a0") and "a0" in ex.states, 30, "a0 token and state")
        start = np.array([2.342, -1.9, 1.9, -1.571, -1.571, 0.0])  # the problem's start state
        assert np.max(np.abs(np.array(ex.states["a0"].q) - start)) < 1e-4
        t_stop = time.monotonic_ns()
        proc.send_signal(signal.SIGSTOP)  # frozen: the TCP link stays open, only the lease tells
        t_delete = wait_for(lambda: ex.delete_time("a0"), 5, "liveliness DELETE after SIGSTOP")
        lease_s = (t_delete - t_stop) / 1e9
        print(f"\nnode: liveliness DELETE {lease_s:.2f} s after SIGSTOP (lease 1 s)")
        assert 0.5 < lease_s < 2.5
        proc.send_signal(signal.SIGCONT)
    finally:
        stop_process(proc)


def test_ur_backend_node_with_fake_rtde(executor):
    ex = executor
    proc = start_node(ex.port, "--arms", "a0", "--backend", "ur_rtde", "--ur-host", "a0=fake-ur",
                      "--rtde-module", "tests.fakes.fake_rtde", "--lookahead-time", "0.05")
    try:
        wait_for(lambda: ex.is_alive("a0") and "a0" in ex.states, 30, "a0 token and state")
        s = ex.states["a0"]
        assert s.status == AdapterStatus.IDLE and not s.flags & P.StateFlags.SIMULATED
        q0 = np.array(s.q)
        pub = ex.pub("a0")
        for k in range(150):
            q = q0 + np.array([0.0005 * k, 0, 0, 0, 0, 0])
            pub.put(JointCommand("a0", k + 1, time.monotonic_ns(), q, (0.25, 0, 0, 0, 0, 0)).encode())
            time.sleep(0.002)
        ex.control("a0").put(ControlRequest("a0", 1, time.monotonic_ns(), ControlCode.HOLD).encode())
        wait_for(lambda: ex.states["a0"].status == AdapterStatus.IDLE and ex.states["a0"].accepted == 150,
                 2, "a0 idle after the stream")
        assert abs(ex.states["a0"].q[0] - q0[0] - 0.0745) < 0.01  # the fake arm followed
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        stop_process(proc)
