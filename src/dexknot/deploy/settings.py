"""``runtime.json`` of a bundle: everything the runtime needs besides the weights.

Written from the resolved params by :func:`runtime_settings`; read back into the typed
perception settings by :func:`keypoint_settings` and :func:`cloud_settings`, so the robot
runs exactly the perception of the demonstrations (``demos`` and ``track`` sections).
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dexknot.config import RobotParams
from dexknot.config.perception import CloudParams, KeypointGuardParams, KeypointParams, TrackerParams
from dexknot.core.errors import DexKnotError
from dexknot.core.joints import JOINT_LIMITS, JOINT_NAMES
from dexknot.perception.online_keypoints import ONLINE_SOURCES, KeypointSettings

T = TypeVar("T")

# A guard recorded before the hand motion prior and the occlusion test has neither key: the robot runs
# the guard its policy was trained with (the schema's defaults would switch both on).
PRE_ROBOT_CHECKS = {"hand_motion_sigma_m": 0.0, "occlusion_step_m": 0.0}


class SettingsError(DexKnotError, ValueError):
    """A ``runtime.json`` section that does not match its schema."""


def runtime_settings(params: Any, method: str) -> dict[str, Any]:
    """The ``runtime.json`` content for ``method`` from the resolved :class:`dexknot.config.Params`."""
    demos, track, deploy = params.demos, params.track, params.deploy
    choice = getattr(params.policy, method)
    # The runtime always perceives online; the ground-truth oracle has no robot counterpart.
    source = demos.keypoint_source if demos.keypoint_source in ONLINE_SOURCES else "track"
    return {
        "method": method, "obs_type": choice.obs_type, "keypoint_source": source,
        "similarity_threshold": params.encoder.similarity_threshold,
        "identify_cloud": dataclasses.asdict(demos.identify_cloud),
        "policy_cloud": dataclasses.asdict(demos.policy_cloud),
        "image_size": list(demos.image_size),
        "tracker": dataclasses.asdict(track.tracker), "keypoints": dataclasses.asdict(track.keypoints),
        "segmentation": dataclasses.asdict(track.segmentation),
        "robot": dataclasses.asdict(params.robot), "robot_self_filter_margin_m": demos.robot_self_filter_margin_m,
        "robot_self_filter_stride_px": demos.robot_self_filter_stride_px,
        "identify_min_component_px": demos.identify_min_component_px,
        "guard": dataclasses.asdict(demos.guard),
        "joint_names": list(JOINT_NAMES), "joint_limits": JOINT_LIMITS.tolist(),
        # The runtime's DDIM steps are the policy's own (one knob: policy.network.num_inference_steps),
        # its controller plans ahead as the evaluation does (policy.control.plan_ahead_steps).
        "safety": {**dataclasses.asdict(deploy.safety),
                   "num_inference_steps": params.policy.network.num_inference_steps,
                   "plan_ahead_steps": params.policy.control.plan_ahead_steps},
    }


def typed(cls: type[T], data: Any, where: str) -> T:
    """``data`` (a dict) as the frozen params dataclass ``cls``, type-checked by OmegaConf."""
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), data))
    except (OmegaConfBaseException, ValueError, TypeError) as exc:
        raise SettingsError(f"{where}: {exc}") from None


def keypoint_settings(runtime: dict[str, Any], where: str = "runtime.json") -> KeypointSettings:
    # Bundles written before the robot self-filter have neither key: no self-filter.
    margin = float(runtime.get("robot_self_filter_margin_m", 0.0))
    robot = typed(RobotParams, runtime["robot"], where) if "robot" in runtime else None
    return KeypointSettings(runtime["keypoint_source"], typed(CloudParams, runtime["identify_cloud"], where),
                            typed(TrackerParams, runtime["tracker"], where),
                            typed(KeypointParams, runtime["keypoints"], where), float(runtime["similarity_threshold"]),
                            robot, margin, int(runtime.get("identify_min_component_px", 0)),
                            # Bundles written before the guard have no key: identify-then-track as then.
                            typed(KeypointGuardParams, {**PRE_ROBOT_CHECKS, **runtime.get("guard", {"enabled": False})},
                                  where),
                            # Bundles written before the strided self-filter test every pixel.
                            int(runtime.get("robot_self_filter_stride_px", 1)))


def cloud_settings(runtime: dict[str, Any], where: str = "runtime.json") -> CloudParams:
    return typed(CloudParams, runtime["policy_cloud"], where)
