"""Deploy targets: local folder with atomic switch and rollback, ssh command construction and its
remote script run on a local folder (no host is contacted), target parsing."""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from dexknot.deploy.bundle import BundleError, read_manifest
from dexknot.deploy.releases import ReleaseStore
from dexknot.deploy.targets import HttpTarget, LocalTarget, SshTarget, TargetError, parse_target, push, read_token
from tests.deploy.bundle_data import make_bundle


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("bundles")
    return [make_bundle(root / str(seed), seed=seed) for seed in range(3)]


def _version(bundle: Path) -> str:
    return read_manifest(bundle)["bundle_version"]


def test_parse_target() -> None:
    assert parse_target("models/deployed") == LocalTarget(Path("models/deployed"), 3)
    assert parse_target("ssh://robot@10.0.0.5:2222/opt/dexknot", 4) == SshTarget("robot", "10.0.0.5", 2222,
                                                                                  "/opt/dexknot", 4)
    assert parse_target("https://robot.local:8001") == HttpTarget("https://robot.local:8001")
    for bad in ("ftp://x/y", "ssh://host", "http://host:8001/deploy", ""):
        with pytest.raises(TargetError, match="deploy.target"):
            parse_target(bad)


def test_local_push_switches_atomically_keeps_previous_and_rolls_back(bundles: list[Path], tmp_path: Path) -> None:
    target = LocalTarget(tmp_path / "deployed", keep_releases=2)
    store = ReleaseStore(target.root)
    first = push(target, bundles[0])
    assert first.active_version == _version(bundles[0]) and first.previous_version is None
    assert os.readlink(target.root / "current") == f"releases/{_version(bundles[0])}"
    second = push(target, bundles[1])
    assert (second.active_version, second.previous_version) == (_version(bundles[1]), _version(bundles[0]))
    push(target, bundles[2])
    assert sorted(p.name for p in (target.root / "releases").iterdir()) == sorted(
        [_version(bundles[1]), _version(bundles[2])])  # pruned to keep_releases, current and previous kept
    assert store.rollback().name == _version(bundles[1])
    assert store.current.name == _version(bundles[1]) and store.previous.name == _version(bundles[2])
    assert not any((target.root / "staging").iterdir())


def test_local_push_of_a_corrupt_bundle_leaves_the_target(bundles: list[Path], tmp_path: Path) -> None:
    target = LocalTarget(tmp_path / "deployed")
    push(target, bundles[0])
    bad = Path(shutil.copytree(bundles[1], tmp_path / "bad"))
    (bad / "runtime.json").write_text("{}")
    with pytest.raises(BundleError, match="runtime.json: size differs"):
        push(target, bad)
    assert ReleaseStore(target.root).current.name == _version(bundles[0])


def test_ssh_commands(bundles: list[Path]) -> None:
    target = SshTarget("robot", "10.0.0.5", 2222, "/opt/dex knot", 3)
    version = _version(bundles[0])
    rsync, remote = target.commands(bundles[0], version)
    assert rsync[:4] == ["rsync", "-a", "--delete", "--mkpath"]
    assert rsync[5] == "ssh -o BatchMode=yes -p 2222"
    assert rsync[-1] == f"robot@10.0.0.5:'/opt/dex knot/staging/{version}'/"
    assert remote[:6] == ["ssh", "-o", "BatchMode=yes", "-p", "2222", "robot@10.0.0.5"]
    script = shlex.split(remote[6])[2]
    assert script == target.switch_script(version)
    assert "sha256sum --quiet -c SHA256SUMS" in script and "mv -T .current.$$.tmp current" in script
    assert "mkdir .deploy.lock" in script


def _run_remote_half(target: SshTarget, bundle: Path) -> subprocess.CompletedProcess:
    """What the host would do after rsync: copy to staging by hand, run the switch script locally."""
    version = _version(bundle)
    shutil.copytree(bundle, Path(target.path) / "staging" / version)
    return subprocess.run(["sh", "-c", target.switch_script(version)], capture_output=True, text=True)


def test_ssh_switch_script_verifies_switches_and_keeps_previous(bundles: list[Path], tmp_path: Path) -> None:
    target = SshTarget("robot", "host.invalid", None, str(tmp_path / "remote"), keep_releases=2)
    (tmp_path / "remote").mkdir()
    for bundle in bundles:
        done = _run_remote_half(target, bundle)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == f"releases/{_version(bundle)}"
    store = ReleaseStore(target.path)
    assert store.current.name == _version(bundles[2]) and store.previous.name == _version(bundles[1])
    assert len(list((tmp_path / "remote" / "releases").iterdir())) == 2
    # A copy with a flipped byte fails sha256sum and is never switched to.
    corrupt = Path(shutil.copytree(bundles[0], tmp_path / "corrupt"))
    data = bytearray((corrupt / "policy" / "model.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (corrupt / "policy" / "model.safetensors").write_bytes(bytes(data))
    shutil.rmtree(Path(target.path) / "releases" / _version(bundles[1]))  # room for the corrupt one's name
    done = _run_remote_half(target, corrupt)
    assert done.returncode != 0 and "FAILED" in done.stdout + done.stderr
    assert store.current.name == _version(bundles[2])


def test_token_from_env_or_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DEXKNOT_DEPLOY_TOKEN", raising=False)
    monkeypatch.delenv("DEXKNOT_DEPLOY_TOKEN_FILE", raising=False)
    assert read_token() is None
    (tmp_path / "token").write_text("s3cret\n")
    monkeypatch.setenv("DEXKNOT_DEPLOY_TOKEN_FILE", str(tmp_path / "token"))
    assert read_token() == "s3cret"
    monkeypatch.setenv("DEXKNOT_DEPLOY_TOKEN", "from-env")
    assert read_token() == "from-env"
    with pytest.raises(TargetError, match="no deploy token"):
        monkeypatch.delenv("DEXKNOT_DEPLOY_TOKEN")
        monkeypatch.setenv("DEXKNOT_DEPLOY_TOKEN_FILE", "")
        HttpTarget("http://127.0.0.1:1").status()


def test_cli_push_and_rollback_local(bundles: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from dexknot.cli import main

    target = tmp_path / "deployed"
    assert main(["--params", str(tmp_path / "none.yaml"), "push", str(bundles[0]), "--target", str(target)]) == 0
    assert main(["--params", str(tmp_path / "none.yaml"), "push", str(bundles[1]), "--target", str(target)]) == 0
    assert f"active: {_version(bundles[1])}" in capsys.readouterr().out
    assert main(["--params", str(tmp_path / "none.yaml"), "rollback", "--target", str(target)]) == 0
    assert capsys.readouterr().out.strip() == f"active: {_version(bundles[0])}"
    assert main(["--params", str(tmp_path / "none.yaml"), "push", str(tmp_path), "--target", str(target)]) == 1
    assert "manifest.json: missing" in capsys.readouterr().err


def test_two_ssh_switches_at_once_take_turns_and_a_damaged_release_is_replaced(bundles: list[Path],
                                                                                tmp_path: Path) -> None:
    target = SshTarget("robot", "host.invalid", None, str(tmp_path / "remote"), keep_releases=3)
    (tmp_path / "remote").mkdir()
    for bundle in bundles[:2]:
        shutil.copytree(bundle, Path(target.path) / "staging" / _version(bundle))
    # Both scripts at once: they shared .current.tmp and had no lock.
    runs = [subprocess.Popen(["sh", "-c", target.switch_script(_version(b))], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True) for b in bundles[:2]]
    results = [(run.wait(timeout=120), run.stderr.read()) for run in runs]
    assert [code for code, _ in results] == [0, 0], results
    store = ReleaseStore(target.path)
    assert {store.current.name, store.previous.name} == {_version(b) for b in bundles[:2]}
    assert not (Path(target.path) / ".deploy.lock").exists()
    # An existing release with a damaged file is not switched to as it is: the staged copy replaces it.
    version = _version(bundles[0])
    damaged = Path(target.path) / "releases" / version / "runtime.json"
    damaged.write_text("{}")
    done = _run_remote_half(target, bundles[0])
    assert done.returncode == 0, done.stderr
    assert damaged.read_bytes() == (bundles[0] / "runtime.json").read_bytes()
    assert store.current.name == version
