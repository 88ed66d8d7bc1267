"""The runtime as a real process on loopback: the unmodified openpi client, faults, deploys, restarts."""

from __future__ import annotations

import http.client
import json
import math
import shutil
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.sync.client import connect

from dexknot.core.joints import JOINT_LIMITS
from dexknot.deploy.bundle import read_manifest
from dexknot.deploy.releases import ReleaseStore
from dexknot.deploy.targets import LocalTarget, bundle_tar, push
from tests.deploy.bundle_data import make_bundle, observations
from tests.runtime.server_process import TOKEN, ServerProcess

MAX_STEP = 0.05  # deploy.safety.max_joint_step of the test bundles (tight, so that it binds)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("bundles")
    return [make_bundle(root / str(seed), seed=seed, safety={"max_joint_step": MAX_STEP}) for seed in range(2)]


@pytest.fixture(scope="module")
def served(bundles, tmp_path_factory):
    """A target folder holding bundle 0, served; yields (server, target root)."""
    root = tmp_path_factory.mktemp("served")
    push(LocalTarget(root / "deployed"), bundles[0])
    server = ServerProcess(root / "deployed", root / "server.log")
    try:
        server.wait_ready()
        yield server, root / "deployed"
    finally:
        server.kill()


def _version(bundle: Path) -> str:
    return read_manifest(bundle)["bundle_version"]


def _put(url: str, body: bytes, token: str | None) -> tuple[int, dict]:
    headers = {"Content-Type": "application/x-tar"}
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    request = urllib.request.Request(f"{url}/deploy", data=body, method="PUT", headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=300) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _assert_safe(actions: np.ndarray, state: np.ndarray) -> None:
    assert actions.ndim == 2 and actions.shape[1] == 26 and actions.dtype == np.float32
    assert np.isfinite(actions).all()
    assert ((actions >= JOINT_LIMITS[:, 0] - 1e-6) & (actions <= JOINT_LIMITS[:, 1] + 1e-6)).all()
    steps = np.diff(np.concatenate([state[None], actions]), axis=0)
    assert np.abs(steps).max() <= MAX_STEP + 1e-5


def test_openpi_client_metadata_and_inference(served, bundles) -> None:
    server, _ = served
    client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    metadata = client.get_server_metadata()
    assert metadata["bundle_version"] == _version(bundles[0])
    assert metadata["action_dim"] == 26 and metadata["protocol"] == "openpi-websocket"
    assert metadata["keypoint_validity"] is True  # the bundle's policy reads a validity per keypoint
    ahead = json.loads((bundles[0] / "runtime.json").read_text())["safety"]["plan_ahead_steps"]
    assert ahead == 2  # policy.control.plan_ahead_steps
    for t, obs in enumerate(observations(6)):
        reply = client.infer(obs)
        _assert_safe(reply["actions"], obs["state"])
        assert reply["bundle_version"] == _version(bundles[0]) and reply["step"] == t + 1
        # The rest of the chunk in use (H = 8, a boundary every n_action_steps = 4): the first is planned at
        # step 0, the next one for boundary 4 at step 4 - ahead.
        planned_at = 0 if t < 4 else 4 - ahead
        assert len(reply["actions"]) == 8 - (t - planned_at)
        assert reply["hold"] is False and reply["timing"]["server_ms"] > 0
    assert len(client.infer(observations(1)[0])["actions"]) == 8  # a new episode plans a full chunk (H = 8)
    assert server.health()["status"] == "ok"


def test_openpi_client_error_path(served) -> None:
    server, _ = served
    client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    obs = observations(1)[0]
    obs["state"] = obs["state"].copy()
    obs["state"][3] = np.nan
    with pytest.raises(RuntimeError, match="(?s)Error in inference server.*state.*NaN"):
        client.infer(obs)


def _raw_frame_reply(server: ServerProcess, frame: bytes | str) -> tuple[str, int]:
    with connect(server.ws_url, compression=None, max_size=None) as ws:
        msgpack_numpy.unpackb(ws.recv())  # metadata
        ws.send(frame)
        reply = ws.recv()
        assert isinstance(reply, str), "an error must be a text frame"
        with pytest.raises(Exception):
            ws.recv(timeout=30)
        return reply, ws.close_code


def _obs_without(key: str) -> dict:
    obs = observations(1)[0]
    del obs[key]
    return obs


def _obs_with(key: str, value) -> dict:
    obs = observations(1)[0]
    obs[key] = value
    return obs


BAD_FRAMES = {
    "malformed msgpack": (b"\xc1\xff\x00garbage", "not a msgpack-numpy frame"),
    "text frame": ("hello", "expected a binary msgpack frame"),
    "not a map": (msgpack_numpy.packb([1, 2, 3]), "expected a map"),
    "missing state": (msgpack_numpy.packb(_obs_without("state")), "'state' missing"),
    "missing depth": (msgpack_numpy.packb(_obs_without("depth")), "'depth' missing"),
    "wrong state shape": (msgpack_numpy.packb(_obs_with("state", np.zeros(25, np.float32))), "shape"),
    "wrong depth shape": (msgpack_numpy.packb(_obs_with("depth", np.zeros((5, 5), np.uint16))), "shape"),
    "wrong rgb dtype": (msgpack_numpy.packb(_obs_with("rgb", np.zeros((48, 64, 3), np.float32))),
                        "expected an array of unsigned int, got float32"),
    "complex dtype": (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 16, b"dtype": "<c16", b"shape": [1]}),
                      "not allowed"),
    "object dtype": (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}),
                     "not allowed"),
    "short buffer": (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "<f4", b"shape": [26]}),
                     "needs 104 bytes"),
    "inf intrinsics": (msgpack_numpy.packb(_obs_with("intrinsics", np.array([np.inf, 60, 32, 24]))), "NaN or inf"),
    "state out of range": (msgpack_numpy.packb(_obs_with("state", np.full(26, 9.0, np.float32))),
                           "out of range"),
}


def test_bad_frames_get_an_error_and_the_server_keeps_serving_others(served) -> None:
    server, _ = served
    healthy = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    episode = observations(len(BAD_FRAMES) + 1)
    healthy.infer(episode[0])
    for i, (name, (frame, expected)) in enumerate(BAD_FRAMES.items()):
        reply, code = _raw_frame_reply(server, frame)
        assert expected in reply, f"{name}: {reply}"
        assert code == 1011, name
        _assert_safe(healthy.infer(episode[i + 1])["actions"], episode[i + 1]["state"])


def test_deploy_needs_the_token_and_never_activates_a_bad_bundle(served, bundles, tmp_path: Path) -> None:
    server, root = served
    store = ReleaseStore(root)
    before = server.health()["bundle_version"]
    body = bundle_tar(bundles[1])
    for token in (None, "wrong-token", TOKEN + "x"):
        status, reply = _put(server.deploy_url, body, token)
        assert status == 401, reply
        assert server.health()["bundle_version"] == before and store.current.name == before
    flipped = Path(shutil.copytree(bundles[1], tmp_path / "flipped"))
    data = bytearray((flipped / "policy" / "model.safetensors").read_bytes())
    data[len(data) // 3] ^= 0x10
    (flipped / "policy" / "model.safetensors").write_bytes(bytes(data))
    status, reply = _put(server.deploy_url, bundle_tar(flipped), TOKEN)
    assert status == 422 and "sha256 differs" in reply["error"] and reply["active_version"] == before
    assert store.current.name == before and not any((root / "staging").iterdir())
    # A session that started an episode keeps its bundle until its next episode start.
    running = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    episode = observations(3)
    assert running.infer(episode[0])["bundle_version"] == before
    status, reply = _put(server.deploy_url, body, TOKEN)
    assert status == 200 and reply == {"active_version": _version(bundles[1]), "previous_version": before}
    assert store.current.name == _version(bundles[1]) and store.previous.name == before
    assert running.infer(episode[1])["bundle_version"] == before
    assert running.infer(episode[0])["bundle_version"] == _version(bundles[1])
    fresh = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    assert fresh.get_server_metadata()["bundle_version"] == _version(bundles[1])
    request = urllib.request.Request(f"{server.deploy_url}/rollback", data=b"", method="POST",
                                     headers={"Authorization": f"Bearer {TOKEN}"})
    with urllib.request.urlopen(request, timeout=300) as response:
        assert json.loads(response.read())["active_version"] == before
    assert server.health()["bundle_version"] == before and store.current.name == before


def test_reload_serves_a_release_pushed_to_the_folder(served, bundles) -> None:
    server, root = served
    before = server.health()["bundle_version"]
    other = bundles[1] if before == _version(bundles[0]) else bundles[0]
    push(LocalTarget(root), other)
    assert server.health()["bundle_version"] == before  # a file copy alone changes nothing in memory
    request = urllib.request.Request(f"{server.deploy_url}/reload", data=b"", method="POST",
                                     headers={"Authorization": "Bearer wrong"})
    with pytest.raises(urllib.error.HTTPError, match="401"):
        urllib.request.urlopen(request, timeout=60)
    request.headers["Authorization"] = f"Bearer {TOKEN}"
    with urllib.request.urlopen(request, timeout=300) as response:
        assert json.loads(response.read())["active_version"] == _version(other)
    assert server.health()["bundle_version"] == _version(other)


def test_killed_during_upload_restarts_on_the_previous_bundle(bundles, tmp_path: Path) -> None:
    push(LocalTarget(tmp_path / "deployed"), bundles[0])
    server = ServerProcess(tmp_path / "deployed", tmp_path / "server.log")
    try:
        server.wait_ready()
        body = bundle_tar(bundles[1])
        with socket.create_connection(("127.0.0.1", server.deploy_port)) as sock:
            sock.sendall(f"PUT /deploy HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                         f"Content-Length: {len(body)}\r\n\r\n".encode() + body[: len(body) // 2])
            staging = tmp_path / "deployed" / "staging"
            deadline = time.monotonic() + 60
            while not any(staging.glob("*.tar")) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert any(staging.glob("*.tar")), "the upload should be in progress"
            server.kill()
    finally:
        server.kill()
    restarted = ServerProcess(tmp_path / "deployed", tmp_path / "server2.log")
    try:
        assert restarted.wait_ready()["bundle_version"] == _version(bundles[0])
        assert not any((tmp_path / "deployed" / "staging").iterdir())
        assert "discarded interrupted uploads" in (tmp_path / "server2.log").read_text()
        client = WebsocketClientPolicy(host="127.0.0.1", port=restarted.port)
        assert client.infer(observations(1)[0])["bundle_version"] == _version(bundles[0])
    finally:
        restarted.kill()


def test_healthz_and_unknown_paths(served) -> None:
    server, _ = served
    assert server.health()["status"] == "ok"
    connection = http.client.HTTPConnection("127.0.0.1", server.deploy_port, timeout=10)
    connection.request("GET", "/nothing")
    assert connection.getresponse().status == 404
    assert not math.isnan(server.health()["sessions"])


# A healthy robot's replies during a hostile frame: the issue saw every connection stop for 15.5 s.
HOSTILE_REPLY_LIMIT_S = 0.5  # 10 Hz robots; slack for a shared CI host, 30x below the freeze


def _hostile_frames() -> dict[str, bytes]:
    n = 16 * 1024 * 1024 - 16
    return {"16.7 M empty maps": b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n,
            "16.7 M empty arrays in a map": b"\x81\xa1k\xdd" + n.to_bytes(4, "big") + b"\x90" * n,
            "nested 100000 deep": b"\x91" * 100000 + b"\xc0"}


def test_a_hostile_frame_does_not_stall_a_healthy_robot(served) -> None:
    import threading

    server, _ = served
    healthy = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    episode = observations(40)
    healthy.infer(episode[0])
    latencies: list[float] = []
    stop = threading.Event()

    def robot() -> None:
        t = 1
        while not stop.is_set():
            t0 = time.perf_counter()
            healthy.infer(episode[t % len(episode)] if t % len(episode) else episode[1])
            latencies.append(time.perf_counter() - t0)
            t += 1
            time.sleep(max(0.0, 0.1 - (time.perf_counter() - t0)))

    thread = threading.Thread(target=robot)
    thread.start()
    try:
        time.sleep(0.5)
        for name, frame in _hostile_frames().items():
            start = time.perf_counter()
            reply, code = _raw_frame_reply(server, frame)
            assert code == 1011 and ("msgpack values" in reply or "deeper than" in reply), f"{name}: {reply}"
            assert time.perf_counter() - start < 5.0, name
        time.sleep(0.5)
    finally:
        stop.set()
        thread.join(timeout=60)
    assert len(latencies) >= 10
    assert max(latencies) < HOSTILE_REPLY_LIMIT_S, sorted(latencies)[-5:]
    assert server.health()["resident_mb"] < 2000


def _raw_http(port: int, head: str, body: bytes = b"", timeout: float = 30.0) -> tuple[int, bytes]:
    """Send ``head`` (request line and headers, no blank line) and ``body``; the status and the response body."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as sock:
        sock.sendall(head.encode() + b"\r\n\r\n" + body)
        data = b""
        while True:  # until the headers and Content-Length bytes of body, or the close
            header, _, rest = data.partition(b"\r\n\r\n")
            lengths = [line.split(b":")[1] for line in header.split(b"\r\n")
                       if line.lower().startswith(b"content-length")]
            if _ and len(rest) >= int(lengths[0] if lengths else 0):
                break
            block = sock.recv(65536)
            if not block:
                break
            data += block
    status = int(data.split(b" ", 2)[1])
    return status, data.split(b"\r\n\r\n", 1)[1]


def test_unauthenticated_upload_is_refused_before_its_body(served) -> None:
    server, _ = served
    start = time.monotonic()
    # 2 GiB announced, none sent: the 401 must come at once, not after reading the body.
    status, body = _raw_http(server.deploy_port, "PUT /deploy HTTP/1.1\r\nHost: x\r\nContent-Length: 2147483648")
    assert status == 401 and b"deploy token" in body
    assert time.monotonic() - start < 10
    status, body = _raw_http(server.deploy_port, f"PUT /deploy HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                                                 "Content-Length: twelve")
    assert status == 400 and b"Content-Length 'twelve'" in body
    assert "refused: missing or wrong deploy token" in server.log_path.read_text()


def test_deploy_connections_are_bounded(served) -> None:
    server, _ = served
    idle = [socket.create_connection(("127.0.0.1", server.deploy_port)) for _ in range(4)]
    try:
        time.sleep(0.5)
        status, body = _raw_http(server.deploy_port, "GET /status HTTP/1.1\r\nHost: x")
        assert status == 503 and b"busy" in body
    finally:
        for sock in idle:
            sock.close()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        status, _ = _raw_http(server.deploy_port, "GET /status HTTP/1.1\r\nHost: x")
        if status == 200:
            break
        time.sleep(0.2)
    assert status == 200


def test_concurrent_uploads_both_deploy_and_old_releases_are_pruned(served, bundles, tmp_path: Path) -> None:
    import threading

    server, root = served
    extra = [make_bundle(tmp_path / str(seed), seed=seed, safety={"max_joint_step": MAX_STEP}) for seed in (2, 3)]
    bodies = [bundle_tar(b) for b in (*bundles, *extra)]
    results: list[tuple[int, bytes]] = []
    socks = [socket.create_connection(("127.0.0.1", server.deploy_port), timeout=300) for _ in range(2)]
    # Both uploads are half sent before either finishes: they used to share one staging/incoming.tar.
    for sock, body in zip(socks, bodies[2:], strict=True):
        sock.sendall(f"PUT /deploy HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                     f"Content-Length: {len(body)}\r\n\r\n".encode() + body[: len(body) // 2])
    time.sleep(0.5)

    def finish(sock: socket.socket, body: bytes) -> None:
        sock.sendall(body[len(body) // 2:])
        data = b""
        while b"}" not in data:
            block = sock.recv(65536)
            if not block:
                break
            data += block
        results.append((int(data.split(b" ", 2)[1]), data))
        sock.close()

    threads = [threading.Thread(target=finish, args=(s, b)) for s, b in zip(socks, bodies[2:], strict=True)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=300)
    assert [status for status, _ in results] == [200, 200], results
    for body in bodies[:2]:  # two more deploys: five releases seen, deploy.keep_releases = 3 kept
        assert _put(server.deploy_url, body, TOKEN)[0] == 200
    assert len(list((root / "releases").iterdir())) == 3
    assert not any((root / "staging").iterdir())
    assert "deployed" in server.log_path.read_text()


def test_no_session_object_outlives_its_connection(bundles, tmp_path: Path) -> None:
    # A fresh server process: its first episode start imported the robot self-filter (mujoco, and with
    # MUJOCO_GL=egl, set by tests/conftest.py, PyOpenGL). PyOpenGL keeps the ImportError of its optional
    # accelerator in a module global; the frames of its traceback reached, through f_back, that episode
    # start's frames and so the first session, which outlived its connection for the life of the process.
    push(LocalTarget(tmp_path / "deployed"), bundles[0])
    server = ServerProcess(tmp_path / "deployed", tmp_path / "server.log")
    try:
        server.wait_ready()
        for seed in range(2):
            client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
            for obs in observations(3, seed=seed):
                client.infer(obs)
            client._ws.close()
        deadline = time.monotonic() + 20.0
        health = server.health()
        while (health["sessions"] or health["session_objects"]) and time.monotonic() < deadline:
            time.sleep(0.2)
            health = server.health()
        assert health["sessions"] == 0 and health["session_objects"] == 0, health
    finally:
        server.kill()
