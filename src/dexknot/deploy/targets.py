"""Where a bundle goes (param ``deploy.target``): a local folder, an ssh host, or a runtime's deploy endpoint.

- ``/some/path`` or ``models/deployed`` (default): copy into ``staging/``, verify, move to
  ``releases/<version>``, switch the ``current`` link atomically (:mod:`dexknot.deploy.releases`).
- ``ssh://user@host[:port]/path``: ``rsync`` the bundle into ``path/staging/<version>`` over
  ssh, then one remote shell script verifies it with ``sha256sum -c SHA256SUMS`` (no Python
  needed on the host), moves it to ``releases/`` and switches ``current`` with
  ``ln -sfn`` on a temporary link followed by ``mv -T`` (a rename, atomic), keeping ``previous``.
- ``http(s)://host:port``: PUT the bundle as a tar to the runtime's ``/deploy`` endpoint
  with ``Authorization: Bearer <token>``; the runtime verifies, warms up and activates it.

The deploy token is read from the environment (``DEXKNOT_DEPLOY_TOKEN``, or a file named
by ``DEXKNOT_DEPLOY_TOKEN_FILE``), never from params.
"""

from __future__ import annotations

import io
import json
import os
import shlex
import subprocess
import tarfile
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from dexknot.core.errors import DexKnotError
from dexknot.deploy.bundle import SUMS_FILE, BundleError, verify_bundle
from dexknot.deploy.releases import CURRENT, PREVIOUS, RELEASES, STAGING, ReleaseStore

DEFAULT_TOKEN_ENV = "DEXKNOT_DEPLOY_TOKEN"
DEFAULT_TOKEN_FILE_ENV = "DEXKNOT_DEPLOY_TOKEN_FILE"


SSH_LOCK = ".deploy.lock"  # a folder: mkdir is atomic on every POSIX host
SSH_LOCK_WAIT_S = 120.0


class TargetError(DexKnotError, RuntimeError):
    """A target that cannot be parsed or reached, or a push that failed (names the target)."""


def read_token(token_env: str = DEFAULT_TOKEN_ENV, token_file_env: str = DEFAULT_TOKEN_FILE_ENV) -> str | None:
    """The deploy token from ``$token_env`` or the file named by ``$token_file_env`` (stripped); None if unset."""
    token = os.environ.get(token_env, "").strip()
    if token:
        return token
    path = os.environ.get(token_file_env, "").strip()
    if path:
        try:
            token = Path(path).read_text().strip()
        except OSError as exc:
            raise TargetError(f"{path}: deploy token file unreadable ({exc}); set by ${token_file_env}") from None
    return token or None


def bundle_tar(bundle_dir: str | Path) -> bytes:
    """The bundle folder as an uncompressed tar (weights do not compress), plain files only, sorted."""
    root = Path(bundle_dir)
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            info = tar.gettarinfo(str(path), arcname=path.relative_to(root).as_posix())
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            with open(path, "rb") as handle:
                tar.addfile(info, handle)
    return buffer.getvalue()


@dataclass(frozen=True)
class PushResult:
    target: str
    version: str
    active_version: str | None
    previous_version: str | None
    details: dict[str, Any]


@dataclass(frozen=True)
class LocalTarget:
    root: Path
    keep_releases: int = 3

    def push(self, bundle_dir: str | Path) -> PushResult:
        import shutil

        store = ReleaseStore(self.root)
        staged = store.staging_dir()
        try:
            shutil.copytree(bundle_dir, staged, dirs_exist_ok=True)
            release = store.add(staged)
        finally:
            if staged.exists():
                shutil.rmtree(staged)
        store.activate(release)
        pruned = store.prune(self.keep_releases)
        previous = store.previous
        return PushResult(str(self.root), release.name, store.current.name, previous.name if previous else None,
                          {"pruned": pruned})


@dataclass(frozen=True)
class SshTarget:
    user: str | None
    host: str
    port: int | None
    path: str
    keep_releases: int = 3

    @property
    def destination(self) -> str:
        return f"{self.user}@{self.host}" if self.user else self.host

    def ssh_base(self) -> list[str]:
        return ["ssh", "-o", "BatchMode=yes"] + (["-p", str(self.port)] if self.port else [])

    def rsync_command(self, bundle_dir: str | Path, version: str) -> list[str]:
        remote = f"{self.destination}:{shlex.quote(f'{self.path}/{STAGING}/{version}')}/"
        return ["rsync", "-a", "--delete", "--mkpath", "-e", shlex.join(self.ssh_base()), f"{Path(bundle_dir)}/",
                remote]

    def switch_script(self, version: str) -> str:
        """The remote shell script: verify the staged copy, move it into releases, switch ``current`` atomically.

        Two pushes at once take turns on a ``mkdir`` lock (``.deploy.lock``, portable where
        ``flock`` is missing; it waits up to ``SSH_LOCK_WAIT_S`` and then names the lock to remove
        after a killed push) and use temporary link names with the shell's pid. An existing
        ``releases/<v>`` is used only after its own ``sha256sum -c``; else the staged copy replaces it.
        """
        q = shlex.quote
        release, staged = f"{RELEASES}/{q(version)}", f"{STAGING}/{q(version)}"
        tries = int(SSH_LOCK_WAIT_S * 10)
        return "\n".join([
            "set -eu",
            f"cd {q(self.path)}",
            f"mkdir -p {RELEASES}",
            "i=0",
            f"until mkdir {SSH_LOCK} 2>/dev/null; do i=$((i + 1)); if [ $i -ge {tries} ]; then "
            f"echo \"$(pwd)/{SSH_LOCK}: another push holds the lock for {SSH_LOCK_WAIT_S:.0f} s; remove it if none "
            f"runs\" >&2; exit 75; fi; sleep 0.1; done",
            f"trap 'rmdir {SSH_LOCK}' EXIT",
            f"(cd {staged} && sha256sum --quiet -c {SUMS_FILE})",
            f"if [ -d {release} ] && (cd {release} && sha256sum --quiet -c {SUMS_FILE}) >/dev/null 2>&1; then "
            f"rm -rf {staged}; else rm -rf {release}; mv {staged} {release}; fi",
            f"old=$(readlink {CURRENT} || true)",
            f"if [ -n \"$old\" ] && [ \"$old\" != {release} ]; then "
            f"ln -sfn \"$old\" .{PREVIOUS}.$$.tmp && mv -T .{PREVIOUS}.$$.tmp {PREVIOUS}; fi",
            f"ln -sfn {release} .{CURRENT}.$$.tmp && mv -T .{CURRENT}.$$.tmp {CURRENT}",
            f"keep=\"$(readlink {CURRENT}) $(readlink {PREVIOUS} 2>/dev/null || true)\"",
            f"ls -1t {RELEASES} | tail -n +{self.keep_releases + 1} | while read -r r; do "
            f"case \" $keep \" in *\" {RELEASES}/$r \"*) ;; *) rm -rf {RELEASES}/\"$r\";; esac; done",
            f"readlink {CURRENT}",
        ]) + "\n"

    def commands(self, bundle_dir: str | Path, version: str) -> list[list[str]]:
        """The two commands of a push: rsync, then ssh running :meth:`switch_script`."""
        return [self.rsync_command(bundle_dir, version),
                self.ssh_base() + [self.destination, "sh -c " + shlex.quote(self.switch_script(version))]]

    def push(self, bundle_dir: str | Path, timeout_s: float = 120.0) -> PushResult:
        version = verify_bundle(bundle_dir)["bundle_version"]
        output = ""
        for command in self.commands(bundle_dir, version):
            try:
                done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s, check=False)
            except (OSError, subprocess.TimeoutExpired) as exc:
                raise TargetError(f"{self}: {command[0]} failed ({exc})") from None
            if done.returncode != 0:
                raise TargetError(f"ssh://{self.destination}{self.path}: {command[0]} exited {done.returncode}: "
                                  f"{done.stderr.strip()[-500:]}")
            output = done.stdout
        active = Path(output.strip().splitlines()[-1]).name if output.strip() else None
        return PushResult(f"ssh://{self.destination}{self.path}", version, active, None, {})


@dataclass(frozen=True)
class HttpTarget:
    url: str
    token_env: str = DEFAULT_TOKEN_ENV
    token_file_env: str = DEFAULT_TOKEN_FILE_ENV

    def _request(self, method: str, path: str, body: bytes | None, timeout_s: float) -> dict[str, Any]:
        token = read_token(self.token_env, self.token_file_env)
        if token is None:
            raise TargetError(f"{self.url}: no deploy token (set ${self.token_env} or ${self.token_file_env})")
        request = urllib.request.Request(f"{self.url.rstrip('/')}{path}", data=body, method=method,
                                         headers={"Authorization": f"Bearer {token}",
                                                  "Content-Type": "application/x-tar"})
        try:
            with urllib.request.urlopen(request, timeout=timeout_s) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode(errors="replace")[:500]
            raise TargetError(f"{self.url}{path}: HTTP {exc.code}: {detail}") from None
        except (urllib.error.URLError, OSError) as exc:
            raise TargetError(f"{self.url}{path}: unreachable ({exc})") from None

    def push(self, bundle_dir: str | Path, timeout_s: float = 120.0) -> PushResult:
        version = verify_bundle(bundle_dir)["bundle_version"]
        reply = self._request("PUT", "/deploy", bundle_tar(bundle_dir), timeout_s)
        return PushResult(self.url, version, reply.get("active_version"), reply.get("previous_version"), reply)

    def status(self, timeout_s: float = 10.0) -> dict[str, Any]:
        return self._request("GET", "/status", None, timeout_s)

    def rollback(self, timeout_s: float = 120.0) -> dict[str, Any]:
        return self._request("POST", "/rollback", b"", timeout_s)

    def reload(self, timeout_s: float = 120.0) -> dict[str, Any]:
        """Ask the runtime to serve its folder's ``current`` (after a local or ssh push)."""
        return self._request("POST", "/reload", b"", timeout_s)


Target = LocalTarget | SshTarget | HttpTarget


def parse_target(text: str, keep_releases: int = 3, token_env: str = DEFAULT_TOKEN_ENV,
                 token_file_env: str = DEFAULT_TOKEN_FILE_ENV) -> Target:
    """``deploy.target`` as a target; raises :class:`TargetError` naming what is wrong."""
    if "://" not in text:
        if not text:
            raise TargetError("deploy.target: empty")
        return LocalTarget(Path(text), keep_releases)
    parts = urlsplit(text)
    if parts.scheme == "ssh":
        if not parts.hostname or not parts.path or parts.path == "/":
            raise TargetError(f"deploy.target {text!r}: expected ssh://user@host[:port]/absolute/path")
        return SshTarget(parts.username, parts.hostname, parts.port, parts.path, keep_releases)
    if parts.scheme in ("http", "https"):
        if not parts.hostname or parts.path not in ("", "/"):
            raise TargetError(f"deploy.target {text!r}: expected http(s)://host:port (the runtime's deploy port)")
        return HttpTarget(f"{parts.scheme}://{parts.netloc}", token_env, token_file_env)
    raise TargetError(f"deploy.target {text!r}: scheme {parts.scheme!r} is not one of local path, ssh, http, https")


def push(target: Target, bundle_dir: str | Path, timeout_s: float = 120.0) -> PushResult:
    """Verify ``bundle_dir`` and push it to ``target``."""
    verify_bundle(bundle_dir)
    try:
        if isinstance(target, LocalTarget):
            return target.push(bundle_dir)
        return target.push(bundle_dir, timeout_s)
    except BundleError as exc:
        raise TargetError(f"push to {target}: {exc}") from exc
