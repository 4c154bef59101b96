#!/usr/bin/env bash
# Runs the engine's GPU suite — the ops (tests/ops), the fused step (tests/fused.rs), the step
# API (tests/head.rs) and the lab's PyTorch parity (lab/tests/parity.rs) — on SwiftShader,
# Google's CPU Vulkan implementation, which Debian ships inside the chromium package: a second
# Vulkan implementation beside lavapipe (4-wide subgroups where lavapipe has 8).
#
# Only SwiftShader's ICD is visible to the Vulkan loader (VK_ICD_FILENAMES), wgpu is kept to
# Vulkan (WGPU_BACKEND) and the tests' engine must open an adapter whose name contains
# "SwiftShader" (WGPU_ADAPTER_NAME, which every test engine honours): any other adapter, or
# none, fails the tests; nothing is skipped.
#
# Run from the repository root or a copy of it (as .ci/run does); honours CARGO_TARGET_DIR, and
# names no package (`-p`), so it reuses the build of a plain `cargo test`.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"

# The ICD file is in chromium-common, which the chromium package depends on.
find_icd() { dpkg -L chromium chromium-common 2>/dev/null | grep '/vk_swiftshader_icd\.json$' | head -n 1 || true; }
icd="$(find_icd)"
if [ -z "$icd" ]; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq chromium >/dev/null
  icd="$(find_icd)"
fi
if [ -z "$icd" ] || [ ! -f "$icd" ]; then
  echo "error: no vk_swiftshader_icd.json in the chromium packages (dpkg -L chromium chromium-common)" >&2
  exit 1
fi

export VK_ICD_FILENAMES="$icd"
export WGPU_BACKEND=vulkan
export WGPU_ADAPTER_NAME=SwiftShader

# The adapter the tests will open, for the log (and a first failure if SwiftShader is absent).
cargo build -q --bin tgraph
bin="${CARGO_TARGET_DIR:-$repo/target}/debug/tgraph"
adapters="$("$bin" adapters)"
echo "$adapters"
if ! grep -q SwiftShader <<<"$adapters"; then
  echo "error: SwiftShader is not among the adapters (ICD $icd)" >&2
  exit 1
fi

start=$SECONDS
status=0
cargo test --no-fail-fast --test ops --test fused --test head --test parity || status=$?
echo "suite on SwiftShader: $((SECONDS - start)) s"
exit "$status"
