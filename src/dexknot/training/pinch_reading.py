"""Where a trained policy's hands close, open loop on the demonstrations: a reading in centimetres.

The validation action error is in rad^2 over all 26 joints: it does not say whether a hand
reaches the rope it must pinch, and in this task a pinch 3 cm off takes the other handle
(docs/results.md, "Sample prediction"). This reading does, for every demonstration and hand:

1. ``t``: the first step whose demonstrated joint command closes the pinch to ``robot.grasp_close``
   (the grasp rule's threshold, :func:`dexknot.robot.model.pinch_closure`); a hand that never
   closes is skipped.
2. The policy plans from the demonstration's own observations at the step where the receding-
   horizon controller last replanned before ``t`` (``n_action_steps * floor(t / n_action_steps)``),
   one sample from a seeded generator. A hand that closes after the last window's start (the
   final ``horizon - n_action_steps`` steps of an episode) has no observation window there: it is
   counted in ``unread_hands``, not read.
3. The forward kinematics of its planned joint angles for step ``t`` and of the demonstrated
   ones (:class:`dexknot.robot.model.PosedArms`) give the two pinch points; the error is their
   distance (metres, base frame).

Read on the training episodes it measures the fit; on the held-out ones, the generalisation to new
starts. Open loop, so it isolates the policy's map from observation to reach from the drift of a
closed loop; a policy that replays the demonstration scores 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from dexknot.config import RobotParams
from dexknot.core.joints import SIDES
from dexknot.io.demo_store import DemoStore
from dexknot.policy.diffusion_policy import DiffusionPolicy
from dexknot.policy.windows import WindowDataset
from dexknot.robot.model import PosedArms, pinch_closure

__all__ = ["closing_step", "pinch_reading"]

WITHIN_M = 0.02  # the share of hands within this of the demonstrated pinch (the expert welds 1.2-1.5 cm away)


def closing_step(actions: np.ndarray, side: str, grasp_close: float) -> int | None:
    """The first step of ``actions`` (T, 26) rad whose ``side`` pinch closure reaches ``grasp_close``, or None."""
    closed = np.flatnonzero([pinch_closure(a, side) >= grasp_close for a in actions])
    return int(closed[0]) if len(closed) else None


def _summary(errors: Sequence[float]) -> dict[str, Any]:
    values = np.asarray(errors, float)
    if not len(values):
        return {"hands": 0}
    return {"hands": len(values), "mean_m": round(float(values.mean()), 5),
            "median_m": round(float(np.median(values)), 5), "max_m": round(float(values.max()), 5),
            f"within_{round(WITHIN_M * 100)}cm": round(float(np.mean(values <= WITHIN_M)), 4)}


@torch.no_grad()
def pinch_reading(policy: DiffusionPolicy, store: DemoStore, episodes: Sequence[int], windows: WindowDataset,
                  robot: RobotParams, seed: int, num_inference_steps: int | None = None) -> dict[str, Any]:
    """The reading (module docstring) over ``episodes`` of ``store``, whose windows are ``windows``.

    Returns ``{"hands", "mean_m", "median_m", "max_m", "within_2cm", "by_deformation": {state: summary},
    "by_side": {side: summary}, "unread_hands"}`` (``{"hands": 0, "unread_hands": n}`` when no closing
    hand is read); ``unread_hands`` counts closing hands with no window at their replanning step.
    """
    arms = PosedArms(robot)
    n_action_steps = policy.config.n_action_steps
    plan_steps = windows.obs_index[:, -1]
    rows = []
    unread = 0
    for episode in episodes:
        span = store.episode_slice(episode)
        actions = np.asarray(store.data["action"][span], np.float64)
        for side_index, side in enumerate(SIDES):
            step = closing_step(actions, side, robot.grasp_close)
            if step is None:
                continue
            plan_step = n_action_steps * (step // n_action_steps)
            window = np.flatnonzero(plan_steps == span.start + plan_step)
            if not len(window):
                unread += 1
                continue
            obs = {key: value[None] for key, value in windows[int(window[0])]["obs"].items()}
            generator = torch.Generator().manual_seed(int(seed) + 1000 * episode + side_index)
            chunk = policy.predict_action_chunk(obs, generator=generator, num_inference_steps=num_inference_steps)
            planned = chunk[0, step - plan_step].double().numpy()
            error = np.linalg.norm(arms.pinch(planned)[side] - arms.pinch(actions[step])[side])
            rows.append({"deformation": str(store.episodes[episode].get("deformation")), "side": side,
                         "error_m": float(error)})
    result = _summary([r["error_m"] for r in rows])
    if rows:
        for key, group in (("deformation", "by_deformation"), ("side", "by_side")):
            result[group] = {value: _summary([r["error_m"] for r in rows if r[key] == value])
                             for value in sorted({r[key] for r in rows})}
    result["unread_hands"] = unread
    return result
