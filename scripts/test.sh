#!/usr/bin/env bash
# The whole test suite: sets up .venv/ if needed, then runs pytest (core, ROS over DDS, colcon
# build, linters). Each run gets its own ROS_DOMAIN_ID and localhost-only discovery.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup_venv.sh"
cd "$root"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}"
exec "$root/.venv/bin/python" -m pytest -q -p no:cacheprovider "$@"
