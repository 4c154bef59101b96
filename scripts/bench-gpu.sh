#!/usr/bin/env bash
# The benchmark on a machine with a GPU, through Vulkan, against PyTorch on the same GPU:
# the engine's GPU tests, `tgraph bench --quick --pytorch --pytorch-device cuda` and its chart,
# in at most 5 minutes (each stage has its own time limit). Writes into OUT_DIR (default
# bench-out): adapters.txt, tests.txt, bench.json, bench.txt, bench.png; prints where.
#
#   scripts/bench-gpu.sh [OUT_DIR] [ADAPTER]      run (on the GPU machine)
#   scripts/bench-gpu.sh --prepare DIR            build what the run needs (on a build machine)
#
# ADAPTER: a substring of the adapter's label, e.g. "NVIDIA H100 (Vulkan)"; default: the
# first Vulkan adapter that is not a CPU implementation, by its full "name (Vulkan)" label.
#
# What the GPU machine needs (nothing is downloaded or built there if these are given):
#   TGRAPH_PYTHON  a Python whose torch is a CUDA build and sees the GPU (required; also
#                  used to read the adapter list). `--pytorch-device cuda` fails at once,
#                  with one line, if it is not.
#   TGRAPH_BIN     a prebuilt release `tgraph` (default: target/release/tgraph; built with
#                  cargo only if missing and cargo is there).
#   TGRAPH_TESTS   a folder of prebuilt test executables (default: DIR/tests next to
#                  TGRAPH_BIN when made by --prepare; else `cargo test --release` if cargo
#                  is there). `--prepare DIR` writes DIR/tgraph and DIR/tests/ from this tree.
#   The working tree (benches/pytorch_step.py, scripts/tgraph_reference.py) and a Vulkan
#   driver for the GPU (the NVIDIA driver's ICD).
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
# The engine's GPU-relevant test targets: every op against its f64 reference and finite
# differences, the fused kernels and the portable dense layers' variants (tile sizes, split-K,
# vec4 loads) (ops); the whole head's gradients (gradcheck); the fused schedule against the
# tape (fused); the whole head (head).
# Time limits (seconds), 300 in all: adapters 10 + 10, tests 90 together, bench 170, chart 20.
gpu_tests=(ops gradcheck fused head)

if [ "${1:-}" = "--prepare" ]; then
  dir="${2:?--prepare DIR}"
  mkdir -p "$dir/tests"
  cargo build --release -p tgraph-lab --bin tgraph
  cp "${CARGO_TARGET_DIR:-target}/release/tgraph" "$dir/tgraph"
  for t in "${gpu_tests[@]}"; do
    exe=$(cargo test --release --test "$t" --no-run --message-format=json 2>/dev/null \
      | sed -n 's/.*"executable":"\([^"]*\)".*/\1/p' | tail -n 1)
    [ -n "$exe" ] || { echo "bench-gpu: building test $t failed" >&2; exit 1; }
    cp "$exe" "$dir/tests/$t"
  done
  echo "bench-gpu: prepared $dir (carry it; run with TGRAPH_BIN=$dir/tgraph)"
  exit 0
fi

out="${1:-bench-out}"
mkdir -p "$out"
out=$(cd "$out" && pwd)
py="${TGRAPH_PYTHON:?TGRAPH_PYTHON: a Python with a CUDA build of torch}"
bin="${TGRAPH_BIN:-target/release/tgraph}"
if [ ! -x "$bin" ]; then
  command -v cargo >/dev/null || { echo "bench-gpu: no $bin and no cargo; give TGRAPH_BIN" >&2; exit 1; }
  timeout 600 cargo build --release --quiet -p tgraph-lab --bin tgraph
fi
tests="${TGRAPH_TESTS:-$(dirname "$bin")/tests}"

timeout 10 "$bin" adapters | tee "$out/adapters.txt"
adapter="${2:-}"
if [ -z "$adapter" ]; then
  adapter=$(timeout 10 "$bin" adapters --json | "$py" -c '
import json, sys
a = [x for x in json.load(sys.stdin) if x["backend"] == "Vulkan" and x["device_type"] != "Cpu"]
print(a[0]["name"] + " (Vulkan)" if a else "")')
fi
[ -n "$adapter" ] || { echo "bench-gpu: no Vulkan GPU adapter found" >&2; exit 1; }
echo "bench-gpu: adapter $adapter"

# 1. The GPU tests on that adapter (the engine's tests open WGPU_ADAPTER_NAME).
export WGPU_ADAPTER_NAME="$adapter"
{
  if [ -d "$tests" ]; then
    # One limit for all of them: each test gets what the earlier ones left.
    deadline=$((SECONDS + 90))
    for t in "${gpu_tests[@]}"; do
      left=$((deadline - SECONDS))
      [ "$left" -gt 0 ] || { echo "bench-gpu: no time left for test $t" >&2; exit 1; }
      timeout "$left" "$tests/$t" --test-threads 1
    done
  else
    # Without prebuilt tests the build comes first: not within the 5 minutes.
    timeout 600 cargo test --release $(printf -- '--test %s ' "${gpu_tests[@]}") -- --test-threads 1
  fi
} 2>&1 | tee "$out/tests.txt"

# 2. The bench against PyTorch on the GPU, with the chart; 3. the chart again from the JSON
# (a check that the file reads back).
TGRAPH_PYTHON="$py" timeout 170 "$bin" bench --quick --adapter "$adapter" --pytorch --pytorch-device cuda \
  --json "$out/bench.json" --chart "$out/bench.png" 2>&1 | tee "$out/bench.txt"
timeout 20 "$bin" bench --from-json "$out/bench.json" --chart "$out/bench.png" >/dev/null
echo "bench-gpu: wrote $out/bench.json, $out/bench.png, $out/bench.txt, $out/tests.txt"
