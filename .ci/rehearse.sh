#!/usr/bin/env bash
# A fresh-machine rehearsal of CI: clone this repository's main into a temp folder and run
# `CI=true bash .ci/run` there with empty caches — no .venv, no .hub1, no cached LeRobot lane venv
# (SAMBAR_CACHE), an empty pip cache (PIP_CACHE_DIR) — timing each lane. Prints a markdown table of
# the lanes (the form of docs/ci.md) and leaves the full log beside it.
#
#   bash .ci/rehearse.sh [--keep-pip-cache] [--ref REF] [--out DIR]
#
# --keep-pip-cache reuses the machine's pip cache (downloads only; versions come from the locks
# either way), which saves the ~5 GB of wheels the lanes fetch. Nothing outside the temp folder is
# read or written except that cache and DIR (default: a folder beside the clone, kept).
set -euo pipefail
SRC=$(cd "$(dirname "$0")/.." && pwd)
REF=main KEEP_PIP=0 OUT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --keep-pip-cache) KEEP_PIP=1 ;;
    --ref) REF=$2; shift ;;
    --out) OUT=$2; shift ;;
    *) echo "rehearse: unknown argument $1" >&2; exit 2 ;;
  esac
  shift
done
WORK=$(mktemp -d "${TMPDIR:-/tmp}/sambar-rehearsal.XXXXXX")
OUT=${OUT:-$WORK/result}
mkdir -p "$OUT"
git clone -q --branch "$REF" "$SRC" "$WORK/repo" 2>/dev/null || { git clone -q "$SRC" "$WORK/repo"; git -C "$WORK/repo" checkout -q "$REF"; }
COMMIT=$(git -C "$WORK/repo" rev-parse --short HEAD)
export SAMBAR_CACHE="$WORK/cache" XDG_CACHE_HOME="$WORK/xdg-cache" CI=true
[ "$KEEP_PIP" = 1 ] || export PIP_CACHE_DIR="$WORK/pip-cache"
# shared/ sits beside the project root, as on CI (the paper and notes some docs tests read).
[ -d "$SRC/../shared" ] && [ ! -e "$WORK/shared" ] && ln -s "$(cd "$SRC/../shared" && pwd)" "$WORK/shared"
echo "rehearse: $COMMIT in $WORK (pip cache: $([ "$KEEP_PIP" = 1 ] && echo kept || echo empty)); log: $OUT/ci.log"
start=$(date +%s)
rc=0
(cd "$WORK/repo" && bash .ci/run) > "$OUT/ci.log" 2>&1 < /dev/null || rc=$?
total=$(( $(date +%s) - start ))
cpu=$(grep -m1 "model name" /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//')
isa=$(grep -qw avx512f /proc/cpuinfo && echo AVX-512 || (grep -qw avx2 /proc/cpuinfo && echo AVX2 || echo "no AVX2"))
{
  echo "Rehearsal of \`$COMMIT\` on $(date -u +%Y-%m-%d), $(nproc) cores ($cpu, $isa), $(free -g | awk '/Mem:/{print $2}') GiB;"
  echo "empty caches: no .venv, no lane venvs, pip cache $([ "$KEEP_PIP" = 1 ] && echo "kept (downloads only)" || echo empty). Exit code $rc, $total s in all."
  echo
  echo "| lane | wall (s) | result | last line of its test runner |"
  echo "| --- | ---: | --- | --- |"
  grep -n "^ci-lane: " "$OUT/ci.log" | while IFS= read -r row; do
    line=${row%%:*}; rest=${row#*:ci-lane: }
    name=${rest%% *}; secs=$(echo "$rest" | awk '{print $2}' | tr -d s); lrc=${rest##*rc=}
    summary=$(head -n "$line" "$OUT/ci.log" | grep -E "[0-9]+ (passed|failed)|no tests ran|error" | tail -1 | sed 's/|/\\|/g')
    echo "| $name | $secs | $([ "$lrc" = 0 ] && echo pass || echo "FAIL (rc $lrc)") | $summary |"
  done
} | tee "$OUT/rehearsal.md"
exit "$rc"
