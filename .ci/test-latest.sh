#!/usr/bin/env bash
# Not a gate: `make test` and the Hub 1.x lane against the newest releases pyproject.toml's ranges
# allow (no lock), in .venv-latest, so that upgrades are tried on purpose. When it passes, bump the
# locks with .ci/lock.sh in a commit of their own.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv-latest}
rm -rf "$VENV" .hub1-latest
make test VENV="$VENV" LOCK=
# The 1.x lane, unpinned: the newest 1.x client and its transport.
PY="$VENV/bin/python"
"$PY" -m pip install -q --disable-pip-version-check --no-deps --target .hub1-latest \
  'huggingface_hub>=1.0,<2' 'httpx>=0.23,<1' 'httpcore>=1,<2' certifi
echo "test-latest: huggingface_hub $(PYTHONPATH=.hub1-latest "$PY" -c 'import huggingface_hub as h; print(h.__version__)')"
PYTHONPATH=.hub1-latest HUB_EXPECT_MAJOR=1 PYTEST_DISABLE_PLUGIN_AUTOLOAD=1 \
  "$PY" -m pytest -p no:cacheprovider tests/test_hubserver.py tests/test_hub.py -q
"$VENV/bin/python" -m pip freeze --exclude-editable > "$VENV/freeze.txt"
echo "test-latest: passed; what it ran is in $VENV/freeze.txt (diff it against requirements/lock/main.txt)"
