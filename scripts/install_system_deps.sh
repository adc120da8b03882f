#!/usr/bin/env bash
# Debian packages the project needs, installed only when missing (so a second run is instant):
#   Mesa EGL / OSMesa  - MuJoCo's off-screen rendering on the CPU (MUJOCO_GL=egl or osmesa)
#   docker-compose     - `docker-compose config` validates docker-compose.yml without an engine
#   prometheus         - promtool checks deploy/prometheus/ ; a real Prometheus for the metrics test
#   ffmpeg-free libs are not needed: videos are written with imageio/opencv from the venv.
set -euo pipefail
packages=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libgles2 docker-compose prometheus)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
  SUDO=sudo
else
  SUDO=
fi
echo "installing Debian packages: ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
# --no-install-recommends keeps prometheus from pulling its web UI extras; no service is started here.
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
