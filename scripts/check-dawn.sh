#!/usr/bin/env bash
# Every kernel on Dawn (Chrome's WebGPU implementation, Tint compiler): each entry point of
# each family in tgraph::internals::FAMILIES is parsed, validated and compiled into compute
# pipelines by the npm `webgpu` package's dawn.node, on a Mesa 25 lavapipe (Dawn refuses
# Debian 12's Mesa 22.3). Nothing is run. What CI runs; from the repository root or anywhere:
#
#   scripts/check-dawn.sh
#
# Needs node (20 or later) and npm on PATH, and a Mesa >= 24 lavapipe: the system's, or on
# Debian 12 the one scripts/install-lavapipe.sh installs beside it (apt, root or sudo). Only
# that lavapipe is visible to Dawn here (VK_ICD_FILENAMES). Fails, never skips, when any of it
# is missing.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
VK_ICD_FILENAMES="$(scripts/install-lavapipe.sh --print-icd)"
export VK_ICD_FILENAMES

# web/package-lock.json's packages (webgpu pins Dawn), into web/node_modules (git-ignored).
npm ci --prefix web --no-audit --no-fund --loglevel=error

cargo test --test dawn -- --ignored
echo "check-dawn.sh: every kernel compiled on Dawn (${SECONDS}s)"
