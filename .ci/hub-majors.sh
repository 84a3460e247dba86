#!/usr/bin/env bash
# Run the Hub tests again under huggingface_hub 1.x (the main venv has 2.x).
#
# 1.x is installed with --target into .hub1/ (gitignored) and put first on PYTHONPATH, so no
# second venv is needed. Only the packages that differ from the venv go there: huggingface_hub
# itself and httpx/httpcore/certifi (1.x uses httpx, 2.x the httpx2 fork); every other
# dependency (filelock, fsspec, hf-xet, packaging, pyyaml, tqdm, typing-extensions) is shared.
# Idempotent: skips the install when .hub1/ already holds a 1.x client.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PY:-.venv/bin/python}"
TARGET=.hub1

installed_major() {
  PYTHONPATH="$TARGET" "$PY" -c 'import huggingface_hub as h; print(h.__version__.split(".")[0])' 2>/dev/null || true
}

if [ "$(installed_major)" != "1" ]; then
  start=$(date +%s)
  rm -rf "$TARGET"
  "$PY" -m pip install -q --disable-pip-version-check --no-deps --target "$TARGET" \
    'huggingface_hub>=1.0,<2' 'httpx>=0.23,<1' 'httpcore>=1,<2' certifi
  echo "hub-majors: installed huggingface_hub 1.x into $TARGET in $(( $(date +%s) - start ))s"
fi

# The conftest normally loads the plugin; load it explicitly only if it does not.
plugin=()
grep -qs "hub_fixtures" tests/conftest.py || plugin=(-p tests.hub_fixtures)

tests=(tests/test_hubserver.py)
[ -f tests/test_hub.py ] && tests+=(tests/test_hub.py)

echo "hub-majors: huggingface_hub $(PYTHONPATH="$TARGET" "$PY" -c 'import huggingface_hub as h; print(h.__version__)')"
PYTHONPATH="$TARGET${PYTHONPATH:+:$PYTHONPATH}" HUB_EXPECT_MAJOR=1 \
  "$PY" -m pytest "${plugin[@]}" "${tests[@]}" -q
