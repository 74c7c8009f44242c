"""`ilqarm serve` end to end: the service in a subprocess (embedded PyBullet cell, real Zenoh on
127.0.0.1), driven by RemoteClient. Plan, run, status, busy on a concurrent execute, cancel
mid-motion (the arms stop; the run folder records the cancel and the requests), bad requests.
Every wait is bounded. Ports 7600-7649.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hw_adapters import zenoh_session as zs
from ilqarm_exec.recording import read_run
from ilqarm_exec.remote import service as S
from ilqarm_exec.remote.client import RemoteClient, RemoteError, ServiceUnavailable, StatusLog
from tests.support import end_process

ROOT = Path(__file__).resolve().parents[1]
PROBLEM = ROOT / "configs" / "problems" / "dual_ur5e_cross.toml"
CELL = "dual_ur5e"
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
SERVICE_PORT, CELL_PORT = 7601, 7602


def start_service(tmp: Path, service_port: int, cell_port: int, extra=()) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ilqarm_exec", "serve", "--problem", str(PROBLEM),
           "--service-port", str(service_port), "--port", str(cell_port), "--log-dir", str(tmp),
           *extra]
    return subprocess.Popen(cmd, env=ENV, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT)


def stop_service(proc: subprocess.Popen) -> str:
    end_process(proc, timeout=20)
    return proc.stdout.read() if proc.stdout else ""


def connect(port: int, timeout: float = 40.0, **kwargs) -> RemoteClient:
    """A client once the service answers and its adapters are ready (state idle)."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            client = RemoteClient(CELL, zs.loopback_endpoint(port), connect_timeout=1.0, **kwargs)
        except ServiceUnavailable as exc:
            last = exc
            time.sleep(0.2)
            continue
        try:
            while time.monotonic() < deadline:
                try:
                    if client.status(timeout=2.0)["state"] == "idle":
                        return client
                except ServiceUnavailable as exc:
                    last = exc
                time.sleep(0.1)
        except BaseException:
            client.close()
            raise
        client.close()
    raise AssertionError(f"service not ready within {timeout} s: {last}")


def joints(status) -> np.ndarray:
    return np.array([a["q"] for a in status["arms"]])


def reversed_problem() -> dict:
    text = PROBLEM.read_text()
    import tomllib

    raw = tomllib.loads(text)
    for arm in raw["arms"]:
        arm["start"], arm["goal"] = arm["goal"], arm["start"]
    raw["name"] = "cross_back"
    return raw


def writer_processes(pid: int) -> list[int]:
    """The recorder writer processes that process ``pid`` started (any of its threads)."""
    children = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            children.update(int(c) for c in (task / "children").read_text().split())
        except FileNotFoundError:
            pass
    found = []
    for child in children:
        try:
            if b"writer_child_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                found.append(child)
        except FileNotFoundError:
            pass
    return found


def final_summary(run_dir: Path, timeout: float = 20.0) -> dict:
    """A job's summary.json once its recorder has closed (the job's slot is freed, and its
    reply sent, before that)."""
    deadline = time.monotonic() + timeout
    while True:
        summary = json.loads((run_dir / "summary.json").read_text())
        if summary["outcome"] != "running" or time.monotonic() > deadline:
            return summary
        time.sleep(0.05)


def process_gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("service-logs")
    proc = start_service(tmp, SERVICE_PORT, CELL_PORT)
    try:
        client = connect(SERVICE_PORT)
    except BaseException:
        print(stop_service(proc))
        raise
    yield proc, client, tmp
    client.close()
    # the journal's and the next job's spare; the last job's own writer may still be writing its
    # files after the reply (under load): give it a bounded moment to finish
    deadline = time.monotonic() + 10
    writers = writer_processes(proc.pid)
    while len(writers) > 2 and time.monotonic() < deadline:
        time.sleep(0.1)
        writers = writer_processes(proc.pid)
    out = stop_service(proc)  # SIGTERM
    assert proc.returncode == 0, out
    assert len(writers) == 2, (writers, out)
    deadline = time.monotonic() + 10
    while not all(process_gone(w) for w in writers):
        assert time.monotonic() < deadline, f"writer processes outlived the service: {writers}"
        time.sleep(0.05)


def test_status_reports_idle_and_the_joint_states(service):
    _, client, _ = service
    status = client.status()
    assert status["state"] == "idle" and status["cell"] == CELL and status["job"] is None
    start = np.array([[2.342, -1.9, 1.9, -1.571, -1.571, 0.0]] * 2)
    assert np.allclose(joints(status), start, atol=1e-3)
    assert [a["status"] for a in status["arms"]] == ["IDLE", "IDLE"]


def test_plan_run_busy_cancel(service):
    proc, client, tmp = service
    log = StatusLog()
    sub = client.watch(log)
    try:
        # plan (JSON problem body): a plan id and the plan, nothing moved
        before = joints(client.status())
        planned = client.plan(PROBLEM)
        assert planned["success"] and planned["plan_id"] in client.status()["plans"]
        assert np.allclose(joints(client.status()), before, atol=1e-6)
        assert (Path(planned["run_dir"]) / "plan.json").exists()

        # execute it without waiting, then a concurrent execute: busy, never a second motion
        started = client.execute(plan_id=planned["plan_id"], wait=False, timeout=30)
        assert started["accepted"] and client.status()["state"] == "executing"
        with pytest.raises(RemoteError) as busy:
            client.execute(plan_id=planned["plan_id"], timeout=10)
        assert busy.value.code == "busy"
        status = client.wait_idle(30)
        assert status["last_result"]["outcome"] == "succeeded", status["last_result"]
        assert final_summary(Path(started["run_dir"]))["recorder"]["writer_spare"] is True  # started ahead
        assert np.allclose(joints(status), [[3.942, -1.9, 1.9, -1.571, -1.571, 0.0]] * 2, atol=0.01)

        # run the way back (TOML text body), waiting for the end
        back = reversed_problem()
        result = client.run(back, timeout=120)
        assert result["outcome"] == "succeeded" and result["planned"]["success"], result
        assert np.allclose(joints(client.status()), [[2.342, -1.9, 1.9, -1.571, -1.571, 0.0]] * 2, atol=0.01)

        # cancel mid-motion: the arms stop, the run folder records the cancel and the requests
        replies: dict = {}
        runner = threading.Thread(target=lambda: replies.update(
            run=client.call("run", json.dumps({"problem": PROBLEM.read_text()}), timeout=120)))
        runner.start()
        deadline = time.monotonic() + 60
        start = joints(client.status())
        while np.max(np.abs(joints(client.status()) - start)) < 0.3:  # well under way
            assert time.monotonic() < deadline, "the run never got under way"
            time.sleep(0.05)
        moving = joints(client.status())
        cancel = client.cancel("test cancel")
        runner.join(30)
        assert cancel["cancelled"] and cancel["ended"] and cancel["outcome"] == "cancelled"
        assert replies["run"]["outcome"] == "cancelled"
        status = client.status()
        assert status["state"] == "idle"
        q = joints(status)
        assert np.max(np.abs(q - moving)) < 0.5  # stopped on the way, not at either end
        assert np.max(np.abs(q[:, 0] - 2.342)) > 0.05 and np.max(np.abs(q[:, 0] - 3.942)) > 0.05
        deadline = time.monotonic() + 2.0  # the adapters come to rest after the last command
        while np.max(np.abs([a["qd"] for a in status["arms"]])) >= 1e-3:
            assert time.monotonic() < deadline, "the arms did not come to rest"
            time.sleep(0.05)
            status = client.status()
        q = joints(status)
        time.sleep(0.3)
        assert np.allclose(joints(client.status()), q, atol=1e-6)  # and stay there
        run_dir = Path(cancel["run_dir"])
        summary = final_summary(run_dir)
        assert summary["outcome"] == "cancelled"
        assert [e["kind"] for e in summary["events"]].count("cancel") == 1
        data = read_run(run_dir / "run.mcap", [
            "/ilqarm/execution/events", "/ilqarm/service/request", "/ilqarm/service/reply"])
        events = data.get("/ilqarm/execution/events")
        assert any(m.kind == "cancel" and "test cancel" in m.detail for _, m in events)
        requests = {m.service for _, m in data.get("/ilqarm/service/request")}
        replied = {m.service: m for _, m in data.get("/ilqarm/service/reply")}
        assert {"run", "cancel"} <= requests and {"run", "cancel"} <= set(replied)
        assert replied["cancel"].ok
        assert json.loads(replied["run"].reply_json)["result"]["outcome"] == "cancelled"
    finally:
        sub.undeclare()
    kinds = [e["kind"] for e in log.events()]
    assert {"start", "cancel", "finish"} <= set(kinds)


def test_bad_requests_get_errors_and_no_motion(service):
    _, client, _ = service
    before = joints(client.status())
    cases = [
        ("plan", b"\xff\xfe", "bad_request"),
        ("plan", b"name = 'x'\n[[arms]]\nname = 3", "bad_problem"),
        ("run", json.dumps({"problem": {"arms": []}, "bogus": 1}).encode(), "bad_request"),
        ("execute", b"[]", "bad_request"),
        ("execute", json.dumps({"plan_id": "nope"}).encode(), "unknown_plan"),
        ("execute", json.dumps({"plan": {"arms": "x", "dt": 0.1}}).encode(), "bad_plan"),
        ("status", b"{\"bogus\": true}", "bad_request"),
        ("cancel", b"x" * (S.MAX_REQUEST_BYTES["cancel"] + 1), "too_large"),
        ("execute", b" " * (S.MAX_REQUEST_BYTES["execute"] + 1), "too_large"),
    ]
    for service_name, payload, code in cases:
        reply = client.request(service_name, payload, timeout=20)
        assert not reply.ok and reply.data["error"]["code"] == code, (service_name, reply.data)
    # a plan that does not start where the arms are: rejected by the executor's start check
    planned = client.plan(reversed_problem())
    with pytest.raises(RemoteError) as rejected:
        client.execute(planned["plan"], timeout=30)
    assert rejected.value.code == "rejected" and "start" in rejected.value.message
    # a colliding plan (both arms straight through each other) is refused by the validator
    plan = planned["plan"]
    for arm in plan["arms"]:
        q0, q1 = np.array(arm["q"][0]), np.array(arm["q"][-1])
        arm["q"] = [list(q1 + (q0 - q1) * k / (len(arm["q"]) - 1)) for k in range(len(arm["q"]))]
    with pytest.raises(RemoteError) as collides:
        client.execute(plan, timeout=30)
    assert collides.value.code == "rejected"
    status = client.status()
    assert status["state"] == "idle" and np.allclose(joints(status), before, atol=1e-6)


def test_stop_holds_the_adapters_until_the_next_motion(service):
    _, client, _ = service
    stopped = client.stop("test stop")
    assert stopped["stopped"] and stopped["cancelled"] is False
    assert set(stopped["adapters"].values()) == {"STOPPED"}
    status = client.status()
    assert status["state"] == "idle" and {a["status"] for a in status["arms"]} == {"STOPPED"}
    # plan from wherever the arms are back to the default start: the run resets the adapters
    here = joints(status)
    import tomllib

    raw = tomllib.loads(PROBLEM.read_text())
    for arm, q in zip(raw["arms"], here):
        arm["goal"], arm["start"] = arm["start"], [float(v) for v in q]
    raw["name"] = "home"
    result = client.run(raw, timeout=120)
    assert result["outcome"] == "succeeded", result
    assert np.allclose(joints(client.status()), [[2.342, -1.9, 1.9, -1.571, -1.571, 0.0]] * 2, atol=0.01)


def test_run_from_measured_plans_from_where_the_arms_are(service):
    """After a stop the arms are wherever they stopped: a run with ``from_measured`` plans from
    the measured states (the file's starts are ignored); without it the same file is refused."""
    _, client, _ = service
    import tomllib

    here = joints(client.status())
    raw = tomllib.loads(PROBLEM.read_text())
    for arm in raw["arms"]:  # a start that is not where the arms are
        arm["start"] = [float(v) + 0.3 for v in arm["start"]]
    raw["name"] = "from_here"
    with pytest.raises(RemoteError) as mismatch:
        client.run(raw, timeout=60)
    assert mismatch.value.code == "start_mismatch"
    assert np.allclose(joints(client.status()), here, atol=1e-6)
    with pytest.raises(RemoteError) as bad:
        client.call("run", {"problem": raw, "from_measured": "yes"}, timeout=30)
    assert bad.value.code == "bad_request" and bad.value.field == "from_measured"
    result = client.run(raw, from_measured=True, timeout=120)
    assert result["outcome"] == "succeeded", result
    goal = np.array([arm["goal"] for arm in raw["arms"]])
    assert np.allclose(joints(client.status()), goal, atol=0.01)
    back = client.run(reversed_problem(), from_measured=True, timeout=120)  # and home again
    assert back["outcome"] == "succeeded", back


def test_a_world_update_re_solves_the_running_run_and_is_recorded(service):
    """issue 16 over the service: ``update`` while a ``run`` moves splices a re-solve in (no
    stop); a bad update is an error reply naming the field and changes nothing; with no run
    moving there is nothing to update."""
    import tomllib

    _, client, _ = service
    with pytest.raises(RemoteError) as idle:
        client.update({"goals": {"a1": [3.6, -1.7, 1.7, -1.571, -1.571, 0.3]}})
    assert idle.value.code == "no_motion"

    def toward_the_other_end():  # the cross problem or its reverse, from where the arms are
        return reversed_problem() if joints(client.status())[0, 0] > 3.0 else tomllib.loads(PROBLEM.read_text())

    raw = toward_the_other_end()
    raw["name"] = "updated_run"
    goal_a1 = [float(v) + d for v, d in zip(raw["arms"][1]["goal"], (-0.3, 0.15, -0.15, 0, 0, 0.3))]
    assert client.run(raw, wait=False, timeout=120)["accepted"]
    time.sleep(0.5)
    with pytest.raises(RemoteError) as bad:
        client.update({"goals": {"a7": goal_a1}})
    assert bad.value.code == "bad_update" and bad.value.field == "update.goals.a7"
    outcome = client.update({"goals": {"a1": goal_a1}}, timeout=30)
    assert outcome["verdict"] == "spliced", outcome
    status = client.wait_idle(60)
    last = status["last_result"]
    assert last["outcome"] == "succeeded", last
    assert np.allclose(joints(status)[1], goal_a1, atol=0.01)  # a1 at its new goal
    assert np.allclose(joints(status)[0], raw["arms"][0]["goal"], atol=0.01)
    summary = final_summary(Path(last["run_dir"]))
    kinds = [e["kind"] for e in summary["events"]]
    # the bad update: refused (a "resolve" event only); the good one: update, splice, resolve;
    # a re-solve that came too late for its knot (a loaded host) is tried once more from a later
    # knot: one more splice_refused and resolve each time
    retries = kinds.count("splice_refused")
    assert all(e["detail"].startswith("too late") for e in summary["events"]
               if e["kind"] == "splice_refused"), summary["events"]
    assert (kinds.count("update"), kinds.count("splice"), kinds.count("resolve")) == (1, 1, 2 + retries), kinds
    # the re-solved plan is recorded beside the one the run started with, at its splice's time,
    # and drawn in Rerun from then on
    from ilqarm_exec.recording import ros2_msgs as M
    from tests.support import rrd_rows

    data = read_run(Path(last["run_dir"]))
    started, spliced = data.get(M.TOPIC_PLAN), data.get(M.TOPIC_SPLICED)
    assert len(started) == 1 and len(spliced) == 1
    first, new = started[0][1], spliced[0][1]
    knot = int(new.route.split("@")[1].split(":")[0])
    splice_t = next(e["t_s"] for e in summary["events"] if e["kind"] == "splice")
    assert abs(M.stamp_to_s(new.header.stamp) - splice_t) < 1.0
    shape = (new.knots, new.arms, new.dof)
    assert np.array_equal(np.reshape(new.q, shape)[:knot + 1],
                          np.reshape(first.q, (first.knots, first.arms, first.dof))[:knot + 1])
    assert np.allclose(np.reshape(new.q, shape)[-1, 1], goal_a1, atol=0.05)
    from ilqarm_exec.recording.rerun_view import make_rrd

    rrd = Path(last["run_dir"]) / "replay.rrd"  # (the service records MCAP only; `ilqarm replay` draws it)
    made = make_rrd(Path(last["run_dir"]) / "run.mcap", rrd)
    assert made["ok"] and made["spliced_plans"] == 1, made
    rows = rrd_rows(rrd)
    for arm in ("a0", "a1"):
        assert len(rows[f"/plan/in_force/{arm}/flange_path"]["timelines"]["exec_time"]) == 2  # start, splice
    back = client.run(toward_the_other_end(), from_measured=True, timeout=120)
    assert back["outcome"] == "succeeded", back


def test_client_without_service_fails_clearly():
    t0 = time.monotonic()
    with pytest.raises(ServiceUnavailable, match="cannot connect"):
        RemoteClient(CELL, zs.loopback_endpoint(7649), connect_timeout=1.0)
    assert time.monotonic() - t0 < 5.0
    out = subprocess.run([sys.executable, "-m", "ilqarm_exec", "remote", "--connect",
                          zs.loopback_endpoint(7649), "status"], env=ENV, capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 6 and "cannot connect" in out.stderr


def test_serve_refuses_a_network_address_without_authentication(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ilqarm_exec", "serve", "--listen", "tcp/0.0.0.0:7648",
                          "--log-dir", str(tmp_path)], env=ENV, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "without authentication" in out.stderr
    assert not list(tmp_path.iterdir())  # nothing started, nothing recorded
