"""A real ``dexknot serve`` process on loopback for the runtime tests and the benchmark."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TOKEN = "test-token-0123456789"
START_TIMEOUT_S = 240.0  # imports and warm-up on a loaded 2-core machine


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    """``python -m dexknot.cli serve --bundle DIR`` in its own process group; stopped with the group."""

    def __init__(self, bundle: Path, log_path: Path, extra_args: tuple[str, ...] = (),
                 token: str | None = TOKEN, prefix: tuple[str, ...] = ()) -> None:
        """``prefix``: a command the server runs under (e.g. ``("taskset", "-c", "0,1")``)."""
        self.port, self.deploy_port = free_port(), free_port()
        env = {**os.environ, "PYTHONPATH": f"{REPO / 'src'}{os.pathsep}{REPO}"}
        env.pop("DEXKNOT_DEPLOY_TOKEN_FILE", None)
        if token is None:
            env.pop("DEXKNOT_DEPLOY_TOKEN", None)
        else:
            env["DEXKNOT_DEPLOY_TOKEN"] = token
        self.log_path = log_path
        self._log = open(log_path, "ab")
        self.process = subprocess.Popen(
            [*prefix, sys.executable, "-m", "dexknot.cli", "--params", str(REPO / "params.yaml"), "serve", "--bundle",
             str(bundle), "--port", str(self.port), "--deploy-port", str(self.deploy_port), *extra_args],
            stdout=self._log, stderr=subprocess.STDOUT, env=env, start_new_session=True)

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def deploy_url(self) -> str:
        return f"http://127.0.0.1:{self.deploy_port}"

    def health(self) -> dict:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/healthz", timeout=5) as response:
            assert response.status == 200
            return json.loads(response.read())

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited {self.process.returncode}: {self.log_path.read_text()[-3000:]}")
            try:
                return self.health()
            except OSError:
                time.sleep(0.2)
        raise TimeoutError(f"server not ready after {timeout_s} s: {self.log_path.read_text()[-3000:]}")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, sig)
            self.process.wait(timeout=30)
        self._log.close()
