#!/usr/bin/env bash
# Installs a Mesa 25 lavapipe (Vulkan on the CPU) into a private folder, without touching the
# system's Mesa, and writes DIR/env.sh, which points the Vulkan loader at it:
#
#   scripts/install-mesa25.sh [DIR]       # default: $HOME/.cache/tgraph/mesa25
#   . DIR/env.sh                          # VK_ICD_FILENAMES and LD_LIBRARY_PATH for this shell
#
# Why: Dawn (the WebGPU implementation in Chrome and the npm `webgpu` package) refuses the
# lavapipe of Debian 12's Mesa 22.3 ("shaderUniform*ArrayDynamicIndexing required") and takes
# Mesa 25's, with subgroups and f16.
#
# Where the system's lavapipe is already Mesa ≥ 24 (Debian 13, recent Ubuntu), env.sh points
# at the system's ICD and nothing is downloaded. On Debian 12 the packages come from Debian's
# bookworm-backports suite: the suite is added to apt's sources (one file,
# /etc/apt/sources.list.d/tgraph-bookworm-backports.sources; backports are never installed
# unless asked for by name), the three packages are downloaded, not installed, and unpacked
# into DIR. To undo: `rm -rf DIR /etc/apt/sources.list.d/tgraph-bookworm-backports.sources`.
set -euo pipefail
dir="${1:-${HOME}/.cache/tgraph/mesa25}"
mkdir -p "$dir"
dir="$(cd "$dir" && pwd)"

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive

# The system's lavapipe, if it is new enough.
system_mesa_version() {
  dpkg-query -W -f '${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^[0-9]+://; s/[^0-9.].*$//'
}
major="$(system_mesa_version | cut -d. -f1)"
if [ -n "$major" ] && [ "$major" -ge 24 ] && ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  icd="$(ls /usr/share/vulkan/icd.d/lvp_icd*.json | head -n1)"
  printf 'export VK_ICD_FILENAMES=%q\n' "$icd" > "$dir/env.sh"
  echo "system Mesa $(system_mesa_version) has a new enough lavapipe: $dir/env.sh points at $icd"
  exit 0
fi

if [ -f "$dir/mesa-version" ] && [ -f "$dir/env.sh" ]; then
  echo "Mesa $(cat "$dir/mesa-version") already in $dir"
  exit 0
fi

. /etc/os-release
if [ "${VERSION_CODENAME:-}" != "bookworm" ]; then
  echo "install-mesa25.sh: the system's Mesa is older than 24 and this is not Debian 12 (bookworm);" >&2
  echo "install a Mesa >= 24 lavapipe from your distribution and point VK_ICD_FILENAMES at its lvp_icd json" >&2
  exit 1
fi

sources=/etc/apt/sources.list.d/tgraph-bookworm-backports.sources
if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
  $SUDO tee "$sources" >/dev/null <<'EOF'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
fi
$SUDO apt-get update -qq

debs="$(mktemp -d)"
chmod 755 "$debs"  # apt-get download drops to the _apt user
trap 'rm -rf "$debs"' EXIT
(cd "$debs" && apt-get download -qq -t bookworm-backports mesa-vulkan-drivers libllvm19 libdrm2)
for deb in "$debs"/*.deb; do
  dpkg-deb -x "$deb" "$dir"
done

arch="$(dpkg-architecture -qDEB_HOST_MULTIARCH 2>/dev/null || echo x86_64-linux-gnu)"
lib="$dir/usr/lib/$arch"
[ -f "$lib/libvulkan_lvp.so" ] || { echo "install-mesa25.sh: no libvulkan_lvp.so in $lib" >&2; exit 1; }
cat > "$dir/lvp_icd.json" <<EOF
{
    "ICD": {
        "api_version": "1.3.0",
        "library_path": "$lib/libvulkan_lvp.so"
    },
    "file_format_version": "1.0.0"
}
EOF
dpkg-deb -f "$(ls "$debs"/mesa-vulkan-drivers_*.deb)" Version | sed -E 's/^[0-9]+://; s/[^0-9.].*$//' > "$dir/mesa-version"
{
  printf 'export VK_ICD_FILENAMES=%q\n' "$dir/lvp_icd.json"
  printf 'export LD_LIBRARY_PATH=%q${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}\n' "$lib"
} > "$dir/env.sh"
echo "Mesa $(cat "$dir/mesa-version") lavapipe in $dir; use it with: . $dir/env.sh"
