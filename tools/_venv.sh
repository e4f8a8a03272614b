# Sourced by tools/demo and tools/test (and so by CI): make sure .venv holds this project
# and exactly the locked versions of its runtime, test and build dependencies, installing them
# on a fresh machine (and again when pyproject.toml or the lock changes). The lock,
# requirements/dev.lock, carries a hash for every file: pip refuses anything else
# (docs/deployment.md, "The lock"; tools/lock makes it).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PYTHON="${PYTHON:-python3}"
LOCK="$ROOT/requirements/dev.lock"
stamp="$VENV/.kneectl-installed"
if [ ! -x "$VENV/bin/python" ]; then
    echo "setting up $VENV (first run: a minute or two)" >&2
    "$PYTHON" -m venv "$VENV"
fi
if [ ! -f "$stamp" ] || [ "$ROOT/pyproject.toml" -nt "$stamp" ] || [ "$LOCK" -nt "$stamp" ]; then
    echo "installing requirements/dev.lock into $VENV ($(grep -c '^[a-z].*==' "$LOCK") pinned packages, hashes checked)" >&2
    "$VENV/bin/python" -m pip install --quiet --require-hashes -r "$LOCK" >&2
    # the project itself, editable, built with the locked setuptools: nothing unlocked is fetched
    "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e "$ROOT" >&2
    touch "$stamp"
fi
export PATH="$VENV/bin:$PATH"
cd "$ROOT"
