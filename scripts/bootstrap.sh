# Sourced by ./intap and ./run-tests: creates the project's virtual environment on first
# use (Python 3.11, versions from requirements.lock) and again whenever the lock changes.
set -euo pipefail
INTAP_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
INTAP_VENV=${INTAP_VENV:-$INTAP_ROOT/.venv}
_lock_hash=$(cat "$INTAP_ROOT/requirements.lock" "$INTAP_ROOT/pyproject.toml" | sha256sum | cut -c1-16)
_stamp="$INTAP_VENV/.installed-$_lock_hash"
if [ ! -f "$_stamp" ]; then
    _py=$(command -v python3.11 || command -v python3 || true)
    if [ -z "$_py" ] || ! "$_py" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
        echo "intap: needs Python 3.11 (python3.11 on PATH); found: ${_py:-none}" >&2
        exit 1
    fi
    echo "intap: setting up the environment in $INTAP_VENV (first run, about a minute)..." >&2
    "$_py" -m venv "$INTAP_VENV"
    "$INTAP_VENV/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip >&2
    "$INTAP_VENV/bin/python" -m pip install --quiet --disable-pip-version-check -r "$INTAP_ROOT/requirements.lock" >&2
    "$INTAP_VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps -e "$INTAP_ROOT" >&2
    rm -f "$INTAP_VENV"/.installed-*
    touch "$_stamp"
fi
