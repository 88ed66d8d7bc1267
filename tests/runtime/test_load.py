"""Load on the runtime process (slow): 4 robots at 10 Hz plus 50 episode starts, then memory after they close.

The issue's numbers before admission control: 50 episode starts left a running robot without a
reply for 17-27 s, and every closed session kept ~8 MB. The same server first runs the 4 robots
alone (the reference row: what this machine gives a running robot without any episode start),
then with the 50 starts. The starts may add at most ``MAX_EXTRA_WAIT_S`` to a running robot's
p99 wait and at most ``MAX_EXTRA_WORST_S`` to its worst wait, and may not cost it replies; every episode start gets a reply or a documented
refusal (HTTP 503 ``runtime full`` at the handshake, or a text reason with close 1013), never
silence; after the connections close no session object is left and the resident memory is back
near its start. The absolute waits are hardware (a 2-core machine serving 4 robots at 640 x 480
is near its limit without any start): they are recorded (junit properties, the log) and
benchmarked (``bench/bench_runtime.py``), not asserted.

Duration, frame size, starts and the bound are parameters (environment) so that the test can
run short while iterating: ``DEXKNOT_LOAD_S`` (default 60 s; the reference phase a third of
it), ``DEXKNOT_LOAD_SCALE`` (10: 640 x 480 frames), ``DEXKNOT_LOAD_STARTS`` (50) and
``DEXKNOT_LOAD_MAX_EXTRA_WAIT_S`` (0.2, the issue's 200 ms, on the p99) and
``DEXKNOT_LOAD_MAX_EXTRA_WORST_S`` (1.0 s on the single worst wait: one sample, it moved by
0.3-0.6 s between runs of the same code on a shared 2-core machine, 211 ms in one, 788 ms in a
fresh-clone CI whose reference phase was itself 3x slower; the stall it guards against was
17-27 s). Loopback only.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from dexknot.deploy.bundle import read_manifest
from dexknot.deploy.targets import LocalTarget, push
from tests.deploy.bundle_data import make_bundle, observations
from tests.runtime.server_process import ServerProcess

log = logging.getLogger(__name__)
ROBOTS, RATE_HZ, EPISODE_STEPS = 4, 10.0, 40
STARTS = int(os.environ.get("DEXKNOT_LOAD_STARTS", "50"))  # 0: the baseline without episode starts
DURATION_S = float(os.environ.get("DEXKNOT_LOAD_S", "60"))
SCALE = int(os.environ.get("DEXKNOT_LOAD_SCALE", "10"))
REFERENCE_S = DURATION_S / 3  # the robots alone first, same server
MAX_EXTRA_WAIT_S = float(os.environ.get("DEXKNOT_LOAD_MAX_EXTRA_WAIT_S", "0.2"))  # the 200 ms, over the reference
MAX_EXTRA_WORST_S = float(os.environ.get("DEXKNOT_LOAD_MAX_EXTRA_WORST_S", "1.0"))  # one sample: see the docstring
MEMORY_SLACK_MB = 100.0  # allocator noise; the leak was ~8 MB per closed session (54 sessions here)
START_TIMEOUT_S = 60.0  # an episode start that gets neither a reply nor a refusal in this time is "silence"


def _rss_settled(server: ServerProcess, timeout_s: float = 30.0) -> dict:
    """Health once no session is open and no session object is left (or the timeout)."""
    deadline = time.monotonic() + timeout_s
    health = server.health()
    while (health["sessions"] or health["session_objects"]) and time.monotonic() < deadline:
        time.sleep(0.2)
        health = server.health()
    return health


@pytest.mark.slow
def test_four_robots_at_10hz_plus_50_episode_starts(tmp_path: Path, record_property) -> None:
    bundle = make_bundle(tmp_path / "b")
    version = read_manifest(bundle)["bundle_version"]
    push(LocalTarget(tmp_path / "deployed"), bundle)
    server = ServerProcess(tmp_path / "deployed", tmp_path / "server.log")
    episodes = [observations(EPISODE_STEPS, seed=i, scale=SCALE) for i in range(ROBOTS)]
    start_frame = msgpack_numpy.packb(observations(1, seed=99, scale=SCALE)[0])
    reference: list[list[float]] = [[] for _ in range(ROBOTS)]
    latencies: list[list[float]] = [[] for _ in range(ROBOTS)]
    failures: list[str] = []
    outcomes: list[str] = []
    go = threading.Event()

    def robot(index: int, policy: WebsocketClientPolicy, duration_s: float, waits: list[list[float]],
              gate: threading.Event) -> None:
        # One long episode: after its start every frame is a step (cycled frames, episode_start False).
        frames = [{**obs, "episode_start": False} for obs in episodes[index]]
        gate.wait()
        start, sent = time.monotonic(), 0
        while time.monotonic() - start < duration_s:
            t0 = time.perf_counter()
            try:
                reply = policy.infer(frames[1 + sent % (EPISODE_STEPS - 1)])
            except Exception as exc:  # a dropped reply or closed connection fails the test below
                failures.append(f"robot {index} step {sent}: {exc}")
                return
            waits[index].append(time.perf_counter() - t0)
            # The first step may hold: the wait from the episode start to the go is beyond the watchdog.
            if reply["bundle_version"] != version or not np.isfinite(reply["actions"]).all() or \
                    (reply["hold"] and sent > 0):
                failures.append(f"robot {index} step {sent}: wrong reply (hold {reply['hold']})")
            sent += 1
            time.sleep(max(0.0, start + sent / RATE_HZ - time.monotonic()))

    def starter(index: int) -> None:
        go.wait()
        time.sleep((index % 10) * DURATION_S / 20)  # five waves of starts over the first half
        try:
            with connect(server.ws_url, compression=None, max_size=None, open_timeout=START_TIMEOUT_S) as ws:
                ws.recv(timeout=START_TIMEOUT_S)  # metadata
                ws.send(start_frame)
                reply = ws.recv(timeout=START_TIMEOUT_S)
                if isinstance(reply, str):
                    assert "runtime busy" in reply or "runtime full" in reply, reply
                    ws.recv(timeout=START_TIMEOUT_S)  # the close that follows
                    outcomes.append("refused: busy")
                else:
                    outcomes.append("served")
        except ConnectionClosed as exc:
            outcomes.append("refused: busy" if exc.rcvd is not None and exc.rcvd.code == 1013 else f"closed {exc}")
        except InvalidStatus as exc:
            ok = exc.response.status_code == 503 and b"runtime full" in exc.response.body
            outcomes.append("refused: full" if ok else f"handshake {exc.response.status_code}")
        except Exception as exc:  # silence (a timeout) or anything unexpected fails the test below
            outcomes.append(f"error {type(exc).__name__}: {exc}")

    try:
        server.wait_ready()
        # Warm the allocator with one episode, so that the baseline is a served runtime's.
        warm = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        for obs in observations(8, seed=7, scale=SCALE):
            warm.infer(obs)
        warm._ws.close()
        baseline = _rss_settled(server)["resident_mb"]
        policies = [WebsocketClientPolicy(host="127.0.0.1", port=server.port) for _ in range(ROBOTS)]
        for policy, episode in zip(policies, episodes, strict=True):
            policy.infer(episode[0])
        alone = threading.Event()
        threads = [threading.Thread(target=robot, args=(i, p, REFERENCE_S, reference, alone))
                   for i, p in enumerate(policies)]
        for thread in threads:
            thread.start()
        alone.set()
        for thread in threads:
            thread.join(timeout=REFERENCE_S + START_TIMEOUT_S)
        threads = [threading.Thread(target=robot, args=(i, p, DURATION_S, latencies, go))
                   for i, p in enumerate(policies)]
        threads += [threading.Thread(target=starter, args=(i,)) for i in range(STARTS)]
        for thread in threads:
            thread.start()
        go.set()
        for thread in threads:
            thread.join(timeout=DURATION_S + 2 * START_TIMEOUT_S)
        peak = server.health()["resident_mb"]
        for policy in policies:
            policy._ws.close()
        after = _rss_settled(server)
    finally:
        server.kill()
    all_ms = 1e3 * np.concatenate([np.asarray(x) for x in latencies])
    p50, p99, worst = (float(np.percentile(all_ms, 50)), float(np.percentile(all_ms, 99)), float(all_ms.max()))
    alone_ms = 1e3 * np.concatenate([np.asarray(x) for x in reference])
    alone_p99, alone_worst = float(np.percentile(alone_ms, 99)), float(alone_ms.max())
    counts = {name: outcomes.count(name) for name in sorted(set(outcomes))}
    for name, value in {"round_trip_p50_ms": p50, "round_trip_p99_ms": p99, "round_trip_max_ms": worst,
                        "alone_p99_ms": alone_p99, "alone_max_ms": alone_worst,
                        "rss_baseline_mb": baseline, "rss_peak_mb": peak, "rss_after_mb": after["resident_mb"]}.items():
        record_property(name, round(value, 1))
    log.warning("%d robots x %.0f Hz for %.0f s (%dx%d frames) + %d episode starts %s: %d replies, p50 %.1f ms, "
                "p99 %.1f ms, max %.1f ms (alone: p99 %.1f, max %.1f ms); resident %.0f MB -> peak %.0f -> %.0f MB "
                "after close, %d session objects left", ROBOTS, RATE_HZ, DURATION_S, 64 * SCALE, 48 * SCALE, STARTS,
                counts, len(all_ms), p50, p99, worst, alone_p99, alone_worst, baseline, peak, after["resident_mb"],
                after["session_objects"])
    assert not failures, failures[:5]
    assert len(outcomes) == STARTS and set(outcomes) <= {"served", "refused: busy", "refused: full"}, counts
    assert counts.get("served", 0) > 0 or not STARTS, counts
    # The starts cost a running robot no replies: its rate stays within 80 % of its rate alone.
    alone_rate = min(len(x) for x in reference) / REFERENCE_S
    assert all(len(x) >= 0.8 * DURATION_S * alone_rate for x in latencies), ([len(x) for x in latencies], alone_rate)
    # No session object outlives its connection (the first one used to: test_server.py
    # test_no_session_object_outlives_its_connection says why).
    assert after["sessions"] == 0 and after["session_objects"] == 0, after
    assert after["resident_mb"] <= baseline + MEMORY_SLACK_MB, (baseline, after["resident_mb"])
    assert p99 <= alone_p99 + 1e3 * MAX_EXTRA_WAIT_S and worst <= alone_worst + 1e3 * MAX_EXTRA_WORST_S, \
        f"episode starts made a running robot wait p99 {p99:.0f} / max {worst:.0f} ms (alone {alone_p99:.0f} / {alone_worst:.0f})"
