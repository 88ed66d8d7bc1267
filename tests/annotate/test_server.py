"""The annotation server's API: loopback only, no path traversal, validated atomic saves, proposals."""

from __future__ import annotations

import http.client
import json
from pathlib import Path

import numpy as np

from dexknot.annotate.proposals import load_proposer

from .conftest import BAG_COLS, BAG_ROWS, KEYPOINTS, small_track_params


def request(server, method: str, path: str, body=None, host: str | None = None) -> tuple[int, bytes]:
    connection = http.client.HTTPConnection(*server.server_address, timeout=30)
    headers = {"Host": host or f"127.0.0.1:{server.server_address[1]}"}
    payload = None
    if body is not None:
        payload = body if isinstance(body, bytes) else json.dumps(body).encode()
        headers["Content-Type"] = "application/json"
    # skip_host: the Host header is the one under test
    connection.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
    for key, value in {**headers, "Content-Length": str(len(payload or b""))}.items():
        connection.putheader(key, value)
    connection.endheaders(payload)
    response = connection.getresponse()
    data = response.read()
    connection.close()
    return response.status, data


def test_binds_to_loopback_and_serves_the_page_and_state(recordings_dir, serve):
    server = serve(recordings_dir)
    assert server.server_address[0] == "127.0.0.1"
    status, page = request(server, "GET", "/")
    assert status == 200 and b"/static/app.js" in page and b"http" not in page.replace(b"http-equiv", b"")
    status, body = request(server, "GET", "/api/state")
    state = json.loads(body)
    assert status == 200 and (state["done"], state["total"]) == (1, 2)
    assert [r["id"] for r in state["recordings"]] == ["bag01_VC_000", "bag01_VC_001"]
    status, png = request(server, "GET", "/api/recording/bag01_VC_000/depth.png")
    assert status == 200 and png.startswith(b"\x89PNG")


def test_refuses_traversal_unknown_files_and_foreign_hosts(recordings_dir, serve, tmp_path):
    (tmp_path / "secret.json").write_text("{}")
    server = serve(recordings_dir)
    for path in ["/api/recording/..%2F..%2Fsecret.json/rgb.png", "/api/recording/../secret.json",
                 "/static/..%2Fserver.py", "/static/../server.py", "/api/recording/%2Fetc%2Fpasswd"]:
        status, _ = request(server, "GET", path)
        assert status == 404, path
    status, _ = request(server, "POST", "/api/recording/..%2F..%2Fsecret.json/save", {"keypoints": []})
    assert status == 404
    status, _ = request(server, "GET", "/api/state", host="attacker.example:80")
    assert status == 403


def test_save_validates_and_writes_atomically(recordings_dir, serve):
    server = serve(recordings_dir)
    file = recordings_dir / "bag01_VC_001" / "annotations.json"
    before = file.read_bytes()
    for bad in ({"keypoints": KEYPOINTS[:9].tolist()}, {"keypoints": (KEYPOINTS + [500, 0]).tolist()},
                {"keypoints": [None] * 10}, b"not json"):
        status, body = request(server, "POST", "/api/recording/bag01_VC_001/save", bad)
        assert status == 400 and json.loads(body)["error"], bad
        assert file.read_bytes() == before
    moved = KEYPOINTS + 1.5
    status, body = request(server, "POST", "/api/recording/bag01_VC_001/save", {"keypoints": moved.tolist()})
    assert status == 200, body
    saved = json.loads(file.read_text())
    np.testing.assert_allclose(saved["keypoints"], moved)
    assert saved["frame"] == 0 and "proposal" not in saved
    assert [p.name for p in file.parent.iterdir() if p.name.startswith(".")] == []  # no temp file left
    assert json.loads(request(server, "GET", "/api/recording/bag01_VC_001")[1])["annotations"]["keypoints"] \
        == moved.tolist()


def test_missing_depth_is_reported(recordings_dir, serve):
    server = serve(recordings_dir)
    points = KEYPOINTS.tolist()
    points[3] = [9.0, 9.0]  # inside the depth hole
    points[7] = None  # not placed yet
    status, body = request(server, "POST", "/api/recording/bag01_VC_000/check", {"keypoints": points})
    assert status == 200 and json.loads(body)["missing_depth"] == [3]


def test_proposals_appear_and_the_effort_is_recorded(recordings_dir, encoder_dir, serve):
    proposer = load_proposer(encoder_dir, small_track_params(), similarity_threshold=0.5, seed=0)
    server = serve(recordings_dir, proposer)
    status, body = request(server, "GET", "/api/recording/bag01_VC_000")
    proposal = json.loads(body)["proposal"]
    assert status == 200 and json.loads(body)["annotations"] is None
    proposed = np.asarray(proposal["keypoints"])
    assert proposed.shape == (10, 2) and np.linalg.norm(proposed - KEYPOINTS, axis=1).max() < 5.0
    assert proposal["encoder"] == str(encoder_dir) and len(proposal["low_similarity"]) == 10
    # the annotated recording keeps its own points: no proposal over them
    assert json.loads(request(server, "GET", "/api/recording/bag01_VC_001")[1])["proposal"] is None

    final = proposed.copy()
    final[4] += [12.0, 16.0]  # one point dragged 20 px, the other nine accepted
    status, body = request(server, "POST", "/api/recording/bag01_VC_000/save", {"keypoints": final.tolist()})
    assert status == 200
    record = json.loads((recordings_dir / "bag01_VC_000" / "annotations.json").read_text())["proposal"]
    assert (record["n_accepted"], record["n_moved"]) == (9, 1)
    assert record["moved_px"][4] == 20.0 and max(record["moved_px"][:4] + record["moved_px"][5:]) == 0.0
    assert json.loads(body)["effort"] == {"n_recordings_proposed": 1, "n_accepted": 9, "n_moved": 1,
                                          "mean_moved_px": 20.0}
    # the record survives editing: the distances are recomputed against the original proposal
    final[4] = proposed[4]
    request(server, "POST", "/api/recording/bag01_VC_000/save", {"keypoints": final.tolist()})
    record = json.loads((recordings_dir / "bag01_VC_000" / "annotations.json").read_text())["proposal"]
    assert record["n_accepted"] == 10 and np.allclose(record["keypoints"], proposed)


def test_a_drawn_box_reproposes_and_is_saved(recordings_dir, encoder_dir, serve):
    proposer = load_proposer(encoder_dir, small_track_params(), similarity_threshold=0.5, seed=0)
    server = serve(recordings_dir, proposer)
    box = [BAG_COLS[0] - 5.0, BAG_ROWS[0] - 5.0, BAG_COLS[1] + 5.0, BAG_ROWS[1] + 5.0]
    status, body = request(server, "POST", "/api/recording/bag01_VC_000/propose", {"box": box})
    assert status == 200, body
    proposed = np.asarray(json.loads(body)["proposal"]["keypoints"])
    assert proposed.shape == (10, 2) and np.all((proposed >= box[:2]) & (proposed <= box[2:]))
    assert json.loads(request(server, "GET", "/api/recording/bag01_VC_000")[1])["proposal"]["keypoints"] \
        == proposed.tolist()
    status, _ = request(server, "POST", "/api/recording/bag01_VC_000/propose", {"box": [10, 10, 5, 20]})
    assert status == 400
    status, _ = request(server, "POST", "/api/recording/bag01_VC_000/save",
                        {"keypoints": proposed.tolist(), "box": box})
    saved = json.loads((recordings_dir / "bag01_VC_000" / "annotations.json").read_text())
    assert status == 200 and saved["box"] == box and saved["proposal"]["n_accepted"] == 10


def test_proposing_without_an_encoder_is_refused(recordings_dir, serve):
    server = serve(recordings_dir)
    status, body = request(server, "POST", "/api/recording/bag01_VC_000/propose", {"box": [0, 0, 50, 50]})
    assert status == 409 and "--encoder" in json.loads(body)["error"]


def _raw_post(server, path: str, body: bytes, headers: dict[str, str]) -> tuple[int, bytes]:
    connection = http.client.HTTPConnection(*server.server_address, timeout=30)
    connection.request("POST", path, body=body, headers={"Host": f"127.0.0.1:{server.server_address[1]}", **headers})
    response = connection.getresponse()
    data = response.read()
    connection.close()
    return response.status, data


def test_cross_site_posts_are_refused(recordings_dir, serve):
    # A page elsewhere can send a text/plain "simple" POST without a preflight: it overwrote annotations.json.
    server = serve(recordings_dir)
    file = recordings_dir / "bag01_VC_001" / "annotations.json"
    before = file.read_bytes()
    body = json.dumps({"keypoints": (KEYPOINTS + 1.5).tolist()}).encode()
    port = server.server_address[1]
    for headers in ({"Content-Type": "text/plain"}, {},
                    {"Content-Type": "application/json", "Origin": "http://attacker.example"},
                    {"Content-Type": "application/json", "Sec-Fetch-Site": "cross-site"}):
        status, reply = _raw_post(server, "/api/recording/bag01_VC_001/save", body, headers)
        assert status == 403 and json.loads(reply)["error"], headers
        assert file.read_bytes() == before
    status, _ = _raw_post(server, "/api/recording/bag01_VC_001/save", body,
                          {"Content-Type": "application/json", "Origin": f"http://127.0.0.1:{port}",
                           "Sec-Fetch-Site": "same-origin"})
    assert status == 200


def test_a_non_finite_or_outside_box_is_refused(recordings_dir, serve):
    server = serve(recordings_dir)
    file = recordings_dir / "bag01_VC_001" / "annotations.json"
    before = file.read_bytes()
    keypoints = KEYPOINTS.tolist()
    for box in ("[0, 0, Infinity, 10]", "[0, 0, NaN, 10]", "[-5, 0, 10, 10]", "[0, 0, 100000, 10]",
                "[0, 0, 10]", '[0, 0, "a", 10]'):
        payload = f'{{"keypoints": {json.dumps(keypoints)}, "box": {box}}}'.encode()
        status, reply = request(server, "POST", "/api/recording/bag01_VC_001/save", payload)
        assert status == 400 and json.loads(reply)["error"], box
        assert file.read_bytes() == before
    status, _ = request(server, "POST", "/api/recording/bag01_VC_001/save",
                        {"keypoints": keypoints, "box": [1, 2, 30, 20]})
    assert status == 200
    assert json.loads(request(server, "GET", "/api/recording/bag01_VC_001")[1])["annotations"]["box"] == [1, 2, 30, 20]
