#!/usr/bin/env bash
# The engine's GPU suite on the system's own lavapipe alone (Debian 12's Mesa 22.3), so that
# it stays green while scripts/install-lavapipe.sh makes Mesa 25 the default adapter beside it:
# the ops (tests/ops), the gradient checks, the fused step, the step API, the limits, the
# committed bitwise step (tests/step_bits.rs, whose file has a block per Mesa), and the lab's
# PyTorch parity. Only the system's ICD is visible to the Vulkan loader (VK_ICD_FILENAMES),
# and the tests' engine must open a Mesa 22 adapter (WGPU_ADAPTER_NAME="Mesa 22"): another
# one, or none, fails them.
#
# Run from the repository root or a copy of it (as .ci/run does); honours CARGO_TARGET_DIR and
# names no package (`-p`), so it reuses the build of a plain `cargo test`.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
icd="$(ls /usr/share/vulkan/icd.d/lvp_icd*.json 2>/dev/null | head -n1 || true)"
if [ -z "$icd" ]; then
  echo "check-mesa22.sh: no system lavapipe (/usr/share/vulkan/icd.d/lvp_icd*.json); run scripts/install-lavapipe.sh" >&2
  exit 1
fi
VK_ICD_FILENAMES="$icd" WGPU_BACKEND=vulkan WGPU_ADAPTER_NAME="Mesa 22" \
  cargo test --test ops --test gradcheck --test fused --test head --test limits --test step_bits \
  --test parity
echo "check-mesa22.sh: the GPU suite passed on the system's lavapipe ($icd, ${SECONDS}s)"
