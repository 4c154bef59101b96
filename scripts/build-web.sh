#!/usr/bin/env bash
# Builds the engine for the browser: the wasm32 module of web/ (crate tgraph-web, release)
# and its JavaScript glue into web/pkg/, which web/index.html loads. Installs what it needs
# on first use: Rust's wasm32-unknown-unknown target and wasm-bindgen-cli at the version of
# the wasm-bindgen crate in Cargo.lock (the two must match).
#
#   scripts/build-web.sh            # then serve web/ (docs/web.md)
#
# Build output goes to "${CARGO_TARGET_DIR:-target}/wasm" (a target directory of its own, so
# a native build running beside it is not blocked) and web/pkg/ (git-ignored).
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
cd "$repo"
target_dir="${CARGO_TARGET_DIR:-$repo/target}/wasm"

rustup target list --installed 2>/dev/null | grep -qx wasm32-unknown-unknown \
  || rustup target add wasm32-unknown-unknown
want="$(awk '/^name = "wasm-bindgen"$/ { getline; gsub(/[^0-9.]/, ""); print; exit }' Cargo.lock)"
have="$(wasm-bindgen --version 2>/dev/null | awk '{ print $2 }' || true)"
if [ "$have" != "$want" ]; then
  echo "installing wasm-bindgen-cli $want (found: ${have:-none})" >&2
  cargo install -q wasm-bindgen-cli --version "$want"
fi

commit="$(git rev-parse --short HEAD 2>/dev/null || echo unknown)"
TGRAPH_COMMIT="$commit" CARGO_TARGET_DIR="$target_dir" \
  cargo build -q -p tgraph-web --target wasm32-unknown-unknown --release
wasm-bindgen --target web --no-typescript --out-dir web/pkg \
  "$target_dir/wasm32-unknown-unknown/release/tgraph_web.wasm"
echo "web/pkg: $(du -sh web/pkg | cut -f1) (commit $commit); serve web/ and open index.html"
