"""The deployable bundle: one self-contained, versioned, checksummed folder that the robot runtime loads.

Layout (no pickle anywhere; every file is safetensors, JSON or a no-pickle ``.npz``)::

    policy/model.safetensors   EMA weights, normaliser buffers, joint limits (dexknot.training.checkpoint)
    policy/config.json         the resolved DiffusionPolicyConfig + training metadata
    policy/normalizer.json     normaliser statistics (also in the weights; checked to agree)
    encoder/encoder.safetensors, encoder/reference.npz, encoder/config.json
                               the correspondence encoder and the reference observation with its
                               keypoint features (dexknot.correspondence.bundle)
    runtime.json               what the runtime needs besides weights: method, perception settings
                               (keypoint source, identification / policy cloud, tracker, lifting,
                               segmenter), image size, joint order and limits, control cadence
    SHA256SUMS                 ``sha256sum -c`` format, so a host without Python can verify a copy
    manifest.json              bundle format and version, sha256 + size of every other file,
                               provenance (git commit, DVC experiment, MLflow run ids) and package versions

The bundle version is ``<method>-<first 12 hex of the sha256 over the sorted file list>``:
equal content gives an equal version, any changed byte a new one.
:func:`verify_bundle` checks every listed file and refuses unlisted files, links and paths
leaving the folder; :func:`load_bundle` verifies, then rebuilds the models from code + safetensors.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from dexknot.core.errors import CheckpointError, DexKnotError
from dexknot.io.atomic import atomic_directory

BUNDLE_FORMAT = "dexknot.bundle.v1"
MANIFEST_FILE = "manifest.json"
SUMS_FILE = "SHA256SUMS"
RUNTIME_FILE = "runtime.json"
POLICY_DIR = "policy"
ENCODER_DIR = "encoder"
POLICY_FILES = ("model.safetensors", "config.json", "normalizer.json")
ENCODER_FILES = ("encoder.safetensors", "reference.npz", "config.json")
# Every file a bundle may hold besides the manifest and SHA256SUMS (the encoder only for keypoint methods).
BUNDLE_LAYOUT = (RUNTIME_FILE, *(f"{POLICY_DIR}/{name}" for name in POLICY_FILES),
                 *(f"{ENCODER_DIR}/{name}" for name in ENCODER_FILES))
RUNTIME_FORMAT_VERSION = 1
VERSION_HEX = 12  # digits of the content hash in the version: collisions are out of reach for a robot's releases
RECORDED_PACKAGES = ("dexknot", "torch", "numpy", "safetensors", "diffusers", "opencv-python-headless", "fpsample")
_READ_CHUNK = 1 << 20
WARMUP_SEED = 0  # the warm-up's diffusion noise: fixed, so a bundle's warm-up is reproducible


class BundleError(DexKnotError, ValueError):
    """A bundle that is incomplete, altered or unreadable (names the file and what is wrong)."""


@dataclass
class LoadedBundle:
    """A verified bundle with its models built: policy (eval), encoder bundle (or None without keypoints)."""

    path: Path
    manifest: dict[str, Any]
    runtime: dict[str, Any]
    policy: Any
    encoder: Any

    @property
    def version(self) -> str:
        return self.manifest["bundle_version"]


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(_READ_CHUNK), b""):
            digest.update(block)
    return digest.hexdigest()


def package_versions() -> dict[str, str]:
    versions = {}
    for name in RECORDED_PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def content_version(method: str, files: dict[str, dict[str, Any]]) -> str:
    listing = "\n".join(f"{files[name]['sha256']}  {name}" for name in sorted(files))
    return f"{method}-{hashlib.sha256(listing.encode()).hexdigest()[:VERSION_HEX]}"


def _copy_checked(source_dir: Path, names: tuple[str, ...], target_dir: Path, what: str) -> None:
    target_dir.mkdir()
    for name in names:
        source = source_dir / name
        if not source.is_file():
            raise BundleError(f"{source}: missing ({what} export)")
        shutil.copyfile(source, target_dir / name)


def _listing(root: Path) -> dict[str, dict[str, Any]]:
    files = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        if path.is_symlink():
            raise BundleError(f"{path}: links are not allowed in a bundle")
        if path.is_file() and rel not in (MANIFEST_FILE, SUMS_FILE):
            files[rel] = {"sha256": sha256_file(path), "bytes": path.stat().st_size}
    return files


def export_bundle(out_dir: str | Path, policy_dir: str | Path, encoder_dir: str | Path | None,
                  runtime: dict[str, Any], provenance: dict[str, Any]) -> dict[str, Any]:
    """Write the bundle folder ``out_dir`` atomically from a policy export and the encoder bundle.

    Both inputs are loaded first (a policy or encoder that does not load is never bundled).
    Args:
        policy_dir: a :func:`dexknot.training.checkpoint.save_policy` folder (the EMA export).
        encoder_dir: the ``models/encoder/`` folder; None for methods without keypoints.
        runtime: the ``runtime.json`` content (see :func:`dexknot.deploy.settings.runtime_settings`).
        provenance: ``{"git_commit", "dvc_exp_name", "mlflow_run_ids": {...}}``.
    Returns:
        the manifest.
    """
    from dexknot.correspondence.bundle import load_bundle as load_encoder_bundle
    from dexknot.training.checkpoint import load_policy

    policy_dir = Path(policy_dir)
    try:
        load_policy(policy_dir)
        if encoder_dir is not None:
            load_encoder_bundle(encoder_dir)
    except CheckpointError as exc:
        raise BundleError(f"cannot bundle: {exc}") from exc
    with atomic_directory(out_dir) as tmp:
        _copy_checked(policy_dir, POLICY_FILES, tmp / POLICY_DIR, "policy")
        if encoder_dir is not None:
            _copy_checked(Path(encoder_dir), ENCODER_FILES, tmp / ENCODER_DIR, "encoder")
        (tmp / RUNTIME_FILE).write_text(json.dumps({"format_version": RUNTIME_FORMAT_VERSION, **runtime},
                                                   indent=2, sort_keys=True) + "\n")
        files = _listing(tmp)
        manifest = {"format": BUNDLE_FORMAT, "bundle_version": content_version(runtime["method"], files),
                    "method": runtime["method"], "files": files, "provenance": provenance,
                    "packages": package_versions()}
        (tmp / SUMS_FILE).write_text("".join(f"{files[name]['sha256']}  {name}\n" for name in sorted(files)))
        (tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


def read_manifest(path: str | Path) -> dict[str, Any]:
    manifest_path = Path(path) / MANIFEST_FILE
    if not manifest_path.is_file():
        raise BundleError(f"{manifest_path}: missing (not a dexknot bundle)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{manifest_path}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{manifest_path}: field 'format' must be {BUNDLE_FORMAT!r}")
    if not isinstance(manifest.get("files"), dict) or not isinstance(manifest.get("bundle_version"), str):
        raise BundleError(f"{manifest_path}: fields 'files' (object) and 'bundle_version' (string) are required")
    return manifest


def verify_bundle(path: str | Path) -> dict[str, Any]:
    """Check every file of the bundle folder ``path`` against its manifest; returns the manifest.

    Raises:
        BundleError: a listed file missing or with another sha256 or size, an unlisted file,
            a link, a listed path leaving the folder, or a version not matching the content.
    """
    root = Path(path)
    manifest = read_manifest(root)
    listed = manifest["files"]
    # The layout is fixed: a manifest that lists other files (a token holder's ``.pkl``) is refused
    # even with correct sums, so that nothing but these files ever reaches ``releases/``.
    unknown = sorted(set(listed) - set(BUNDLE_LAYOUT))
    if unknown:
        raise BundleError(f"{root / MANIFEST_FILE}: files outside the bundle layout {list(BUNDLE_LAYOUT)}: {unknown}")
    missing = sorted(name for name in BUNDLE_LAYOUT if name not in listed and not name.startswith(ENCODER_DIR + "/"))
    encoder = [name for name in BUNDLE_LAYOUT if name.startswith(ENCODER_DIR + "/")]
    if missing or (any(name in listed for name in encoder) and not all(name in listed for name in encoder)):
        raise BundleError(f"{root / MANIFEST_FILE}: the bundle layout needs {missing or encoder} "
                          "(the encoder's files all or none)")
    for name, entry in listed.items():
        target = root / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise BundleError(f"{root / MANIFEST_FILE}: file entry {name!r} leaves the bundle folder")
        if target.is_symlink() or not target.is_file():
            raise BundleError(f"{target}: listed in the manifest but missing or not a plain file")
        if not isinstance(entry, dict) or target.stat().st_size != entry.get("bytes"):
            raise BundleError(f"{target}: size differs from the manifest")
        if sha256_file(target) != entry.get("sha256"):
            raise BundleError(f"{target}: sha256 differs from the manifest (altered or corrupt file)")
    present = _listing(root)
    extra = sorted(set(present) - set(listed))
    if extra:
        raise BundleError(f"{root}: files not listed in the manifest: {extra}")
    expected = content_version(manifest.get("method", ""), listed)
    if manifest["bundle_version"] != expected:
        raise BundleError(f"{root / MANIFEST_FILE}: bundle_version {manifest['bundle_version']!r} does not match "
                          f"the content ({expected!r})")
    return manifest


def read_runtime(path: str | Path) -> dict[str, Any]:
    runtime_path = Path(path) / RUNTIME_FILE
    try:
        runtime = json.loads(runtime_path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{runtime_path}: unreadable ({exc})") from None
    if runtime.get("format_version") != RUNTIME_FORMAT_VERSION:
        raise BundleError(f"{runtime_path}: field 'format_version' is {runtime.get('format_version')!r}, "
                          f"expected {RUNTIME_FORMAT_VERSION}")
    return runtime


def load_bundle(path: str | Path, device: str = "cpu") -> LoadedBundle:
    """Verify the bundle folder ``path`` and build its policy and encoder (no pickle is ever read).

    Raises:
        BundleError: verification fails or a model file does not load (e.g. a crafted pickle
            in place of a safetensors file is refused by the safetensors reader, never unpickled).
    """
    from dexknot.correspondence.bundle import load_bundle as load_encoder_bundle
    from dexknot.training.checkpoint import load_policy

    root = Path(path)
    manifest = verify_bundle(root)
    runtime = read_runtime(root)
    try:
        policy = load_policy(root / POLICY_DIR, device=device)
        encoder = None
        if (root / ENCODER_DIR).is_dir():
            encoder = load_encoder_bundle(root / ENCODER_DIR, map_location=device)
    except (CheckpointError, ValueError) as exc:
        raise BundleError(f"{root}: {exc}") from exc
    if policy.config.obs_type == "keypoints" and encoder is None:
        raise BundleError(f"{root / ENCODER_DIR}: missing, but the policy observes keypoints")
    return LoadedBundle(root, manifest, runtime, policy, encoder)


def warm_up(bundle: LoadedBundle) -> float:
    """One DDIM chunk (and one encoder pass) on neutral inputs; returns seconds. Raises BundleError on non-finite output."""
    import numpy as np
    import torch

    from dexknot.core.joints import N_JOINTS
    from dexknot.correspondence.identification import encode_cloud

    start = time.perf_counter()
    policy = bundle.policy
    config = policy.config
    limits = policy.joint_limits.cpu().numpy()
    state = torch.as_tensor(limits.mean(axis=1), dtype=torch.float32).expand(1, config.n_obs_steps, -1)
    obs: dict[str, torch.Tensor] = {"state": state}
    if config.obs_type == "keypoints":
        obs["keypoints"] = torch.zeros(1, config.n_obs_steps, config.n_keypoints, 3)
        obs["keypoints_valid"] = torch.ones(1, config.n_obs_steps, config.n_keypoints)
    elif config.obs_type == "pointcloud":
        obs["pointcloud"] = torch.zeros(1, config.n_obs_steps, config.n_points, 3)
    else:
        obs["image"] = torch.zeros(1, config.n_obs_steps, *config.image_shape, dtype=torch.uint8)
    steps = int(bundle.runtime["safety"]["num_inference_steps"])
    with torch.inference_mode():
        chunk = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(WARMUP_SEED),
                                            num_inference_steps=steps)
    if tuple(chunk.shape) != (1, config.horizon, N_JOINTS) or not torch.isfinite(chunk).all():
        raise BundleError(f"{bundle.path}: warm-up chunk has shape {tuple(chunk.shape)} or non-finite values")
    if bundle.encoder is not None:
        cloud = bundle.encoder.reference.cloud
        features = encode_cloud(bundle.encoder.encoder, cloud,
                                np.zeros_like(cloud) if bundle.encoder.encoder.config.use_color else None)
        if not np.isfinite(features).all():
            raise BundleError(f"{bundle.path}: warm-up encoder features are not finite")
    return time.perf_counter() - start
