#!/usr/bin/env bash
# Every kernel on Dawn (Chrome's WebGPU implementation, Tint compiler): each entry point of
# each family in tgraph::internals::FAMILIES is parsed, validated and compiled into compute
# pipelines by the npm `webgpu` package's dawn.node, on a Mesa 25 lavapipe (Dawn refuses
# Debian 12's Mesa 22.3). Nothing is run. What CI runs; from the repository root or anywhere:
#
#   scripts/check-dawn.sh          # Mesa in $TGRAPH_MESA25_DIR, default ~/.cache/tgraph/mesa25
#
# Needs node (20 or later) and npm on PATH, and what scripts/install-mesa25.sh needs on
# Debian 12 (apt, root or sudo). Fails, never skips, when any of it is missing.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
mesa="${TGRAPH_MESA25_DIR:-$HOME/.cache/tgraph/mesa25}"

scripts/install-mesa25.sh "$mesa"
# shellcheck disable=SC1091
. "$mesa/env.sh"

# web/package-lock.json's packages (webgpu pins Dawn), into web/node_modules (git-ignored).
npm ci --prefix web --no-audit --no-fund --loglevel=error

cargo test --test dawn -- --ignored
echo "check-dawn.sh: every kernel compiled on Dawn (${SECONDS}s)"
