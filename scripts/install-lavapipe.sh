#!/usr/bin/env bash
# Installs what tgraph needs to run without a GPU, on Debian or Ubuntu:
#  - Mesa's software Vulkan driver (lavapipe) and the Vulkan loader, if no lavapipe is there;
#  - Mesa's EGL and GL drivers (llvmpipe), for the tests on wgpu's GL backend;
#  - the shader validators the tests run on every kernel (spirv-val, glslangValidator);
#  - where the system's lavapipe is older than Mesa 24 (Debian 12 has 22.3), also Mesa 25's
#    lavapipe from Debian's bookworm-backports, beside the system's, never instead of it:
#    unpacked into a private folder and registered in this user's Vulkan driver folder, so
#    every Vulkan program of this user (the CLI, the tests, the Python package) sees it with
#    no environment variable, and tgraph's adapter ranking takes the newer Mesa. It runs
#    tgraph about twice as fast as 22.3 (docs/performance.md). Debian 13 and recent Ubuntu
#    ship Mesa >= 24 already: nothing more is installed there.
#
#   scripts/install-lavapipe.sh                 # the above; a rerun is a quick no-op
#   TGRAPH_MESA25=0 scripts/install-lavapipe.sh # the system packages only
#   scripts/install-lavapipe.sh --print-icd     # then print the Mesa >= 24 driver manifest
#
# The private copy lives in ${XDG_DATA_HOME:-~/.local/share}/tgraph/mesa25 (TGRAPH_MESA25_PREFIX
# moves it) with its manifest in ${XDG_DATA_HOME:-~/.local/share}/vulkan/icd.d. To undo it, the
# script prints the command at its end: remove those two, and the apt source file it added.
# To run one program on the system's Mesa alone:
#   VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json tgraph adapters
set -euo pipefail
print_icd=0
[ "${1:-}" = "--print-icd" ] && print_icd=1
say() { echo "install-lavapipe.sh: $*" >&2; }

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
updated=0
apt_update() { [ "$updated" = 1 ] || { $SUDO apt-get update -qq; updated=1; }; }

# 1. The system packages.
packages=()
if ! { ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 && ldconfig -p | grep -q libvulkan.so.1; }; then
  packages+=(mesa-vulkan-drivers libvulkan1)
fi
ldconfig -p | grep -q libEGL_mesa.so.0 || packages+=(libegl1 libegl-mesa0 libgl1-mesa-dri)
command -v spirv-val >/dev/null 2>&1 || packages+=(spirv-tools)
command -v glslangValidator >/dev/null 2>&1 || packages+=(glslang-tools)
if [ "${#packages[@]}" -gt 0 ]; then
  apt_update
  $SUDO apt-get install -y -qq "${packages[@]}" >/dev/null
fi
[ "${TGRAPH_MESA25:-1}" = 0 ] && [ "$print_icd" = 0 ] && exit 0

# 2. Is the system's lavapipe Mesa >= 24 already?
arch="$(dpkg-architecture -qDEB_HOST_MULTIARCH 2>/dev/null || echo x86_64-linux-gnu)"
data_home="${XDG_DATA_HOME:-$HOME/.local/share}"
prefix="${TGRAPH_MESA25_PREFIX:-$data_home/tgraph/mesa25}"
icd_dir="$data_home/vulkan/icd.d"
manifest="$icd_dir/tgraph_mesa25_lvp_icd.$(uname -m).json"
sources=/etc/apt/sources.list.d/tgraph-bookworm-backports.sources
version_of() { sed -E 's/^[0-9]+://; s/[^0-9.].*$//'; }
system_mesa="$(dpkg-query -W -f '${Version}' mesa-vulkan-drivers 2>/dev/null | version_of || true)"
major="${system_mesa%%.*}"
if [ -n "$major" ] && [ "$major" -ge 24 ]; then
  if [ -e "$manifest" ]; then
    # Left from before an upgrade of the system's Mesa: it would add an older lavapipe.
    rm -f "$manifest"
    say "the system's Mesa $system_mesa is new enough: removed $manifest (rm -rf $prefix too)"
  fi
  [ "$print_icd" = 1 ] && ls /usr/share/vulkan/icd.d/lvp_icd*.json | head -n1
  exit 0
fi
. /etc/os-release
if [ "${VERSION_CODENAME:-}" != "bookworm" ]; then
  say "the system's lavapipe is Mesa ${system_mesa:-?} (older than 24) and this is not Debian 12:"
  say "tgraph runs on it; for a faster one (and Dawn, which needs Mesa >= 24), install a newer Mesa"
  [ "$print_icd" = 1 ] && exit 1
  exit 0
fi
mkdir -p "$(dirname "$prefix")"
prefix="$(cd "$(dirname "$prefix")" && pwd)/$(basename "$prefix")"
lib="$prefix/lib"
undo="rm -rf '$prefix' '$manifest'"
[ -e "$sources" ] && undo="$undo; ${SUDO:+$SUDO }rm -f $sources && ${SUDO:+$SUDO }apt-get update"

# 3. Already installed and registered?
want_manifest() {
  sed -E "s|\"library_path\": *\"[^\"]*\"|\"library_path\": \"$lib/libvulkan_lvp.so\"|" "$prefix/lvp_icd.package.json"
}
if [ -f "$prefix/mesa-version" ] && [ -f "$lib/libvulkan_lvp.so" ] && [ -f "$prefix/lvp_icd.package.json" ] \
   && [ -f "$manifest" ] && [ "$(want_manifest)" = "$(cat "$manifest")" ]; then
  [ "$print_icd" = 1 ] && echo "$prefix/lvp_icd.json"
  exit 0
fi

# 4. Download (not install) Mesa 25's mesa-vulkan-drivers and libdrm2 from bookworm-backports;
#    backports are never installed unless asked for by name.
if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
  $SUDO tee "$sources" >/dev/null <<'EOF'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
  updated=0
  undo="$undo; ${SUDO:+$SUDO }rm -f $sources && ${SUDO:+$SUDO }apt-get update"
fi
apt_update
command -v patchelf >/dev/null 2>&1 || $SUDO apt-get install -y -qq patchelf >/dev/null
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
chmod 755 "$work"  # apt-get download drops to the _apt user
dl=(apt-get download -qq -t bookworm-backports)
[ "$(id -u)" -eq 0 ] && dl+=(-o APT::Sandbox::User=root)
(cd "$work" && "${dl[@]}" mesa-vulkan-drivers libdrm2)
mesa_deb="$(ls "$work"/mesa-vulkan-drivers_*.deb)"
# The LLVM it was built against (libllvm15 for 25.0.7-2~bpo12+1, the one the system's Mesa
# 22.3 uses too), fetched into the private folder only if the system lacks it.
llvm_pkg="$(dpkg-deb -f "$mesa_deb" Depends | tr ',' '\n' | grep -oE 'libllvm[0-9]+' | head -n1 || true)"
if [ -n "$llvm_pkg" ] && ! ldconfig -p | grep -q "libLLVM-${llvm_pkg#libllvm}\.so"; then
  (cd "$work" && "${dl[@]}" "$llvm_pkg")
fi

# Staged beside the prefix and moved into place, so an interrupted run leaves nothing that
# looks installed.
stage="$prefix.new.$$"
rm -rf "$stage"
mkdir -p "$stage/lib" "$stage/doc"
for deb in "$work"/*.deb; do
  pkg="$(dpkg-deb -f "$deb" Package)"
  dpkg-deb -x "$deb" "$work/x-$pkg"
  cp -a "$work/x-$pkg/usr/share/doc/$pkg" "$stage/doc/" 2>/dev/null || true
done
x="$work/x-mesa-vulkan-drivers"
cp -a "$x/usr/lib/$arch/libvulkan_lvp.so" "$stage/lib/"
cp -a "$work/x-libdrm2/usr/lib/$arch/"libdrm.so.2* "$stage/lib/"
if [ -n "$llvm_pkg" ] && [ -d "$work/x-$llvm_pkg" ]; then
  cp -a "$work/x-$llvm_pkg/usr/lib/$arch/"libLLVM* "$stage/lib/"
fi
cp "$x/usr/share/vulkan/icd.d/lvp_icd.json" "$stage/lvp_icd.package.json"
# Its own libdrm (and LLVM, if fetched) found without LD_LIBRARY_PATH.
# shellcheck disable=SC2016 # a literal $ORIGIN, for the dynamic loader
patchelf --set-rpath '$ORIGIN' "$stage/lib/libvulkan_lvp.so"
if ldd "$stage/lib/libvulkan_lvp.so" | grep -q 'not found'; then
  say "libvulkan_lvp.so misses libraries:"
  ldd "$stage/lib/libvulkan_lvp.so" | grep 'not found' >&2
  rm -rf "$stage"
  exit 1
fi
dpkg-deb -f "$mesa_deb" Version | version_of > "$stage/mesa-version"
rm -rf "$prefix"
mv "$stage" "$prefix"

# 5. Register it for this user; $prefix/lvp_icd.json is the same manifest, for
#    VK_ICD_FILENAMES (Mesa 25 alone).
want_manifest > "$prefix/lvp_icd.json"
mkdir -p "$icd_dir"
cp "$prefix/lvp_icd.json" "$manifest.tmp" && mv "$manifest.tmp" "$manifest"
say "Mesa $(cat "$prefix/mesa-version") lavapipe in $prefix, registered as $manifest (beside the system's Mesa $system_mesa)"
say "undo: $undo"
[ "$print_icd" = 1 ] && echo "$prefix/lvp_icd.json"
exit 0
