"""The knobs of the ``deploy`` stage and of the robot runtime's safety loop (params.yaml ``deploy``).

Composed into the params.yaml schema by :mod:`dexknot.config`; torch-free. The safety and
control knobs travel inside the bundle (``runtime.json``), so the robot needs no params file.
Deploy tokens are never params: the runtime and the stage read them from the environment
variable ``token_env`` or the file named by ``token_file_env``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dexknot.config.policy import METHODS
from dexknot.config.schema import param


@dataclass(frozen=True)
class RuntimeSafetyParams:
    """Safety in the runtime's loop (``deploy.safety``), written into the bundle; the ``evaluate``
    stage applies the same filter, so it scores what the robot runs. The DDIM steps are the policy's
    own (``policy.network.num_inference_steps``), written into the bundle's safety section too."""

    # The expert's commands lead the measured state by up to 0.73 rad (hand closing), 0.32 rad
    # at the 99.9th percentile; a limit below that makes the robot lag its own demonstrations.
    max_joint_step: float = param(0.4, min=1e-6, max=10.0,
                                  help="largest change of any joint between consecutive actions (rad per step), on "
                                       "the robot and in the evaluate stage; above 99.97 % of the demonstrated "
                                       "|action - state| (0.05 stalled the policy)")
    state_limit_tolerance: float = param(0.05, min=0.0, max=1.0,
                                         help="a joint state this far beyond its limit is rejected (rad)")
    watchdog_s: float = param(0.5, min=0.01, max=3600.0,
                              help="no observation for this long puts a session into the hold state (s)")


@dataclass(frozen=True)
class DeployServerParams:
    """Where the runtime listens (``deploy.server``); ``dexknot serve`` flags override them."""

    host: str = param("127.0.0.1", help="bind address; the robot's address must be given explicitly")
    port: int = param(8000, min=1, max=65535, help="openpi websocket policy port (also GET /healthz)")
    deploy_port: int = param(8001, min=1, max=65535, help="HTTP deploy endpoint port (PUT /deploy, POST /rollback)")
    inference_threads: int = param(2, min=1, max=64, help="observations processed in parallel")
    torch_threads: int = param(1, min=1, max=256, help="intra-op threads of each inference")
    max_sessions: int = param(16, min=1, max=4096,
                              help="open websocket sessions at most; one more gets HTTP 503 with the reason")
    max_pending_starts: int = param(4, min=0, max=4096,
                                    help="episode starts waiting for an inference thread at most; one more gets a "
                                         "text reason and close 1013 (running robots' steps always go first)")
    max_message_bytes: int = param(16 * 1024 * 1024, min=1024, help="largest observation frame accepted")
    max_upload_bytes: int = param(2 * 1024 * 1024 * 1024, min=1024, help="largest bundle upload accepted")
    token_env: str = param("DEXKNOT_DEPLOY_TOKEN", help="environment variable holding the deploy token")
    token_file_env: str = param("DEXKNOT_DEPLOY_TOKEN_FILE", help="environment variable naming a token file")


@dataclass(frozen=True)
class DeployParams:
    """Bundle export, push to a target, MLflow registry (``deploy`` stage)."""

    method: str = param("dexknot", choices=METHODS, help="which trained policy goes to the robot")
    policy_dir: str = param("models/policy", help="train_policy exports, one folder per method (= policy.out_dir; "
                                                  "a separate input so that a policy trained elsewhere can ship)")
    encoder_dir: str = param("models/encoder", help="the train_encoder bundle for keypoint methods (= encoder.out_dir; "
                                                    "separate for the same reason)")
    bundle_dir: str = param("models/bundle", help="the exported, verified bundle")
    target: str = param("models/deployed",
                        help="local folder, ssh://user@host[:port]/path or http(s)://host:port (runtime deploy port)")
    runtime_url: str = param("", help="deploy endpoint of a running runtime asked to load the bundle; empty = none")
    registered_model: str = param("dexknot-policy", help="MLflow registered model name")
    alias: str = param("production", help="registry alias given to the deployed version")
    keep_releases: int = param(3, min=2, max=1000, help="releases kept in a local or ssh target (>= 2: rollback)")
    timeout_s: float = param(120.0, min=1.0, max=86400.0, help="push and runtime request timeout (s)")
    safety: RuntimeSafetyParams = field(default_factory=RuntimeSafetyParams)
    server: DeployServerParams = field(default_factory=DeployServerParams)
    report: str = param("reports/deploy.json", help="what was deployed where: version, target, registry version")
    metrics: str = param("reports/metrics/deploy.json", help="DVC metrics file of the stage")
