#!/usr/bin/env bash
# The engine on the web, as CI checks it: the engine alone builds for wasm32-unknown-unknown;
# the page (web/) builds; the PyTorch fixtures run in it on Chromium's WebGPU (Dawn) with the
# CPU-tuned and the portable kernels (web/tests/conformance.mjs); and the page itself runs to
# the end in headless Chromium and reports its adapter and every row (web/tests/page.mjs).
#
#   scripts/check-web.sh        # screenshots and the page's JSON in $CARGO_TARGET_DIR/web/
#
# Needs node and npm; installs Debian's chromium if missing. Fails, never skips.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
target="${CARGO_TARGET_DIR:-$repo/target}"
out="$target/web"
mkdir -p "$out"

if [ ! -x /usr/bin/chromium ]; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq chromium >/dev/null
fi
npm ci --prefix web --no-audit --no-fund --loglevel=error

# 1. The page's module and its glue (build-web.sh installs the wasm32 target and
#    wasm-bindgen-cli on a fresh machine); 2. the engine alone, as an embedder's web build
#    compiles it (reusing the page's build of it).
start=$SECONDS
scripts/build-web.sh
CARGO_TARGET_DIR="$target/wasm" cargo build -q -p tgraph --target wasm32-unknown-unknown --release
echo "check-web.sh: wasm builds $((SECONDS - start)) s"

# Chromium's WebGPU as before the Mesa 25 lavapipe beside the system's: the loader does not
# show it to the browser (VK_LOADER_DRIVERS_DISABLE, by its manifest's name), so Dawn, which
# refuses Mesa 22.3, runs on its SwiftShader fallback (docs/web.md). On Mesa 25's lavapipe
# the fixtures took over ten minutes, compiling the CPU-tuned kernels in llvmpipe.
export VK_LOADER_DRIVERS_DISABLE='tgraph_mesa25_*'

# 3. The fixtures on Chromium's WebGPU, both kernel paths.
start=$SECONDS
node web/tests/conformance.mjs
echo "check-web.sh: fixtures $((SECONDS - start)) s"

# 4. The page, to the end.
start=$SECONDS
node web/tests/page.mjs "$out/page.png"
echo "check-web.sh: page $((SECONDS - start)) s"

# 5. The page's JSON reads as bench JSON: `tgraph bench --compare` beside a CLI run.
cargo run -q --bin tgraph -- bench --compare results/bench-quick-mesa25.json "$out/page.json" \
  --chart "$out/compare.png"
