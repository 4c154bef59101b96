#!/usr/bin/env bash
# Runs the benchmark on a machine with a GPU, through Vulkan, and writes the JSON the README's
# performance table is made from: scripts/bench-gpu.sh [OUT_DIR] [ADAPTER]
# ADAPTER is a substring of the adapter's name (default: the first non-CPU Vulkan adapter).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-bench-out}"
mkdir -p "$out"
cargo build --release --quiet
./target/release/tgraph adapters | tee "$out/adapters.txt"
adapter="${2:-}"
if [ -z "$adapter" ]; then
  # The first Vulkan adapter that is not a CPU implementation.
  adapter=$(./target/release/tgraph adapters --json | python3 -c '
import json, sys
a = [x for x in json.load(sys.stdin) if x["backend"] == "Vulkan" and x["device_type"] != "Cpu"]
print(a[0]["name"] if a else "")')
fi
[ -n "$adapter" ] || { echo "no Vulkan GPU adapter found" >&2; exit 1; }
./target/release/tgraph bench --adapter "$adapter" --json "$out/bench.json" | tee "$out/bench.txt"
