"""The service's security with the shipped configs (copied, with test credentials/certificates):
user/password authentication and access control (service-auth.json5), TLS with client
certificates (service-tls.json5, certificates from auth/make-certs.sh), and a property-based
test throwing malformed and oversized requests at every service. The service runs in a
subprocess on 127.0.0.1; every wait is bounded. Ports 7650-7699.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_service import CELL, ENV, PROBLEM, ROOT, connect, joints, start_service, stop_service

from hw_adapters import zenoh_session as zs
from ilqarm_exec.remote import service as S
from ilqarm_exec.remote.client import RemoteClient, ServiceUnavailable

ZENOH = ROOT / "configs" / "zenoh"
AUTH_PORT, AUTH_CELL_PORT, TLS_PORT, TLS_CELL_PORT = 7651, 7652, 7653, 7654
OPERATOR, VIEWER = ("operator", "op-7d1f"), ("viewer", "view-39ac")
MOTION_SERVICES = ("plan", "execute", "run", "cancel", "stop", "update")


def auth_config(tmp: Path) -> Path:
    """service-auth.json5 next to a credentials file with real (test) passwords."""
    shutil.copy(ZENOH / "service-auth.json5", tmp / "service-auth.json5")
    (tmp / "auth").mkdir(exist_ok=True)
    (tmp / "auth" / "credentials.txt").write_text(f"{OPERATOR[0]}:{OPERATOR[1]}\n{VIEWER[0]}:{VIEWER[1]}\n")
    return tmp / "service-auth.json5"


@pytest.fixture(scope="module")
def auth_service(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("auth")
    config = auth_config(tmp)
    proc = start_service(tmp, AUTH_PORT, AUTH_CELL_PORT,
                         ["--service-config", str(config), "--listen", zs.loopback_endpoint(AUTH_PORT)])
    try:
        operator = connect(AUTH_PORT, credentials=OPERATOR)
    except BaseException:
        print(stop_service(proc))
        raise
    yield proc, operator
    operator.close()
    out = stop_service(proc)
    assert proc.returncode == 0, out


def test_no_or_wrong_credentials_cannot_see_the_service(auth_service):
    proc, operator = auth_service
    before = joints(operator.status())
    for credentials in (None, ("operator", "wrong"), ("nobody", OPERATOR[1])):
        with pytest.raises(ServiceUnavailable, match="cannot connect|no connection"):
            RemoteClient(CELL, zs.loopback_endpoint(AUTH_PORT), connect_timeout=1.0, credentials=credentials)
    out = subprocess.run([sys.executable, "-m", "ilqarm_exec", "remote", "--connect",
                          zs.loopback_endpoint(AUTH_PORT), "run", str(PROBLEM)],
                         env=ENV, capture_output=True, text=True, timeout=30)
    assert out.returncode == 6, out.stderr
    status = operator.status()
    assert status["state"] == "idle" and np.allclose(joints(status), before, atol=1e-6)
    assert proc.poll() is None


def test_viewer_may_read_status_but_not_move(auth_service):
    _, operator = auth_service
    before = joints(operator.status())
    plan = operator.plan(PROBLEM)  # the operator may plan (and so could execute this plan)
    assert plan["success"]
    with RemoteClient(CELL, zs.loopback_endpoint(AUTH_PORT), credentials=VIEWER) as viewer:
        status = viewer.status()
        assert status["state"] == "idle" and plan["plan_id"] in status["plans"]
        bodies = {"plan": PROBLEM.read_text(), "run": PROBLEM.read_text(),
                  "execute": json.dumps({"plan_id": plan["plan_id"]}), "cancel": "", "stop": "",
                  "update": json.dumps({"update": {"remove": ["x"]}})}
        for service in MOTION_SERVICES:
            t0 = time.monotonic()
            with pytest.raises(ServiceUnavailable, match="no reply"):
                viewer.request(service, bodies[service].encode(), timeout=2.0)
            assert time.monotonic() - t0 < 3.0
        # wildcards do not get around the access control
        assert list(viewer.session.get(f"ilqarm/{CELL}/srv/**", payload=b"{}", timeout=1.0)) == []
    time.sleep(0.5)  # any motion would have started by now
    status = operator.status()
    assert status["state"] == "idle" and status["job"] is None
    assert np.allclose(joints(status), before, atol=1e-6)
    assert all(a["status"] == "IDLE" for a in status["arms"])  # not even a stop reached them


def test_example_passwords_are_refused_at_start_up(tmp_path):
    out = subprocess.run([sys.executable, "-m", "ilqarm_exec", "serve", "--no-sim", "--service-config",
                          str(ZENOH / "service-auth.json5"), "--log-dir", str(tmp_path)],
                         env=ENV, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "example password" in out.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_tls_client_certificates_and_common_name_acl(tmp_path):
    certs = tmp_path / "auth" / "certs"
    subprocess.run(["bash", str(ZENOH / "auth" / "make-certs.sh"), str(certs), "127.0.0.1",
                    "operator", "viewer"], check=True, capture_output=True, timeout=60)
    (certs / "other").mkdir()  # a client with a certificate from another CA
    subprocess.run(["bash", str(ZENOH / "auth" / "make-certs.sh"), str(certs / "other"), "127.0.0.1",
                    "operator"], check=True, capture_output=True, timeout=60)
    for name in ("service-tls.json5", "client-tls.json5"):
        shutil.copy(ZENOH / name, tmp_path / name)
    endpoint = f"tls/127.0.0.1:{TLS_PORT}"
    proc = subprocess.Popen([sys.executable, "-m", "ilqarm_exec", "serve", "--no-sim",
                             "--ready-timeout", "0.1",
                             "--service-config", str(tmp_path / "service-tls.json5"), "--listen", endpoint,
                             "--port", str(TLS_CELL_PORT), "--log-dir", str(tmp_path)],
                            env=ENV, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    client_config = tmp_path / "client-tls.json5"

    def client(cert: str | None, ca: Path = certs):
        config = tmp_path / f"client-{cert}.json5"
        text = client_config.read_text()
        if cert is None:
            text = text.replace('connect_certificate: "auth/certs/operator.pem",', "").replace(
                'connect_private_key: "auth/certs/operator.key",', "")
        else:
            text = text.replace("auth/certs/operator", str(ca / cert))
        config.write_text(text)
        return RemoteClient(CELL, endpoint, config, connect_timeout=2.0)

    try:
        deadline = time.monotonic() + 40
        while True:
            try:
                operator = client("operator")
                break
            except ServiceUnavailable:
                assert proc.poll() is None and time.monotonic() < deadline, "TLS service did not start"
                time.sleep(0.3)
        with operator:
            status = operator.status(timeout=5)
            assert status["cell"] == CELL  # no adapters were started for this service:
            assert status["state"] == "faulted" and "no adapter" in status["fault"]
            reply = operator.request("execute", b"{}", timeout=5)  # reaches the service: an error reply
            assert reply.data["error"]["code"] == "bad_request"
        with client("viewer") as viewer:
            assert viewer.status(timeout=5)["cell"] == CELL
            with pytest.raises(ServiceUnavailable, match="no reply"):
                viewer.request("execute", b"{}", timeout=2.0)
        for bad in (lambda: client(None), lambda: client("operator", certs / "other")):
            with pytest.raises(ServiceUnavailable):
                bad()
        assert proc.poll() is None
    finally:
        out = stop_service(proc)
    assert proc.returncode == 0, out


# ---------------------------------------------------------------------------------------------
# property-based: malformed and oversized requests never move an arm nor kill the service

def _problem_table() -> dict:
    import tomllib

    return tomllib.loads(PROBLEM.read_text())


# Values that make any field they replace invalid (wrong type, length, range, or not finite).
INVALID = st.sampled_from([None, "x", [], {}, True, [1.0] * 7, [100.0] * 6, [float("nan")] * 6,
                           [1e309] * 6, ["a"] * 6, -1.0, float("nan")])


@st.composite
def broken_problem(draw) -> bytes:
    """A copy of the default problem with one field made invalid (never a valid problem)."""
    raw = _problem_table()
    where = draw(st.sampled_from(["dt", "horizon", "start", "goal", "base", "duplicate", "arms",
                                  "extra", "arm_extra", "obstacle"]))
    value = draw(INVALID)
    if where in ("dt", "horizon", "arms"):
        raw[where] = value
    elif where in ("start", "goal", "base"):
        # (a float becomes five of it: six of -1.0 would be a valid start or goal, and a run of it moves the arms)
        raw["arms"][draw(st.integers(0, 1))][where] = value if not isinstance(value, float) else [value] * 5
    elif where == "duplicate":
        raw["arms"][1]["name"] = raw["arms"][0]["name"]
    elif where == "extra":
        raw[draw(st.text(min_size=1, max_size=8).filter(lambda k: k not in raw))] = 1
    elif where == "arm_extra":
        raw["arms"][0]["speed"] = 1.0
    else:
        raw["obstacles"] = [{"type": "box", "center": [0.0, 0.0, 0.3], "size": value}]
    if draw(st.booleans()):
        return json.dumps({"problem": raw, "time_limit": 1.0}, allow_nan=True).encode()
    return json.dumps(raw, allow_nan=True).encode()


@st.composite
def broken_plan(draw) -> bytes:
    arms = [{"name": n, "q": [[draw(st.floats(-10, 10))] * 6] * 3, "qd": [[0.0] * 6] * 3,
             "qdd": [[0.0] * 6] * 2} for n in ("a0", "a1")]
    plan = {"dt": draw(st.sampled_from([0.1, -1.0, 0.0, "x"])), "arms": arms, "success": True}
    mutation = draw(st.sampled_from(["shape", "nan", "names", "none", "id"]))
    if mutation == "shape":
        arms[0]["q"] = arms[0]["q"][:2]
    elif mutation == "nan":
        arms[1]["qd"][1][2] = float("nan")
    elif mutation == "names":
        arms[1]["name"] = "a0"
    elif mutation == "id":
        return json.dumps({"plan_id": draw(st.text(max_size=20))}).encode()
    wait = draw(st.sampled_from([True, False, "yes"]))
    return json.dumps({"plan": plan, "wait": wait}, allow_nan=True).encode()


JSONISH = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=True) | st.text(max_size=20),
                       lambda inner: (st.lists(inner, max_size=4)
                                      | st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                       max_leaves=12)


def request_for(service: str):
    oversized = st.integers(1, 64).map(lambda n: b"{" * (S.MAX_REQUEST_BYTES[service] + n))
    generic = st.one_of(
        st.binary(max_size=512),
        JSONISH.map(lambda v: json.dumps(v, allow_nan=True).encode()),
        st.text(max_size=200).map(str.encode),
        oversized)
    if service in ("plan", "run"):
        junk_arms = st.text(max_size=100).map(lambda t: f"[[arms]]\n{t}".encode())
        return st.one_of(generic, broken_problem(), junk_arms)
    if service == "execute":
        return st.one_of(generic, broken_plan())
    return generic


@pytest.fixture(scope="module")
def start_joints(auth_service):
    """The joint states before the property-based test."""
    return joints(auth_service[1].status())


SERVICE_AND_PAYLOAD = st.sampled_from(S.SERVICES).flatmap(lambda s: st.tuples(st.just(s), request_for(s)))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                    HealthCheck.too_slow,
                                                                    HealthCheck.data_too_large])
@given(case=SERVICE_AND_PAYLOAD)
def test_malformed_requests_never_move_an_arm(auth_service, start_joints, case):
    proc, operator = auth_service
    service, payload = case
    reply = operator.request(service, payload, timeout=20)
    if service in ("plan", "run", "execute") and not (service == "plan" and reply.ok):
        # (the generators can, rarely, make a well-formed problem: planning it moves nothing,
        # and the checks below still hold)
        assert not reply.ok, (service, payload[:200], reply.data)
        assert reply.data["error"]["code"] in (
            "bad_request", "too_large", "bad_problem", "bad_plan", "unknown_plan", "rejected",
            "start_mismatch"), reply.data
    status = operator.status()  # still answering
    assert proc.poll() is None
    assert status["state"] == "idle" and status["job"] is None
    assert np.allclose(joints(status), start_joints, atol=1e-6)
