#!/usr/bin/env bash
# Install the system libraries the simulators need on a Debian 12 (bookworm) CPU machine.
#
#   * OSMesa      -> MetaWorld (MuJoCo) image observations without a GPU (MUJOCO_GL=osmesa).
#   * Mesa 25 lavapipe (bookworm-backports) + libvulkan1 -> SAPIEN/ManiSkill needs a Vulkan device even
#     for state observations; bookworm's own Mesa 22.3 lacks VK_KHR_external_semaphore_fd.
#
# Idempotent: every step is skipped when what it provides is already present, and the Vulkan step is
# skipped entirely where a Vulkan ICD other than an old lavapipe already exists (e.g. a GPU driver).
# Set FRMD_SKIP_SYSTEM=1 to skip this script.
set -euo pipefail

log() { printf '[setup_system] %s\n' "$*"; }

if [[ "${FRMD_SKIP_SYSTEM:-0}" == "1" ]]; then log "FRMD_SKIP_SYSTEM=1: skipping"; exit 0; fi
if ! command -v apt-get >/dev/null 2>&1; then
  log "no apt-get here: install OSMesa and a Vulkan driver (Mesa >= 24 lavapipe or a GPU driver) yourself"; exit 0
fi

SUDO=""
if [[ "$(id -u)" != "0" ]]; then
  if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then SUDO="sudo"; else
    need=0
    dpkg -s libosmesa6 >/dev/null 2>&1 || need=1
    dpkg -s libvulkan1 >/dev/null 2>&1 || need=1
    if [[ $need == 1 ]]; then
      log "not root and no password-less sudo: cannot install system packages."
      log "Ask an administrator to run: sudo bash scripts/setup_system.sh"
      log "(MetaWorld state observations work without them; images and ManiSkill do not.)"
    fi
    exit 0
  fi
fi

updated=0
apt_update() { if [[ $updated == 0 ]]; then $SUDO apt-get update -qq; updated=1; fi; }

# --- OSMesa for MuJoCo rendering -------------------------------------------------------------------
if dpkg -s libosmesa6 >/dev/null 2>&1; then log "libosmesa6 present"; else
  log "installing libosmesa6"; apt_update; $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null
fi

# --- Vulkan for SAPIEN -------------------------------------------------------------------------------
codename="$(. /etc/os-release && echo "${VERSION_CODENAME:-}")"
lvp_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true; }
# A GPU vendor's own ICD (e.g. NVIDIA's) renders already; Mesa's ICD files all come from mesa-vulkan-drivers.
vendor_icd=$(ls /usr/share/vulkan/icd.d/ /etc/vulkan/icd.d/ 2>/dev/null | grep -i -E 'nvidia|amdvlk' || true)
case "$(lvp_version)" in 24.*|25.*|26.*|27.*) lvp_ok=1 ;; *) lvp_ok=0 ;; esac
if [[ $lvp_ok == 1 ]]; then
  log "mesa-vulkan-drivers $(lvp_version) present"
elif [[ -n "$vendor_icd" ]]; then
  log "a GPU vendor Vulkan driver is present ($vendor_icd): leaving Vulkan alone"
elif [[ "$codename" == "bookworm" ]]; then
  src=/etc/apt/sources.list.d/backports.sources
  if [[ ! -f $src ]]; then
    # the backports suite comes from the mirror this machine's own apt sources name, never a guessed host
    uri=$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
    [[ -n "$uri" ]] || uri=$(awk '$1 == "deb" && $0 !~ /security/ {for (i = 2; i <= NF; i++) if ($i ~ /:\/\//) {print $i; exit}}' \
                             /etc/apt/sources.list 2>/dev/null | head -n 1 || true)
    if [[ -z "$uri" ]]; then
      log "error: this machine's apt sources (/etc/apt/sources.list.d/debian.sources, /etc/apt/sources.list) name no"
      log "Debian mirror, so bookworm-backports cannot be added. Add a mirror to the apt sources, or install"
      log "mesa-vulkan-drivers >= 24 yourself, then run this script again."
      exit 1
    fi
    key=$(awk '/^Signed-By:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
    [[ -n "$key" ]] || key=/usr/share/keyrings/debian-archive-keyring.gpg
    log "adding bookworm-backports ($uri)"
    printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: %s\n' "$uri" "$key" | $SUDO tee $src >/dev/null
    updated=0
  fi
  apt_update
  log "installing Mesa lavapipe from bookworm-backports"
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers >/dev/null
else
  log "not Debian bookworm ($codename): install mesa-vulkan-drivers >= 24 from your distribution if ManiSkill cannot find a rendering device"
fi
if dpkg -s libvulkan1 >/dev/null 2>&1; then log "libvulkan1 present"; else
  apt_update; $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libvulkan1 >/dev/null
fi
log "done"
