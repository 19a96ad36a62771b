#!/usr/bin/env bash
# Installs a Vulkan device that runs on the CPU (Mesa's llvmpipe, Vulkan 1.4) where the machine has
# none, so the wgpu backend's tests run without a GPU (docs/architecture.md, "Backends").
#
# Debian 12's own Mesa (22.3) is too old for wgpu; its bookworm-backports suite carries Mesa 25,
# from the Debian mirror the machine already uses. Other systems: install Mesa >= 24 with its
# Vulkan drivers (`mesa-vulkan-drivers` or `vulkan-swrast`) and libvulkan.
set -euo pipefail

has_device() {
  command -v vulkaninfo >/dev/null 2>&1 && vulkaninfo --summary 2>/dev/null | grep -q 'deviceName'
}
if has_device; then
  vulkaninfo --summary 2>/dev/null | grep -E 'deviceName|driverInfo|apiVersion' | head -3
  exit 0
fi

sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
if [ "$codename" = "bookworm" ]; then
  # The first Debian archive an active source line names (deb822 `URIs:` or one-line `deb`).
  mirror=$(cat /etc/apt/sources.list.d/*.sources /etc/apt/sources.list 2>/dev/null \
    | grep -E '^(URIs:|deb) ' | grep -o -E 'https?://[^ ]+/debian/?( |$)' \
    | grep -v security | head -1 | tr -d ' ' || true)
  mirror=${mirror:-http://deb.debian.org/debian}
  list=/etc/apt/sources.list.d/opt-pose-backports.list
  if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
    echo "deb ${mirror%/} bookworm-backports main" | $sudo tee "$list" >/dev/null
  fi
  $sudo apt-get update -qq
  $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports \
    mesa-vulkan-drivers libvulkan1 vulkan-tools >/dev/null
else
  $sudo apt-get update -qq
  $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
    mesa-vulkan-drivers libvulkan1 vulkan-tools >/dev/null
fi
if ! has_device; then
  echo "no Vulkan device after installing Mesa: vulkaninfo --summary says" >&2
  vulkaninfo --summary >&2 || true
  exit 1
fi
vulkaninfo --summary 2>/dev/null | grep -E 'deviceName|driverInfo|apiVersion' | head -3
