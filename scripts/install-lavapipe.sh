#!/usr/bin/env bash
# Installs Mesa's software Vulkan driver (lavapipe) on Debian/Ubuntu if no Vulkan ICD is
# present, so tgraph runs on any machine, GPU or not; Mesa's EGL and GL drivers (llvmpipe) for
# wgpu's GL backend; and the shader validators the tests run
# on every kernel's SPIR-V and GLSL (spirv-val, glslangValidator) if they are missing.
set -euo pipefail
packages=()
if ! { ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 && ldconfig -p | grep -q libvulkan.so.1; }; then
  packages+=(mesa-vulkan-drivers libvulkan1)
fi
# Mesa's GL through EGL (llvmpipe), for the tests on wgpu's GL backend (WGPU_BACKEND=gl).
ldconfig -p | grep -q libEGL_mesa.so.0 || packages+=(libegl1 libegl-mesa0 libgl1-mesa-dri)
command -v spirv-val >/dev/null 2>&1 || packages+=(spirv-tools)
command -v glslangValidator >/dev/null 2>&1 || packages+=(glslang-tools)
if [ "${#packages[@]}" -eq 0 ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq "${packages[@]}" >/dev/null
