"""The pinch reading: where a policy's hands close against the demonstrated pinch, open loop (centimetres)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dexknot.config import RobotParams
from dexknot.config.encoder import EncoderParams
from dexknot.config.perception import KeypointParams, TrackerParams
from dexknot.core.joints import joint_slice
from dexknot.io.demo_episode import write_demo_episode
from dexknot.io.demo_store import DemoStore
from dexknot.policy.demo_preprocess import preprocess_demos
from dexknot.policy.windows import WindowDataset
from dexknot.robot.model import PosedArms, hand_command
from dexknot.training.pinch_reading import closing_step, pinch_reading
from tests.policy.demo_data import demos_params, make_episode

N_STEPS, CLOSES_AT, N_ACTION_STEPS = 14, 6, 4


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> DemoStore:
    """Three episodes whose right hand closes at step 6 and whose left hand stays open."""
    root = tmp_path_factory.mktemp("pinch")
    for i in range(3):
        episode = make_episode(N_STEPS, seed=i, deformation=("VC", "HC")[i % 2])
        for t in range(N_STEPS):
            episode.action[t, joint_slice("left", "hand")] = hand_command(0.0)
            episode.action[t, joint_slice("right", "hand")] = hand_command(1.0 if t >= CLOSES_AT else 0.0)
        write_demo_episode(root / "demos" / f"episode_{i:03d}.hdf5", episode)
    params = demos_params(root, keypoint_source="ground_truth", out_dir=str(root / "store"))
    preprocess_demos(params, TrackerParams(), KeypointParams(), seed=0, progress=False,
                     similarity_threshold=EncoderParams().similarity_threshold)
    return DemoStore.open(params.out_dir)


class ConstantChunk:
    """A stand-in policy that plans ``posture`` (26,) rad at every step of its chunk."""

    def __init__(self, posture: np.ndarray) -> None:
        self.config = SimpleNamespace(n_action_steps=N_ACTION_STEPS)
        self.posture = torch.as_tensor(posture, dtype=torch.float32)
        self.plans = 0

    def predict_action_chunk(self, obs, generator=None, num_inference_steps=None) -> torch.Tensor:
        assert obs["state"].shape[0] == 1 and obs["keypoints"].shape[-2:] == (10, 3)
        self.plans += 1
        return self.posture.expand(1, 8, -1).clone()


def _windows(store: DemoStore, episodes: list[int], horizon: int = 8) -> WindowDataset:
    return WindowDataset(store, episodes, "keypoints", 1, horizon, N_ACTION_STEPS)


def test_the_closing_step_is_the_first_command_at_the_grasp_threshold(store: DemoStore) -> None:
    actions = np.asarray(store.data["action"][store.episode_slice(0)])
    assert closing_step(actions, "right", RobotParams().grasp_close) == CLOSES_AT
    assert closing_step(actions, "left", RobotParams().grasp_close) is None


def test_planning_the_demonstrated_posture_scores_zero_and_a_wrong_reach_its_distance(store: DemoStore) -> None:
    robot = RobotParams()
    episode = [0]
    demonstrated = np.asarray(store.data["action"][store.episode_slice(0)], np.float64)[CLOSES_AT]
    exact = ConstantChunk(demonstrated)
    reading = pinch_reading(exact, store, episode, _windows(store, episode), robot, seed=0)
    assert exact.plans == 1, "one plan per closing hand; the left hand never closes"
    assert reading["hands"] == 1 and reading["unread_hands"] == 0
    assert reading["mean_m"] == pytest.approx(0.0, abs=1e-6)
    assert set(reading["by_side"]) == {"right"} and set(reading["by_deformation"]) == {"VC"}

    wrong = demonstrated.copy()
    wrong[joint_slice("right", "arm").start] += 0.2  # the right shoulder turned 0.2 rad
    arms = PosedArms(robot)
    expected = np.linalg.norm(arms.pinch(wrong)["right"] - arms.pinch(demonstrated)["right"])
    assert expected > 0.02
    reading = pinch_reading(ConstantChunk(wrong), store, episode, _windows(store, episode), robot, seed=0)
    assert reading["mean_m"] == pytest.approx(expected, abs=1e-5)
    assert reading["within_2cm"] == 0.0


def test_a_store_whose_hands_never_close_reads_no_hands(store: DemoStore) -> None:
    robot = RobotParams(grasp_close=1.0 + 1e-6)  # no demonstrated closure reaches it
    reading = pinch_reading(ConstantChunk(np.zeros(26)), store, [0, 1], _windows(store, [0, 1]), robot, seed=0)
    assert reading == {"hands": 0, "unread_hands": 0}


def test_a_hand_closing_after_the_last_window_is_counted_unread_not_dropped(store: DemoStore) -> None:
    # horizon 14 of 14 steps: windows start at 0..3, the hand closing at 6 replans at 4, which has none
    chunk = ConstantChunk(np.zeros(26))
    reading = pinch_reading(chunk, store, [0], _windows(store, [0], horizon=N_STEPS), RobotParams(), seed=0)
    assert reading == {"hands": 0, "unread_hands": 1} and chunk.plans == 0


def test_the_pinch_site_is_where_the_tips_meet_in_the_full_pinch(store: DemoStore) -> None:
    arms = PosedArms(RobotParams())
    posture = np.asarray(store.data["action"][store.episode_slice(0)], np.float64)[CLOSES_AT]
    pinch = arms.pinch(posture)["right"]
    tips = [arms.data.site(f"right_{tip}").xpos for tip in ("index_tip", "thumb_tip")]
    np.testing.assert_allclose(pinch, 0.5 * (tips[0] + tips[1]), atol=1e-6)
    with pytest.raises(ValueError, match=r"joint state must be finite \(26,\)"):
        arms.pinch(np.full(26, np.nan))

