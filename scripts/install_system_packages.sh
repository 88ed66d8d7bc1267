#!/usr/bin/env bash
# Install the Debian packages DexKnot needs, only those that are missing.
#   libgl1 libegl1   open3d, and MuJoCo's EGL offscreen rendering on Mesa
#   libusb-1.0-0     open3d and pyrealsense2
#   ca-certificates  TLS for pip and for dvc's pygit2 (`dvc exp run` fails without it)
#   git              DVC works inside a git repository
#   python3-venv     the project's virtual environment (bare Debian lacks ensurepip)
set -euo pipefail

PACKAGES=(libgl1 libegl1 libusb-1.0-0 ca-certificates git)
if ! python3 -c 'import ensurepip, venv' >/dev/null 2>&1; then
  PACKAGES+=(python3-venv python3-pip)
fi

missing=()
for pkg in "${PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$pkg")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
echo "installing system packages: ${missing[*]}"
if [ "$(id -u)" -eq 0 ]; then
  SUDO=""
elif command -v sudo >/dev/null 2>&1; then
  SUDO="sudo"
else
  echo "error: missing system packages (${missing[*]}) and no root or sudo to install them" >&2
  exit 1
fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
