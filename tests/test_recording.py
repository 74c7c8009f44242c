"""Recording to MCAP and Rerun, read back with the libraries (mcap, mcap_ros2, rerun).

Real files, real processes: ``ilqarm plan`` / ``ilqarm run`` subprocesses, an embedded PyBullet
cell over Zenoh, the ``rerun`` CLI. Runs are shared by the tests of a module (fixtures) to keep
the time down: one plan, one recorded execution (in-process, so the commands it sent are known
exactly), one run killed with SIGKILL and one interrupted with SIGINT.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from ilqarm_exec.recording import ros2_msgs as M
from ilqarm_exec.recording.reader import mcap_statistics, read_run
from ilqarm_exec.recording.recorder import RunRecorder
from ilqarm_exec.recording.scene import UR_JOINTS, LinkFrames, scene_from_problem
from tests.support import rrd_rows

ROOT = Path(__file__).resolve().parents[1]
CROSS = ROOT / "configs" / "problems" / "dual_ur5e_cross.toml"
RERUN = Path(sys.executable).with_name("rerun")
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
ARMS = ("a0", "a1")


def ilqarm(*args, timeout: float = 120, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ilqarm_exec", *map(str, args)], cwd=ROOT,
                          env=env or ENV, capture_output=True, text=True, timeout=timeout)


def rerun_cli(*args, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def only_run(log_dir: Path) -> Path:
    runs = [p.parent for p in log_dir.rglob("run.mcap")]
    assert len(runs) == 1, runs
    return runs[0]


def check_rrd_with_cli(path: Path) -> str:
    v = rerun_cli("rrd", "verify", path)
    assert v.returncode == 0, v.stdout + v.stderr
    st = rerun_cli("rrd", "stats", path)
    assert st.returncode == 0, st.stdout + st.stderr
    return st.stdout


def wait_line(proc: subprocess.Popen, prefix: str, timeout: float, lines: list[str]) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise AssertionError(f"process ended before {prefix!r}: {''.join(lines)}")
        lines.append(line)
        if line.startswith(prefix):
            return
    raise AssertionError(f"no {prefix!r} within {timeout} s: {''.join(lines)}")


# ---------------------------------------------------------------------------------------------
# a recorded plan (ilqarm plan)

@pytest.fixture(scope="module")
def plan_run(tmp_path_factory):
    from planner.problem import load_problem
    from planner.strategy import plan as run_planner

    tmp = tmp_path_factory.mktemp("plan")
    r = ilqarm("plan", CROSS, "--out", tmp / "plan.json", "--log-dir", tmp / "logs")
    assert r.returncode == 0, r.stdout + r.stderr
    run = only_run(tmp / "logs")
    # the planner is deterministic: the same iterations again, in memory
    records = []
    run_planner(load_problem(CROSS), on_iteration=records.append)  # (ilqarm plan's planner)
    return run, records, json.loads((tmp / "plan.json").read_text())


def test_plan_run_folder(plan_run):
    run, records, plan = plan_run
    assert run.name.endswith("-dual_ur5e_cross") and run.name[:8].isdigit()
    for name in ("run.mcap", "run.rrd", "summary.json", "plan.json"):
        assert (run / name).is_file(), name
    s = json.loads((run / "summary.json").read_text())
    assert s["outcome"] == "solved" and s["kind"] == "plan" and s["rrd"]["ok"]
    assert s["plan"]["iterations"] == plan["iterations"] == len(records)
    data = read_run(run)
    assert data.complete
    assert s["messages"] == data.counts()
    assert mcap_statistics(run / "run.mcap")["channels"] == data.counts()
    assert s["recorder"]["dropped"] == 0


def test_mcap_is_ros2_cdr_with_ros2msg_schemas(plan_run):
    from mcap.reader import make_reader

    run, _, _ = plan_run
    with open(run / "run.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    names = {s.name for s in summary.schemas.values()}
    assert {"sensor_msgs/msg/JointState", "tf2_msgs/msg/TFMessage", "ilqarm_msgs/msg/Problem",
            "ilqarm_msgs/msg/SolverIteration", "ilqarm_msgs/msg/Plan"} <= names


def test_every_solver_iteration_is_in_the_mcap(plan_run):
    run, records, _ = plan_run
    msgs = [m for _, m in read_run(run).get(M.TOPIC_ITERATION)]
    assert [m.iteration for m in msgs] == [r.iteration for r in records] == list(range(1, len(records) + 1))
    for m, r in zip(msgs, records):
        q = np.array(m.q).reshape(m.knots, m.arms, m.dof)
        np.testing.assert_allclose(q, r.q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(m.qd).reshape(q.shape), r.qd, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.costs, r.costs, rtol=1e-12)
        assert m.step_size == pytest.approx(r.step_size, rel=1e-12)
        assert m.convergence == pytest.approx(r.convergence, rel=1e-9, abs=1e-15)
        assert m.min_distance == pytest.approx(r.min_distance, rel=1e-9)
        assert tuple(m.arm_names) == ARMS
        # header stamp = plan time: the recorded iteration's own time since planning started
        # (not compared with the in-memory run's: that one may include compiling the planner)
        assert M.stamp_to_s(m.header.stamp) == pytest.approx(m.elapsed_s, abs=1e-9)
    elapsed = [m.elapsed_s for m in msgs]
    assert elapsed == sorted(elapsed) and elapsed[0] >= 0


def test_every_solver_iteration_is_in_the_rrd(plan_run):
    run, records, _ = plan_run
    stats = check_rrd_with_cli(run / "run.rrd")
    assert "iteration" in stats and "plan_time" in stats
    rows = rrd_rows(run / "run.rrd")
    n = len(records)
    expected = list(range(1, n + 1))
    for entity in ("/plots/planner/step_size", "/plots/planner/convergence"):
        assert sorted(rows[entity]["timelines"]["iteration"]) == expected, entity
    # the plan itself after the last iterate (the strategy may shorten or replace it)
    for entity in ("/plots/planner/total_cost", "/plots/planner/min_distance",
                   "/plots/planner/cost/a0", "/plots/planner/cost/a1",
                   "/plan/iterations/a0/flange_path", "/plan/iterations/a1/skeleton"):
        assert sorted(rows[entity]["timelines"]["iteration"]) == expected + [n + 1], entity
    strips = _flange_strips(run / "run.rrd", "a0")
    np.testing.assert_array_equal(strips["iteration", n + 1], strips["final"])
    costs = rows["/plots/planner/cost/a1"]
    assert "Scalars:scalars" in costs["columns"]
    # the arms from the URDF (capsule visuals, frames prefixed per arm), the scene, the blueprint
    for arm in ARMS:
        assert any(e.startswith(f"/{arm}/ur5e/visual_geometries/") for e in rows)
        assert len(rows[f"/{arm}/joint_transforms/elbow_joint"]["timelines"]["plan_time"]) == 51
    assert "/world/floor" in rows and "/tf_static" in rows


def _flange_strips(rrd: Path, arm: str) -> dict:
    """The logged flange paths of an arm: {("iteration", k): (K, 3), "final": (K, 3)}."""
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        if chunk.entity_path not in (f"/plan/iterations/{arm}/flange_path", f"/plan/final/{arm}/flange_path"):
            continue
        batch = chunk.to_record_batch()
        strips = batch.column("LineStrips3D:strips").to_pylist()
        if chunk.is_static:
            out["final"] = np.array(strips[-1][0])
        else:
            for k, strip in zip(batch.column("iteration").to_pylist(), strips):
                out["iteration", k] = np.array(strip[0])
    return out


def test_planned_joint_states_are_the_plan(plan_run):
    run, _, plan = plan_run
    data = read_run(run)
    for arm in plan["arms"]:
        msgs = [m for _, m in data.get(M.joint_state_topic(arm["name"], "planned"))]
        assert len(msgs) == len(arm["q"]) == 51
        assert list(msgs[0].name) == list(UR_JOINTS)
        np.testing.assert_array_equal([m.position for m in msgs], arm["q"])
        np.testing.assert_array_equal([m.velocity for m in msgs], arm["qd"])
        np.testing.assert_allclose([M.stamp_to_s(m.header.stamp) for m in msgs],
                                   np.arange(51) * plan["dt"], atol=1e-9)
    tf = [m for _, m in data.get(M.TOPIC_TF_PLANNED)]
    assert len(tf) == 51
    assert {t.child_frame_id for t in tf[0].transforms} >= {"planned/a0/base_link", "planned/a1/flange"}
    assert {t.header.frame_id for t in tf[0].transforms} == {"world"}


def test_mcap_convert_decodes_custom_messages(plan_run, tmp_path):
    run, records, _ = plan_run
    out = tmp_path / "converted.rrd"
    r = rerun_cli("mcap", "convert", run / "run.mcap", "-o", out)
    assert r.returncode == 0 and out.exists() and out.stat().st_size > 0, r.stderr
    rows = rrd_rows(out)  # rerun mcap convert exits 0 on broken input too: check the content
    it = rows["/ilqarm/planner/iteration"]
    assert "ilqarm_msgs.msg.SolverIteration:message" in " ".join(it["columns"])
    assert it["rows"] == len(records)
    assert "Scalars:scalars" in " ".join(rows["/ilqarm/a0/joint_states/planned/position"]["columns"])


# ---------------------------------------------------------------------------------------------
# a recorded execution, in this process (so the commands are known exactly)

class Tee:
    """ExecutionObserver in front of the recorder: keeps every command and state report."""

    def __init__(self, recorder: RunRecorder):
        self.recorder = recorder
        self.commands: list[tuple] = []
        self.states: dict[tuple[str, int], tuple] = {}

    def on_event(self, event):
        self.recorder.on_event(event)

    def on_command(self, t_ns, phase, q, qd, qdd):
        self.commands.append((t_ns, phase, q.copy(), qd.copy()))
        self.recorder.on_command(t_ns, phase, q, qd, qdd)

    def on_state(self, report, recv_ns):
        self.states[(report.arm, report.seq & 0xFFFFFFFF)] = (report.q, report.qd, recv_ns)
        self.recorder.on_state(report, recv_ns)

    def on_check(self, report):
        self.recorder.on_check(report)


def forwarder_priority() -> int:
    """The recorder's forwarder priority next to the executor's default loop (as ``ilqarm run``
    chooses it, ``execution.on_cell.forwarder_priority``): SCHED_FIFO 1 below a SCHED_FIFO loop."""
    from ilqarm_exec.execution.executor import ExecutorConfig

    return 1 if ExecutorConfig().realtime_priority > 1 else 0


@pytest.fixture(scope="module")
def exec_run(tmp_path_factory):
    """One recorded execution on an embedded cell, exactly once. The cell, the loop and the
    recorder's forwarder get the priorities ``ilqarm run`` gives them (the embedded cell's node
    SCHED_FIFO 10 where permitted, the loop 20, the forwarder 1); the writer comes from a
    ``WriterPool`` (started ahead, as in ``ilqarm serve``)."""
    from hw_adapters import zenoh_session
    from ilqarm_exec.execution.cell import SIM_CELL_NAME, embedded_cell, executor_link
    from ilqarm_exec.execution.check import check_plan
    from ilqarm_exec.execution.executor import Executor
    from ilqarm_exec.recording.writer_process import WriterPool
    from planner.problem import load_problem
    from planner.solver import plan as run_planner

    problem = load_problem(CROSS)
    plan = run_planner(problem)
    assert plan.success
    run = tmp_path_factory.mktemp("exec") / "run"
    pool = WriterPool(refill=False)
    try:
        pool.prestart()
        assert pool.wait_started(60)
        recorder = RunRecorder(run, problem.name, "test", writer="process", pool=pool,
                               rt_priority=forwarder_priority())
    finally:
        pool.close()
    recorder.record_problem(problem)
    recorder.record_plan(plan)
    tee = Tee(recorder)
    port = zenoh_session.free_port()
    with embedded_cell(problem=CROSS, cell=None, cell_name=SIM_CELL_NAME, port=port), \
            executor_link(SIM_CELL_NAME, plan.arm_names, port, None, observer=tee) as link:
        executor = Executor(link, problem.robot.limits, observer=tee)
        recorder.begin_execution(plan.arm_names)
        recorder.on_check(check_plan(plan, problem.robot.limits))
        result = executor.execute(plan, goal=plan.goal)
        recorder.end_execution(result)
    summary = recorder.close()
    assert result.outcome == "succeeded", f"{result.summary()}\nrecorded gaps: {summary['gaps_ms']}"
    assert summary["recorder"]["writer_spare"] is True
    return run, tee, result, summary, problem


def test_commanded_joint_states_equal_what_was_commanded(exec_run):
    run, tee, result, summary, _ = exec_run
    data = read_run(run)
    assert data.complete
    assert len(tee.commands) == result.ticks
    for a, arm in enumerate(ARMS):
        msgs = data.get(M.joint_state_topic(arm, "commanded"))
        assert len(msgs) == len(tee.commands)
        np.testing.assert_array_equal([m.position for _, m in msgs], [c[2][a] for c in tee.commands])
        np.testing.assert_array_equal([m.velocity for _, m in msgs], [c[3][a] for c in tee.commands])
        assert list(msgs[0][1].name) == list(UR_JOINTS)
        # log time = when it was commanded (wall clock); header stamp = execution time
        log = np.array([lt for lt, _ in msgs], dtype=np.int64)
        sent = np.array([c[0] for c in tee.commands], dtype=np.int64)
        assert np.all(log - sent == log[0] - sent[0])
        assert abs(log[-1] - time.time_ns()) < 600e9
        stamps = np.array([M.stamp_to_s(m.header.stamp) for _, m in msgs])
        np.testing.assert_allclose(np.diff(stamps), np.diff(sent) * 1e-9, atol=2e-9)
        assert 0 < stamps[0] < 5.0


def test_measured_joint_states_are_the_state_reports(exec_run):
    from mcap_ros2.decoder import DecoderFactory

    from ilqarm_exec.recording.reader import iter_raw

    run, tee, _, summary, _ = exec_run
    factory, n = DecoderFactory(), defaultdict(int)
    for schema, channel, message in iter_raw(run / "run.mcap"):
        if not channel.topic.endswith("/joint_states/measured"):
            continue
        arm = channel.topic.split("/")[2]
        m = factory.decoder_for("cdr", schema)(message.data)
        # every recorded report is one the executor received (its sequence number), unchanged
        q, qd, recv_ns = tee.states[(arm, message.sequence)]
        assert tuple(m.position) == tuple(q) and tuple(m.velocity) == tuple(qd)
        n[arm] += 1
    for arm in ARMS:
        assert n[arm] > 2000  # 500 Hz per arm for more than 5 s
    assert summary["recorder"]["states"] == sum(n.values())


def test_message_counts_match_summary_and_mcap_statistics(exec_run):
    run, tee, result, summary, _ = exec_run
    data = read_run(run)
    counts = data.counts()
    assert summary["messages"] == counts
    assert summary["message_total"] == sum(counts.values())
    assert mcap_statistics(run / "run.mcap")["channels"] == counts
    assert summary["recorder"]["dropped"] == 0
    assert summary["recorder"]["writer"] == "process"
    assert counts[M.TOPIC_TRACKING] == len(tee.commands)
    assert counts[M.TOPIC_RESULT] == 1 and counts[M.TOPIC_CHECK] == 2  # plan check, start check
    # link frames decimated to 50 Hz of command time (the execution's span also holds the wait
    # for the cell's adapters before the first command)
    span = (tee.commands[-1][0] - tee.commands[0][0]) * 1e-9
    assert 40 * (span - 0.5) < counts[M.TOPIC_TF_COMMANDED] <= 50 * span + 2
    assert counts[M.TOPIC_TF_MEASURED] == counts[M.TOPIC_TF_COMMANDED]
    kinds = [e["kind"] for e in summary["events"]]
    assert kinds[0] == "start" and kinds[-1] == "finish" and "approach" in kinds
    assert summary["execution"]["outcome"] == "succeeded"
    assert summary["mcap_bytes_per_s_execution"] > 0


def test_tracking_error_and_tf(exec_run):
    run, tee, result, summary, problem = exec_run
    data = read_run(run)
    track = [m for _, m in data.get(M.TOPIC_TRACKING)]
    assert [m.phase for m in track] == [c[1] for c in tee.commands]
    stats = summary["tracking_error"]["arms"]
    for a, arm in enumerate(ARMS):
        assert stats[arm]["samples"] > 2000
        # (the mean can exceed the 95th percentile: the error is a few large values at the
        # start and end of the motion and many small ones)
        assert 0 < stats[arm]["mean"] <= stats[arm]["max"] < 0.2
        assert 0 < stats[arm]["p95"] <= stats[arm]["max"]
        err_all = np.array([m.error for m in track]).reshape(len(track), 2, 6)[:, a]
        np.testing.assert_allclose(stats[arm]["max_all_phases"], np.abs(err_all).max(), rtol=1e-9)
        err = np.array([m.error for m in track]).reshape(len(track), 2, 6)[:, a]
        np.testing.assert_allclose(np.max(np.abs(err), axis=1), [m.max_abs[a] for m in track])
    # the commanded link frames are the forward kinematics of the command with the same sequence
    frames = LinkFrames(scene_from_problem(problem))
    tf = data.get(M.TOPIC_TF_COMMANDED)
    lt_to_cmd = {lt: i for i, (lt, _) in enumerate(data.get(M.joint_state_topic("a0", "commanded")))}
    for lt, m in tf[::25]:
        i = lt_to_cmd[lt]
        poses = frames.poses(tee.commands[i][2])
        by_child = {t.child_frame_id: t.transform for t in m.transforms}
        assert len(by_child) == 2 * len(frames.links)
        for a, arm in enumerate(ARMS):
            tr = by_child[f"commanded/{arm}/flange"].translation
            np.testing.assert_allclose([tr.x, tr.y, tr.z], poses[a, -1, :3, 3], atol=1e-12)


def test_execution_rrd(exec_run):
    run, tee, result, summary, _ = exec_run
    assert summary["rrd"]["ok"], summary["rrd"]
    stats = check_rrd_with_cli(run / "run.rrd")
    assert "exec_time" in stats
    rows = rrd_rows(run / "run.rrd")
    n = len(tee.commands)
    for arm in ARMS:
        assert rows[f"/plots/joints/{arm}/commanded"]["rows"] == n
        assert rows[f"/plots/tracking/{arm}"]["rows"] == n
        measured = summary["messages"][M.joint_state_topic(arm, "measured")]
        assert len(rows[f"/{arm}/joint_transforms/wrist_3_joint"]["timelines"]["exec_time"]) == measured
    assert rows["/events"]["rows"] == len(summary["events"])


def test_mcap_convert_yields_joint_state_data_not_blobs(exec_run, tmp_path):
    run, tee, _, _, _ = exec_run
    out = tmp_path / "converted.rrd"
    r = rerun_cli("mcap", "convert", run / "run.mcap", "-o", out)
    assert r.returncode == 0, r.stderr
    rows = rrd_rows(out)
    for arm in ARMS:
        pos = rows[f"/ilqarm/{arm}/joint_states/commanded/position"]
        assert any(c.endswith("Scalars:scalars") for c in pos["columns"]), pos["columns"]
        assert pos["rows"] == len(tee.commands)
    assert any("Transform3D:child_frame" in c for c in rows["/tf"]["columns"])
    blobs = [e for e, v in rows.items() if any("McapMessage:data" in c for c in v["columns"])]
    assert not blobs, f"raw blobs for {blobs}"


# ---------------------------------------------------------------------------------------------
# the encoders and the queue

def test_fast_cdr_encoders_match_mcap_ros2():
    from mcap.records import Schema
    from mcap_ros2._dynamic import serialize_dynamic
    from mcap_ros2.decoder import DecoderFactory

    rng = np.random.default_rng(4)
    lib = {k: serialize_dynamic(k, v)[k] for k, v in M.SCHEMAS.items()}
    fast = M.FastEncoders(UR_JOINTS)
    t_ns = 12_345_678_901
    stamp = {"stamp": M.stamp_ns(t_ns), "frame_id": ""}
    for _ in range(20):
        q, qd = rng.normal(size=6), rng.normal(size=6)
        assert fast.joint_state(t_ns, q.tolist(), qd.tolist()) == lib["sensor_msgs/msg/JointState"](
            M.joint_state(stamp, UR_JOINTS, q, qd))
        err, mx, age = rng.normal(size=12), rng.random(2), rng.random(2)
        for phase in ("plan", "approach", "stopping"):
            assert fast.tracking_error(t_ns, phase, ARMS, 6, err.tolist(), mx.tolist(), age.tolist()) == \
                lib["ilqarm_msgs/msg/TrackingError"]({
                    "header": stamp, "phase": phase, "arm_names": list(ARMS), "dof": 6,
                    "error": err.tolist(), "max_abs": mx.tolist(), "state_age": age.tolist()})
        poses = np.tile(np.eye(4), (5, 1, 1))
        for T in poses:
            Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            T[:3, :3] = Q * np.sign(np.linalg.det(Q))
            T[:3, 3] = rng.normal(size=3)
        children = [f"a{i}/link_{i}" for i in range(5)]
        data = fast.tf(t_ns, "world", children, poses)
        assert data == lib["tf2_msgs/msg/TFMessage"](M.tf_message(
            {"stamp": M.stamp_ns(t_ns), "frame_id": "world"}, list(zip(children, poses))))
    # and mcap_ros2 decodes them
    dec = DecoderFactory().decoder_for("cdr", Schema(id=1, name="tf2_msgs/msg/TFMessage",
                                                     encoding="ros2msg", data=M.TF_MESSAGE.encode()))
    m = dec(data)
    assert [t.child_frame_id for t in m.transforms] == children
    x = m.transforms[3].transform.rotation
    R = poses[3][:3, :3]
    quat = np.array([x.x, x.y, x.z, x.w])
    qx, qy, qz, qw = quat
    R2 = np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                   [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                   [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])
    np.testing.assert_allclose(R2, R, atol=1e-12)


def test_a_full_queue_counts_drops(tmp_path):
    rec = RunRecorder(tmp_path / "run", "drops", "test", queue_size=50, rrd=False)
    rec.begin_execution(ARMS)
    q = np.zeros((2, 6))
    for _ in range(5000):
        rec.on_command(time.monotonic_ns(), "plan", q, q, q)
    s = rec.close()
    recorded = s["messages"].get(M.joint_state_topic("a0", "commanded"), 0)
    assert s["recorder"]["dropped"] > 0
    assert recorded + s["recorder"]["dropped"] == 5000
    assert s["recorder"]["enqueued"] == recorded + 1  # + exec_begin


# ---------------------------------------------------------------------------------------------
# writer processes started ahead (WriterPool)

def process_gone(pid: int) -> bool:
    """No such process, or only its zombie (not ours to reap)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def wait_gone(pids, timeout: float) -> list[int]:
    """The pids still running after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    left = [p for p in pids if not process_gone(p)]
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = [p for p in left if not process_gone(p)]
    return left


def test_a_pool_hands_over_a_started_writer_and_starts_the_next(tmp_path):
    from ilqarm_exec.recording.writer_process import (
        IDLE_WRITER_NICE,
        WRITER_NICE,
        WriterPool,
        may_raise_priority,
    )

    pool = WriterPool()
    try:
        pool.prestart()
        assert pool.wait_started(60)
        (spare,) = pool.pids()
        if may_raise_priority():  # its start-up yielded to everything else
            assert os.getpriority(os.PRIO_PROCESS, spare) == IDLE_WRITER_NICE
        rec = RunRecorder(tmp_path / "run", "pooled", "test", writer="process", pool=pool, rrd=False)
        assert rec.writer_pid == spare
        assert os.getpriority(os.PRIO_PROCESS, spare) == WRITER_NICE  # recording: as any writer
        (replacement,) = pool.pids()  # the next run's writer, started by the recorder
        assert replacement != spare
        rec.begin_execution(ARMS)
        q = np.zeros((2, 6))
        for _ in range(100):
            rec.on_command(time.monotonic_ns(), "plan", q, q, q)
        s = rec.close()
        assert s["messages"][M.joint_state_topic("a0", "commanded")] == 100
        assert s["recorder"]["writer_spare"] is True and not s["recorder"]["errors"]
        assert mcap_statistics(tmp_path / "run" / "run.mcap") is not None
        assert process_gone(spare)  # reaped by close()
        assert not process_gone(replacement)
    finally:
        pool.close()
    assert process_gone(replacement) and pool.pids() == []
    with pytest.raises(RuntimeError):
        pool.take()


_SPARE_OWNER = """
import os, sys, time
from ilqarm_exec.recording.writer_process import WriterPool
pool = WriterPool()
pool.prestart()
assert pool.wait_started(60)
holder = 0
if sys.argv[1] == "leaked-pipe":  # a child that keeps the spare's stdin open (fork, no exec)
    holder = os.fork()
    if holder == 0:
        time.sleep(60)
        os._exit(0)
try:
    print(pool.pids()[0], holder, flush=True)
    if sys.argv[1] != "exit":
        time.sleep(60)
except KeyboardInterrupt:  # Ctrl-C: a normal exit (the pool closes at exit)
    sys.exit(130)
"""


@pytest.mark.parametrize("end", ["exit", "sigint", "sigterm", "sigkill", "leaked-pipe"])
def test_a_spare_writer_never_outlives_its_parent(end):
    """However the process owning a pool ends (normal exit; Ctrl-C to its process group, which
    the writer ignores; SIGTERM and SIGKILL, which run no clean-up; SIGKILL while a forked
    child still holds the spare's stdin), the idle spare exits by itself."""
    proc = subprocess.Popen([sys.executable, "-c", _SPARE_OWNER, end], env=ENV, cwd=ROOT,
                            stdout=subprocess.PIPE, text=True, start_new_session=True)
    holder = 0
    try:
        spare, holder = map(int, proc.stdout.readline().split())
        assert not process_gone(spare)
        if end == "sigint":
            os.killpg(proc.pid, signal.SIGINT)  # like Ctrl-C: the owner and the spare
        elif end != "exit":
            proc.send_signal({"sigterm": signal.SIGTERM}.get(end, signal.SIGKILL))
        proc.wait(30)
        assert wait_gone([spare], 10) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        if holder and not process_gone(holder):
            os.kill(holder, signal.SIGKILL)
        proc.stdout.close()


# ---------------------------------------------------------------------------------------------
# crash safety: SIGKILL, SIGINT

def _start_run(tmp_path: Path, commands: int = 300) -> tuple[subprocess.Popen, Path]:
    """``ilqarm run`` in its own process group, returned once the MCAP on disk (read as it
    grows) holds ``commands`` commands of each arm: the motion is under way."""
    topic = M.joint_state_topic("a1", "commanded")
    log_dir = tmp_path / "logs"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ilqarm_exec", "run", "--log-dir", str(log_dir)], cwd=ROOT,
        env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)  # its own process group: the run, its writer, its cell
    lines: list[str] = []
    try:
        wait_line(proc, "executing", 60, lines)
        deadline = time.monotonic() + 30
        while proc.poll() is None:
            assert time.monotonic() < deadline, "".join(lines)
            mcaps = list(log_dir.rglob("run.mcap"))
            if mcaps and len(read_run(mcaps[0], topics=[topic]).get(topic)) >= commands:
                return proc, log_dir
            time.sleep(0.05)
    except BaseException:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    out = proc.stdout.read()
    proc.stdout.close()
    raise AssertionError(f"ilqarm run ended before the motion was under way: {''.join(lines)}{out}")


def test_sigkill_mid_execution_then_logs_recover(tmp_path):
    proc, log_dir = _start_run(tmp_path)  # well into the motion
    time.sleep(0.3)
    killed_ns = time.time_ns()
    os.killpg(proc.pid, signal.SIGKILL)  # the run, its writer process and its simulated cell
    proc.wait(10)
    proc.stdout.close()
    run = only_run(log_dir)
    assert json.loads((run / "summary.json").read_text())["outcome"] == "running"
    assert mcap_statistics(run / "run.mcap") is None  # no summary section: the writer was killed
    r = ilqarm("logs", "recover", run.name, "--log-dir", log_dir)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "recovered" in r.stdout
    data = read_run(run)
    assert data.complete
    commanded = data.get(M.joint_state_topic("a0", "commanded"))
    assert len(commanded) > 200
    lost_s = (killed_ns - commanded[-1][0]) * 1e-9
    print(f"SIGKILL: the last recovered command was logged {lost_s * 1e3:.0f} ms before the kill")
    assert 0 <= lost_s <= 0.5
    for topic in (M.joint_state_topic("a1", "measured"), M.TOPIC_TRACKING):
        assert (killed_ns - data.get(topic)[-1][0]) * 1e-9 <= 0.5
    stats = mcap_statistics(run / "run.mcap")
    assert stats is not None and stats["channels"] == data.counts()
    s = json.loads((run / "summary.json").read_text())
    assert s["recovered"] and s["outcome"] == "incomplete" and s["messages"] == data.counts()
    assert s["rrd"]["ok"]
    check_rrd_with_cli(run / "run.rrd")
    assert (run / "run.mcap.orig").exists()
    listing = ilqarm("logs", "list", "--log-dir", log_dir)
    assert run.name in listing.stdout and "incomplete (recovered)" in listing.stdout


def test_sigint_mid_execution_finalizes_both_files(tmp_path):
    from mcap.reader import make_reader

    proc, log_dir = _start_run(tmp_path)
    os.kill(proc.pid, signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 5, out  # aborted: a synchronized stop
    assert "cancelled (SIGINT)" in out and "recorded" in out
    run = only_run(log_dir)
    with open(run / "run.mcap", "rb") as f:
        summary = make_reader(f).get_summary()  # a valid MCAP with its summary section
    assert summary is not None and summary.statistics.message_count > 1000
    data = read_run(run)
    result = data.get(M.TOPIC_RESULT)[-1][1]
    assert result.outcome == "aborted" and "SIGINT" in result.reason
    kinds = [m.kind for _, m in data.get(M.TOPIC_EVENTS)]
    assert kinds[-2:] == ["cancel", "finish"]
    s = json.loads((run / "summary.json").read_text())
    assert s["outcome"] == "aborted" and s["messages"] == data.counts() and s["rrd"]["ok"]
    check_rrd_with_cli(run / "run.rrd")
    for name in ("plan.json", "execution.json"):
        assert (run / name).exists()


def test_sigkill_of_the_executor_alone_leaves_a_writer_that_finishes_the_mcap(tmp_path):
    proc, log_dir = _start_run(tmp_path)
    try:
        killed_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)  # only the executor: its writer process lives on
        proc.wait(10)
        run = only_run(log_dir)
        deadline = time.monotonic() + 30
        while json.loads((run / "summary.json").read_text())["outcome"] == "running":
            assert time.monotonic() < deadline, "the writer process did not finish the MCAP"
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the orphaned simulated cell
        proc.stdout.close()
    s = json.loads((run / "summary.json").read_text())
    assert s["outcome"] == "incomplete"
    stats = mcap_statistics(run / "run.mcap")  # finished: a summary section, without recovery
    data = read_run(run)
    assert stats is not None and stats["channels"] == data.counts() == s["messages"]
    commanded = data.get(M.joint_state_topic("a1", "commanded"))
    assert len(commanded) > 100
    assert (killed_ns - commanded[-1][0]) * 1e-9 <= 0.5  # only what was still in the executor


def test_link_frames_are_the_planners_forward_kinematics():
    from planner.kinematics import forward_kinematics
    from planner.problem import load_problem
    from planner.robot import base_transform

    problem = load_problem(CROSS)
    frames = LinkFrames(scene_from_problem(problem))  # placements passed in: no pinocchio needed
    q = np.random.default_rng(7).uniform(-3, 3, size=(9, 2, 6))
    bases = np.array([base_transform(a.base) for a in problem.arms])
    ref = forward_kinematics(problem.robot, bases, q).poses
    poses = frames.poses(q)
    np.testing.assert_allclose(poses[..., :7, :, :], ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(poses[..., 7, :, :], ref[..., 6, :, :] @ problem.robot.flange_placement,
                               rtol=0, atol=1e-14)
    assert frames.links[0] == "base_link" and frames.links[-1] == "flange" and len(frames.links) == 8
