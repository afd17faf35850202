#!/usr/bin/env bash
# The device run for a machine with a GPU and no Rust toolchain: a prebuilt release binary
# (`cargo build --release` elsewhere, copied along with the Vulkan loader, libvulkan1, and the
# vendor's ICD) checks the adapter against the CPU kernel, then times GA runs and tune beside the
# CPU. Everything goes into one results file; the whole run is meant to take under 9 minutes.
#
#   benches/device.sh [BINARY] [RESULTS]     # default: ./ibl-gpu or target/release/ibl-gpu,
#                                            # results-<host>-<UTC time>.txt
#
# Each step has its own time limit (`timeout`; 510 s in all), so a hung driver costs one step,
# not the run.
set -u
BIN=${1:-}
if [ -z "$BIN" ]; then
  for c in ./ibl-gpu "$(dirname "$0")/../target/release/ibl-gpu"; do
    if [ -x "$c" ]; then BIN=$c; break; fi
  done
fi
if [ -z "$BIN" ] || [ ! -x "$BIN" ]; then
  echo "device.sh: no ibl-gpu binary (give its path)" >&2
  exit 2
fi
OUT=${2:-results-$(hostname)-$(date -u +%Y%m%dT%H%M%SZ).txt}
export NODEVICE_SELECT=${NODEVICE_SELECT:-1}
start=$(date +%s)

step() {
  # step LIMIT_S TITLE ARGS...
  local limit=$1 title=$2
  shift 2
  {
    echo "### $title"
    echo "\$ ibl-gpu $*"
  } >>"$OUT"
  local t0 t1 rc
  t0=$(date +%s%N)
  timeout "$limit" "$BIN" "$@" >>"$OUT" 2>&1
  rc=$?
  t1=$(date +%s%N)
  echo "# exit $rc, $(( (t1 - t0) / 1000000 )) ms" >>"$OUT"
  echo >>"$OUT"
  echo "$title: exit $rc" >&2
}

{
  echo "# ibl-gpu device run, $(date -u +%Y-%m-%dT%H:%M:%SZ), host $(hostname)"
  echo "# binary: $BIN ($("$BIN" --version 2>&1))"
  echo "# cpu: $(grep -m1 'model name' /proc/cpuinfo 2>/dev/null | cut -d: -f2- | xargs), $(nproc) threads"
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | sed 's/^/# gpu: /'
  echo
} >"$OUT"

step 20 "adapters" devices --json
step 60 "shader and GA passes against the CPU kernel" check-device --json
# Evaluator throughput and the GA's share: the modern GA at 4096, 65 536 and 1 048 576, P = 100
# and 1000, 100 generations, GPU rows beside the CPU rows (the CPU rows at 1 048 576 once).
step 60 "bench P 100" bench --device gpu --sizes 4096,65536 --horizon 100 --repeat 3 --json
step 60 "bench P 1000" bench --device gpu --sizes 4096,65536 --horizon 1000 --repeat 3 --json
step 90 "bench 1 048 576, P 100" bench --device gpu --sizes 1048576 --horizon 100 --repeat 1 --json
step 105 "bench 1 048 576, P 1000" bench --device gpu --sizes 1048576 --horizon 1000 --repeat 1 --json
# The main job as a whole process, GPU beside CPU.
for pop in 4096 65536; do
  for dev in gpu cpu; do
    step 15 "tune --pop $pop --device $dev" tune --pop "$pop" --device "$dev" --json
  done
done
# The paper's GA bred on the device (its passes: sort, apportionment, crossover, mutation).
step 15 "tune --ga paper --pop 65536 --device gpu" tune --ga paper --pop 65536 --device gpu --json
# What the Ms limit costs: each size plain and under it, alternated, margins in the shader.
step 40 "bench --ms-max 1.4" bench --device gpu --sizes 4096,65536 --ms-max 1.4 --repeat 3 --json
echo "# total $(( $(date +%s) - start )) s" >>"$OUT"
echo "wrote $OUT" >&2
