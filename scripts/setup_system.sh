#!/usr/bin/env bash
# Idempotent system setup for goinav on Debian 12 (run as root, or with sudo available).
# SAPIEN needs a Vulkan device. Debian 12's Mesa 22.3 lavapipe lacks descriptorBindingPartiallyBound,
# so on a machine without a GPU we install Mesa 25 from bookworm-backports (docs/facts.md, section "Rendering with SAPIEN 3.0.3 without a GPU").
set -euo pipefail
SUDO=""
if [[ $(id -u) -ne 0 ]]; then SUDO="sudo"; fi

need=()
for pkg in vulkan-tools libvulkan1 python3-venv; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if ((${#need[@]})); then
  echo "setup: installing ${need[*]}"
  $SUDO apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"
fi

vulkan_ok() {
  # A device counts only if it is a GPU or a Mesa new enough for SAPIEN (>= 25).
  local out
  out=$(vulkaninfo --summary 2>/dev/null) || return 1
  grep -q "PHYSICAL_DEVICE_TYPE_\(DISCRETE\|INTEGRATED\|VIRTUAL\)_GPU" <<<"$out" && return 0
  grep -qE "driverInfo *= *Mesa (2[5-9]|[3-9][0-9])" <<<"$out" && return 0
  return 1
}

if vulkan_ok; then
  exit 0
fi

echo "setup: no usable Vulkan device; installing Mesa from bookworm-backports (lavapipe)"
if [[ ! -f /etc/apt/sources.list.d/backports.sources ]]; then
  uri=$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
  [[ -n $uri ]] || uri="http://deb.debian.org/debian"
  printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' "$uri" \
    | $SUDO tee /etc/apt/sources.list.d/backports.sources >/dev/null
fi
$SUDO apt-get update -qq
$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends -t bookworm-backports mesa-vulkan-drivers
if ! vulkan_ok; then
  echo "setup: Vulkan still unusable after installing Mesa from backports" >&2
  exit 1
fi
