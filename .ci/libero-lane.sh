#!/usr/bin/env bash
# The LIBERO lane: install the offline LIBERO backend (requirements/libero-lane.txt) into the main
# venv and run the LIBERO tests; here a missing backend is a failure, not a skip.
#
# The backend does not move the main lane's pins (mujoco 3.3.0, metaworld 3.1.1), so it needs no
# venv of its own; it is kept out of the `dev` extra only because it is ~1 GB. The install is
# skipped while requirements/libero-lane.txt and its lock are unchanged (hash stamp in the venv).
set -euo pipefail
cd "$(dirname "$0")/.."
REQ=requirements/libero-lane.txt
LOCK=requirements/lock/libero.txt  # the main lane's lock plus the backend's packages (.ci/lock.sh)
VENV=${VENV:-.venv}
make install >/dev/null
STAMP="$VENV/.libero-$(cat "$REQ" "$LOCK" | sha256sum | cut -c1-12)"
if [ ! -f "$STAMP" ]; then
  echo "libero lane: installing $REQ into $VENV (once)"
  "$VENV/bin/python" -m pip install -q -r "$REQ" -c "$LOCK"
  touch "$STAMP"
fi
# Software EGL (Mesa) renders on a CPU machine; a GPU machine uses its EGL driver.
export MUJOCO_GL=${MUJOCO_GL:-egl}
export SAMBAR_LIBERO_LANE=1  # tests/test_libero.py: no backend is a failure here
"$VENV/bin/python" -m pytest -q -m libero -p no:cacheprovider tests/test_libero.py -rs "$@"
