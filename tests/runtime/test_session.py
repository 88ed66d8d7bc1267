"""The runtime's per-connection loop: safety filter, watchdog hold, episode starts, same perception as demos."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dexknot.core.joints import JOINT_LIMITS
from dexknot.deploy.bundle import load_bundle
from dexknot.runtime.protocol import ProtocolError, packb, parse_observation, unpackb
from dexknot.runtime.session import ActiveBundle, PolicyPool, PolicySession, limit_actions
from tests.deploy.bundle_data import make_bundle, observations


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def active(tmp_path_factory) -> ActiveBundle:
    bundle = load_bundle(make_bundle(tmp_path_factory.mktemp("b"), safety={"watchdog_s": 0.5}))
    return ActiveBundle(bundle, PolicyPool(bundle.policy, 1))


def _obs(raw: dict):
    return parse_observation(unpackb(packb(raw)), 26, True)


def test_limit_actions_clamps_to_limits_and_step() -> None:
    state = np.clip(np.zeros(26), JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
    wild = np.stack([np.full(26, 100.0), np.full(26, -100.0), state])
    out = limit_actions(wild, state, JOINT_LIMITS, 0.1)
    assert ((out >= JOINT_LIMITS[:, 0]) & (out <= JOINT_LIMITS[:, 1])).all()
    np.testing.assert_allclose(out[0], np.minimum(state + 0.1, JOINT_LIMITS[:, 1]), atol=1e-6)
    np.testing.assert_allclose(np.abs(np.diff(np.concatenate([state[None], out]), axis=0)).max(), 0.1, atol=1e-6)


def test_watchdog_holds_then_replans(active: ActiveBundle) -> None:
    clock = FakeClock()
    session = PolicySession(lambda: active, seed=0, clock=clock)
    episode = observations(4)
    first = session.step(_obs(episode[0]))
    assert first["hold"] is False and first["step"] == 1
    clock.now += 0.2
    assert session.step(_obs(episode[1]))["step"] == 2
    clock.now += 0.6  # > watchdog_s: observations stopped for too long
    assert session.watchdog_expired()
    held = session.step(_obs(episode[2]))
    assert held["hold"] is True
    np.testing.assert_allclose(held["actions"], episode[2]["state"][None], atol=1e-6)
    after = session.step(_obs(episode[3]))
    assert after["hold"] is False and after["step"] == 1 and len(after["actions"]) == 8  # re-planned


def test_out_of_range_state_is_rejected(active: ActiveBundle) -> None:
    session = PolicySession(lambda: active, seed=0)
    raw = observations(1)[0]
    raw["state"] = raw["state"].copy()
    raw["state"][0] = JOINT_LIMITS[0, 1] + 0.2
    with pytest.raises(ProtocolError, match=r"out of range at indices \[0\]"):
        session.step(_obs(raw))


def test_same_seed_same_actions(active: ActiveBundle) -> None:
    replies = []
    for _ in range(2):
        session = PolicySession(lambda: active, seed=7)
        replies.append([session.step(_obs(raw))["actions"] for raw in observations(3)])
    for a, b in zip(*replies):
        np.testing.assert_array_equal(a, b)


def test_a_finished_session_is_freed_without_the_garbage_collector(active: ActiveBundle) -> None:
    # A reference cycle (session <-> controller closures) kept each closed session's ~8 MB until a
    # full collection, which a torch-heavy server rarely runs: the runtime reached 2.6 GB idle.
    import gc
    import weakref

    episode = observations(6)
    gc.collect()
    gc.disable()
    try:
        session = PolicySession(lambda: active, seed=3)
        for raw in episode:
            session.step(_obs(raw))
        alive = weakref.ref(session)
        controller = weakref.ref(session.controller)
        del session
        assert alive() is None, gc.get_referrers(alive())
        assert controller() is None
    finally:
        gc.enable()


def test_non_finite_policy_output_holds_instead_of_moving(active: ActiveBundle) -> None:
    import copy

    import torch

    policy = copy.deepcopy(active.bundle.policy)
    with torch.no_grad():
        for parameter in policy.parameters():
            parameter.fill_(float("nan"))
    bundle = copy.copy(active.bundle)
    bundle.policy = policy
    broken = ActiveBundle(bundle, PolicyPool(policy, 1))
    session = PolicySession(lambda: broken, seed=0)
    raw = observations(1)[0]
    reply = session.step(_obs(raw))
    assert reply["hold"] is True and np.isfinite(reply["actions"]).all()
    assert np.allclose(reply["actions"][0], np.clip(raw["state"], JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]))


def test_the_watchdog_counts_to_the_frame_arrival_not_to_its_processing(active: ActiveBundle) -> None:
    # A frame that waited in the queue under load is not the robot's silence.
    clock = FakeClock()
    session = PolicySession(lambda: active, seed=1, clock=clock)
    episode = observations(3)
    session.step(_obs(episode[0]))
    clock.now = 0.3
    received = clock.now
    clock.now = 0.9  # processed 0.6 s after it arrived: beyond watchdog_s = 0.5 from the last reply
    assert session.step(_obs(episode[1]), received)["hold"] is False
    clock.now = 2.0
    assert session.step(_obs(episode[2]), clock.now)["hold"] is True


@pytest.mark.parametrize("guard", [False, True], ids=["identify_then_track", "guard"])
def test_the_policy_gets_the_evaluations_observation_with_the_validity_of_each_keypoint(tmp_path, guard) -> None:
    """The session's observation is ``policy_field``'s, bit for bit, as the in-process evaluation's
    ``PolicyCommander`` builds it: positions and the online provider's own valid flags as 0/1.
    Without the guard a keypoint that cannot be lifted holds its last value, flagged 0; the guard
    re-identifies it on the current cloud instead."""
    from dexknot.deploy.settings import keypoint_settings
    from dexknot.perception.online_keypoints import OnlineKeypoints
    from dexknot.policy.closed_loop_inputs import policy_field

    bundle = load_bundle(make_bundle(tmp_path, guard={"enabled": guard}))
    active = ActiveBundle(bundle, PolicyPool(bundle.policy, 1))
    assert bundle.runtime["guard"]["enabled"] is guard
    assert bundle.policy.config.keypoint_validity
    seen: list[dict] = []
    session = PolicySession(lambda: active, seed=5)
    raws = observations(6)
    for raw in raws[3:]:  # no depth returns on the left half from step 3: the keypoints there cannot be lifted
        raw["depth"] = raw["depth"].copy()
        raw["depth"][:, : raw["depth"].shape[1] // 2] = 0
    episode = [_obs(raw) for raw in raws]
    for obs in episode:
        session.step(obs)
        seen.append({name: value.copy() for name, value in session._latest["field"].items()})
    camera = PolicySession._camera(episode[0])
    online = OnlineKeypoints(bundle.encoder, camera, keypoint_settings(bundle.runtime))
    flags = []
    for step, obs in enumerate(episode):
        expected = policy_field("keypoints", obs.state, obs.rgb, obs.depth, camera, online, None,
                                tuple(bundle.runtime["image_size"]), session.episode_seed, step)
        assert sorted(seen[step]) == ["keypoints", "keypoints_valid", "state"]
        for name, value in expected.items():
            assert value.dtype == seen[step][name].dtype and np.array_equal(value, seen[step][name]), name
        # since_valid is 0 exactly where the provider found the keypoint this step
        np.testing.assert_array_equal(seen[step]["keypoints_valid"], (online.since_valid == 0).astype(np.float32))
        flags.append(seen[step]["keypoints_valid"])
    if guard:
        assert online.n_reidentifications > 0
        return
    assert set(np.unique(np.concatenate(flags)).tolist()) == {0.0, 1.0}
    stale = flags[3] == 0
    assert flags[2].all() and stale.any()
    # A stale keypoint holds its last value: only the flag tells the policy it was not seen.
    np.testing.assert_array_equal(seen[3]["keypoints"][stale], seen[2]["keypoints"][stale])
