"""Debian's chromium for the Playwright browser tests (the annotation page, the MLflow UI).

Playwright never downloads a browser here: the tests launch /usr/bin/chromium, which the
``chromium`` fixture installs with apt-get when missing (as root); without it the test is skipped.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
                 "--disable-default-apps", "--disable-sync", "--no-first-run", "--disable-gpu"]


@pytest.fixture(scope="module")
def chromium() -> Path:
    if not CHROMIUM.exists():
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            pytest.skip("Debian chromium is missing and cannot be installed here (needs root and apt-get)")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        result = subprocess.run(["apt-get", "install", "-y", "--no-install-recommends", "chromium"], env=env,
                                capture_output=True, text=True)
        if result.returncode != 0 or not CHROMIUM.exists():
            pytest.skip(f"apt-get install chromium failed: {result.stderr.strip()[-300:]}")
    return CHROMIUM
