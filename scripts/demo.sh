#!/usr/bin/env bash
# The main job: sets up .venv/ if needed, then runs the closed-loop demo (LASA demonstrations ->
# trainer_node -> retrain -> policy_node drives sim_node to the goal), writing out/closed_loop.png.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup_venv.sh"
cd "$root"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}"
exec "$root/.venv/bin/python" -m cvf_ros.demo.closed_loop "$@"
