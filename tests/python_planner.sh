#!/usr/bin/env bash
# Runs a Python planner in a cached virtualenv with the hiprehab package (clients/python, pip
# install -e with the zenoh extra of hiprehab.remote: its pyproject.toml and the iceoryx2 pin of
# requirements.txt) installed.
#
#   tests/python_planner.sh [PLANNER.py] [ARGS...]   # default planner: clients/python/hiprehab_planner.py
#   tests/python_planner.sh --setup                  # only create/update the venv
#
# The venv lives in $HIPREHAB_PY_VENV (default target/py-venv, outside the sources). It is
# created once and re-installed only when requirements.txt or pyproject.toml changes (sha256
# stamp; the package itself is an editable install, so its sources are used as they are), so reruns
# start the planner at once. Concurrent callers are serialised with flock. The planner inherits
# the environment (HIPREHAB_IOX2_PREFIX / HIPREHAB_IOX2_ROOT select the iceoryx2 domain) and its
# exit code is returned unchanged.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${HIPREHAB_PY_VENV:-$root/target/py-venv}"
req="$root/clients/python/requirements.txt"
python="${PYTHON:-python3}"
stamp="$venv/.hiprehab-requirements.sha256"
want="$(cat "$req" "$root/clients/python/pyproject.toml" | sha256sum | cut -d' ' -f1)"

setup() {
    if [[ -x "$venv/bin/python" && "$(cat "$stamp" 2>/dev/null || true)" == "$want" ]]; then
        return 0
    fi
    echo "[python_planner] preparing venv $venv" >&2
    command -v "$python" >/dev/null || { echo "[python_planner] FAIL: $python not found" >&2; exit 1; }
    if [[ ! -x "$venv/bin/python" ]]; then
        "$python" -m venv "$venv" || { echo "[python_planner] FAIL: '$python -m venv' (Debian: apt-get install python3-venv)" >&2; exit 1; }
    fi
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -e "$root/clients/python[zenoh]"
    echo "$want" > "$stamp"
}

mkdir -p "$(dirname "$venv")"
if command -v flock >/dev/null; then
    exec 9>"$venv.lock"
    flock 9
    setup
    flock -u 9
    exec 9>&-
else
    setup
fi

if [[ "${1:-}" == "--setup" ]]; then
    exit 0
fi
planner="$root/clients/python/hiprehab_planner.py"
if [[ "${1:-}" == *.py ]]; then
    planner="$1"
    shift
fi
exec "$venv/bin/python" "$planner" "$@"
