"""Load on the runtime process: 4 concurrent openpi clients at 10 Hz for a bounded time (slow)."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from dexknot.deploy.bundle import read_manifest
from dexknot.deploy.targets import LocalTarget, push
from tests.deploy.bundle_data import make_bundle, observations
from tests.runtime.server_process import ServerProcess

log = logging.getLogger(__name__)
CLIENTS, RATE_HZ, DURATION_S, EPISODE_STEPS = 4, 10.0, 20.0, 40


@pytest.mark.slow
def test_four_clients_at_10hz(tmp_path: Path, record_property) -> None:
    bundle = make_bundle(tmp_path / "b")
    version = read_manifest(bundle)["bundle_version"]
    push(LocalTarget(tmp_path / "deployed"), bundle)
    server = ServerProcess(tmp_path / "deployed", tmp_path / "server.log")
    latencies: list[list[float]] = [[] for _ in range(CLIENTS)]
    failures: list[str] = []

    def client(index: int) -> None:
        policy = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        episode = observations(EPISODE_STEPS, seed=index)
        start = time.monotonic()
        sent = 0
        while time.monotonic() - start < DURATION_S:
            obs = episode[sent % EPISODE_STEPS]
            t0 = time.perf_counter()
            try:
                reply = policy.infer(obs)
            except Exception as exc:  # a dropped reply or closed connection fails the test below
                failures.append(f"client {index} step {sent}: {exc}")
                return
            latencies[index].append(time.perf_counter() - t0)
            expected_step = sent % EPISODE_STEPS + 1
            if reply["step"] != expected_step or reply["bundle_version"] != version or \
                    reply["actions"].shape[1] != 26 or not np.isfinite(reply["actions"]).all() or reply["hold"]:
                failures.append(f"client {index} step {sent}: wrong reply (step {reply['step']}, "
                                f"expected {expected_step}, hold {reply['hold']})")
            sent += 1
            time.sleep(max(0.0, start + sent / RATE_HZ - time.monotonic()))

    try:
        server.wait_ready()
        threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=DURATION_S + 120)
    finally:
        server.kill()
    assert not failures, failures[:5]
    all_ms = 1e3 * np.concatenate([np.asarray(x) for x in latencies])
    p50, p99 = float(np.percentile(all_ms, 50)), float(np.percentile(all_ms, 99))
    record_property("round_trip_p50_ms", round(p50, 2))
    record_property("round_trip_p99_ms", round(p99, 2))
    log.warning("4 clients x 10 Hz for %.0f s: %d replies, round trip p50 %.1f ms, p99 %.1f ms", DURATION_S,
                len(all_ms), p50, p99)
    # Every client got a reply to every observation it sent (bounded by the pacing, with slack for a busy host).
    assert all(len(x) >= 0.5 * DURATION_S * RATE_HZ for x in latencies), [len(x) for x in latencies]
