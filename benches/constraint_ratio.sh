#!/usr/bin/env bash
# What an Ms limit costs as whole processes: `tune --pop 4096 --device cpu -q --json` and the same
# with `--ms-max 1.4`, run back to back PAIRS times (default 100), each binary given in turn
# inside every pair's round, so that binaries compared share the host's minute.
#
#   benches/constraint_ratio.sh [PAIRS] [BINARY...]    # default: 100 target/release/ibl-gpu
#
# Prints per binary the median plain and constrained wall times, the ratio of those medians and
# the median of the per-pair ratios. The host's speed drifts by tens of percent within minutes on
# shared machines; a pair's two runs are seconds apart, so the per-pair ratio is the steadier one.
set -u
PAIRS=${1:-100}
shift || true
BINS=("$@")
if [ ${#BINS[@]} -eq 0 ]; then
  BINS=("$(dirname "$0")/../target/release/ibl-gpu")
fi
for b in "${BINS[@]}"; do
  if [ ! -x "$b" ]; then
    echo "constraint_ratio.sh: no binary at $b (cargo build --release first)" >&2
    exit 2
  fi
done
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
ms() { local s e; s=$(date +%s%N); "$@" >/dev/null || exit 1; e=$(date +%s%N); echo $(((e - s) / 1000)); }
for _ in $(seq "$PAIRS"); do
  for k in "${!BINS[@]}"; do
    b=${BINS[$k]}
    p=$(ms "$b" tune --pop 4096 --device cpu -q --json)
    m=$(ms "$b" tune --pop 4096 --device cpu -q --json --ms-max 1.4)
    echo "$p $m" >>"$TMP/$k"
  done
done
for k in "${!BINS[@]}"; do
  python3 - "$TMP/$k" "${BINS[$k]}" <<'PY'
import statistics as st
import sys

rows = [tuple(map(int, line.split())) for line in open(sys.argv[1])]
plain = st.median(r[0] for r in rows) / 1000
limited = st.median(r[1] for r in rows) / 1000
paired = st.median(m / p for p, m in rows)
print(
    f"{sys.argv[2]}: {len(rows)} pairs, plain median {plain:.1f} ms, --ms-max 1.4 median "
    f"{limited:.1f} ms, ratio of medians {limited / plain:.2f}, median of paired ratios {paired:.2f}"
)
PY
done
