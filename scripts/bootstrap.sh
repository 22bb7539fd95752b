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
    if [ -d "$INTAP_VENV" ]; then _why="requirements.lock or pyproject.toml changed"; else _why="first run"; fi
    echo "intap: setting up the environment in $INTAP_VENV ($_why; a minute or two)..." >&2
    _log="$INTAP_ROOT/.venv-setup.log"
    _pip() { "$INTAP_VENV/bin/python" -m pip --disable-pip-version-check "$@" >>"$_log" 2>&1; }
    : >"$_log"
    if ! { "$_py" -m venv "$INTAP_VENV" >>"$_log" 2>&1 \
           && _pip install --upgrade pip \
           && _pip install -r "$INTAP_ROOT/requirements.lock" \
           && _pip install --no-deps -e "$INTAP_ROOT"; }; then
        tail -n 30 "$_log" >&2
        echo "intap: setting up the environment failed; the whole log is in $_log" >&2
        exit 1
    fi
    rm -f "$INTAP_VENV"/.installed-*
    touch "$_stamp"
    echo "intap: environment ready" >&2
fi
