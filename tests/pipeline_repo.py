"""A throw-away copy of this repository as a fresh git + DVC project, for end-to-end tests.

The copy holds the working tree (tracked and untracked-but-not-ignored files),
so the tests exercise the code as it is, committed or not, exactly as a fresh
clone would see it: no data, no DVC cache, no MLflow store.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from omegaconf import OmegaConf

from tests.conftest import REPO_ROOT

VENV_BIN = Path(sys.executable).parent
COMMAND_TIMEOUT_S = 900


def repo_env(root: Path) -> dict[str, str]:
    """The environment a user's shell has after `make install`: the venv first on PATH."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DVC_", "MLFLOW_"))}
    env.update(PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}", MUJOCO_GL="egl", DVC_NO_ANALYTICS="1",
               MLFLOW_DISABLE_TELEMETRY="true", GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t",
               GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t")
    return env


def run(root: Path, *command: str) -> subprocess.CompletedProcess:
    """Run a command in the copy; fail with its output when it fails."""
    result = subprocess.run(list(command), cwd=root, env=repo_env(root), capture_output=True, text=True,
                            timeout=COMMAND_TIMEOUT_S)
    if result.returncode != 0:
        raise AssertionError(f"{' '.join(command)} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    return result


def make_pipeline_repo(target: Path, params_overrides: list[str]) -> Path:
    """Copy the working tree to ``target``, apply params overrides, commit it."""
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=REPO_ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        source = REPO_ROOT / rel
        if source.is_file():
            (target / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target / rel)
    params = OmegaConf.merge(OmegaConf.load(target / "params.yaml"), OmegaConf.from_dotlist(params_overrides))
    OmegaConf.save(params, target / "params.yaml")
    run(target, "git", "init", "-q", "-b", "main")
    run(target, "git", "add", "-A")
    run(target, "git", "commit", "-qm", "pipeline test copy")
    return target
