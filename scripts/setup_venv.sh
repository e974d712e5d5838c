#!/usr/bin/env bash
# Creates .venv/ at the repository root and installs everything from the package registries.
# Idempotent: a second run only checks that the installed set still matches requirements.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
stamp="$venv/.requirements.sha"
want="$(cat "$root"/requirements*.txt "$root/setup.py" | sha256sum | cut -d' ' -f1)"
if [ -x "$venv/bin/python" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
echo "[setup] creating $venv and installing requirements (a few minutes on a fresh machine)"
python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip setuptools wheel
"$venv/bin/python" -m pip install --quiet -r "$root/requirements-dev.txt"
"$venv/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e "$root"
echo "$want" > "$stamp"
echo "[setup] done"
