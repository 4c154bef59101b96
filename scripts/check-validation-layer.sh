#!/usr/bin/env bash
# Runs the engine's GPU suite — the ops (tests/ops), the fused step (tests/fused.rs), the step
# API (tests/head.rs) and the lab's PyTorch parity (lab/tests/parity.rs) — on lavapipe with
# the Khronos validation layer on, and fails if the layer reports any error or warning.
#
# The layer is enabled twice over: by the loader (VK_INSTANCE_LAYERS) and by wgpu
# (WGPU_VALIDATION=1, which the engine's instance honours; wgpu then also turns on the layer's
# synchronization validation). Its messages go through a settings file (VK_LAYER_SETTINGS_PATH)
# to file descriptor 3, a pipe into the log: every instance the tests create opens the log
# afresh, and a pipe, unlike a regular file, is not truncated by that. Before the suite, the
# loader's report (VK_LOADER_DEBUG=layer) must show the layer inserted into an instance and the
# layer's status message must reach the log.
#
# Run from the repository root or a copy of it (as .ci/run does); honours CARGO_TARGET_DIR, and
# names no package (`-p`), so it reuses the build of a plain `cargo test`.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
scripts/install-lavapipe.sh
manifest=/usr/share/vulkan/explicit_layer.d/VkLayer_khronos_validation.json
if [ ! -f "$manifest" ]; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq vulkan-validationlayers >/dev/null
fi
icd="$(ls /usr/share/vulkan/icd.d/lvp_icd*.json | head -n 1)"

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
log="$work/validation.log"
: >"$log"
cat >"$work/vk_layer_settings.txt" <<EOF
khronos_validation.debug_action = VK_DBG_LAYER_ACTION_LOG_MSG
khronos_validation.log_filename = /dev/fd/3
khronos_validation.report_flags = error,warn
EOF

# lavapipe alone, on Vulkan, with the layer.
export VK_ICD_FILENAMES="$icd"
export WGPU_BACKEND=vulkan
export WGPU_ADAPTER_NAME=llvmpipe
export VK_INSTANCE_LAYERS=VK_LAYER_KHRONOS_validation
export WGPU_VALIDATION=1
# No shader debug information (wgpu's DEBUG flag, on by default in debug builds): with it, naga
# writes `OpSource WGSL` (source language 10), which the SPIR-V validator inside this layer
# version (Debian 12's 1.3.239) predates; it rejects every module at that operand ("Invalid
# source language operand: 10") and validates nothing else in it.
export WGPU_DEBUG=0
export VK_LAYER_SETTINGS_PATH="$work"

# The layer is really on and writes to the log: with informational messages reported too, one
# instance (`tgraph adapters`) must log the layer's "Khronos Validation Layer Active" status,
# naming this settings file; the loader must say it inserted the layer.
cargo build -q --bin tgraph
bin="${CARGO_TARGET_DIR:-$repo/target}/debug/tgraph"
mkdir "$work/info"
sed 's/^khronos_validation.report_flags = .*/khronos_validation.report_flags = error,warn,info/' \
  "$work/vk_layer_settings.txt" >"$work/info/vk_layer_settings.txt"
{ VK_LAYER_SETTINGS_PATH="$work/info" VK_LOADER_DEBUG=layer "$bin" adapters 3>&1 >"$work/loader.txt" 2>&1; } \
  | cat >"$work/info/validation.log"
if ! grep -q 'Insert instance layer "VK_LAYER_KHRONOS_validation"' "$work/loader.txt" \
  || ! grep -q "Khronos Validation Layer Active" "$work/info/validation.log" \
  || ! grep -q "Settings File: Found at $work/info/vk_layer_settings.txt" "$work/info/validation.log"; then
  cat "$work/loader.txt" "$work/info/validation.log" >&2
  echo "error: the validation layer is not on, or its messages do not reach the log" >&2
  exit 1
fi
grep -m1 -o 'Insert instance layer "VK_LAYER_KHRONOS_validation".*' "$work/loader.txt"
grep -o 'Khronos Validation Layer Active:' "$work/info/validation.log" | head -n 1
grep '^#0' "$work/loader.txt" || true

start=$SECONDS
status=0
{ cargo test --no-fail-fast --test ops --test fused --test head --test parity 3>&1 1>&2; } | cat >>"$log" || status=$?
echo "suite with the validation layer: $((SECONDS - start)) s"
if [ -s "$log" ]; then
  echo "error: the validation layer reported:" >&2
  cat "$log" >&2
  exit 1
fi
exit "$status"
