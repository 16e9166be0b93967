#!/usr/bin/env bash
# One idempotent setup for a bare Debian 12 or 13 machine (run as root), or a machine already set up.
#
#   1. system packages: Python with venv, and a Vulkan driver SAPIEN accepts
#        - a machine with an NVIDIA GPU keeps its own driver's Vulkan ICD (install the NVIDIA driver first);
#        - Debian 13: the stock Mesa lavapipe (mesa-vulkan-drivers 25.x);
#        - Debian 12: the stock Mesa (22.3) lacks descriptorBindingPartiallyBound, so lavapipe 25.x is taken
#          from Debian's own bookworm-backports suite, unpacked into .venv/vulkan and selected at run time
#          by envs/rendering.py. System libraries are not touched.
#   2. .venv with torch (the CPU build when there is no NVIDIA GPU, never a multi-GB CUDA download)
#   3. the project (editable) with its hardware and mimicgen extras, then the BRDF table cache (see
#      envs/rendering.py)
#
# Environment knobs (all optional): E3FLOW_PYTHON (interpreter), E3FLOW_EXTRAS (default "hardware,mimicgen").
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
TORCH_VERSION="2.13.0"
EXTRAS="${E3FLOW_EXTRAS:-hardware,mimicgen}"
log() { printf '[setup] %s\n' "$*"; }

. /etc/os-release
DEBIAN_MAJOR="${VERSION_ID%%.*}"
has_gpu() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; }

APT_UPDATED=0
apt_install() {  # installs only the packages that are missing
  local missing=()
  for p in "$@"; do dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p"); done
  [ ${#missing[@]} -eq 0 ] && return 0
  if [ "$(id -u)" -ne 0 ]; then
    echo "[setup] missing system packages: ${missing[*]} - run this script as root, or install them" >&2; exit 1
  fi
  [ "$APT_UPDATED" = 1 ] || { log "apt-get update"; apt-get update -qq; APT_UPDATED=1; }
  log "apt-get install ${missing[*]}"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

# ---- 1. Python -------------------------------------------------------------------------------------------
pick_python() {
  for py in "${E3FLOW_PYTHON:-}" python3.11 python3.12 python3; do
    [ -n "$py" ] && command -v "$py" >/dev/null 2>&1 || continue
    "$py" -c 'import sys; sys.exit(0 if (3, 11) <= sys.version_info[:2] < (3, 13) else 1)' 2>/dev/null || continue
    "$py" -c 'import venv, ensurepip' 2>/dev/null || continue
    echo "$py"; return 0
  done
  return 1
}
PY="$(pick_python || true)"
if [ -z "$PY" ]; then
  # Debian 12 ships 3.11; Debian 13 ships 3.13, newer than SAPIEN 3.0.3's wheels (cp38-cp312).
  apt_install python3 python3-venv ca-certificates
  PY="$(pick_python || true)"
  [ -n "$PY" ] || { echo "[setup] need Python 3.11 or 3.12 with venv (set E3FLOW_PYTHON)" >&2; exit 1; }
fi
apt_install libusb-1.0-0  # pyrealsense2 (the real rig's cameras, extra [hardware]) links against it
apt_install libegl1 libgl1-mesa-dri  # MuJoCo (extra [mimicgen]) renders offscreen through EGL on Mesa's llvmpipe

# ---- 2. Vulkan driver ------------------------------------------------------------------------------------
# The stock mesa-vulkan-drivers also brings every library the backported lavapipe links against.
if has_gpu; then
  log "NVIDIA GPU found: using its Vulkan driver (nvidia ICD); no lavapipe installed"
else
  apt_install mesa-vulkan-drivers libvulkan1
  if [ "$DEBIAN_MAJOR" = 12 ] && [ ! -f "$VENV/vulkan/lvp_icd.json" ]; then
    log "Debian 12: fetching lavapipe from bookworm-backports into .venv/vulkan"
    work="$(mktemp -d)"; trap 'rm -rf "$work"' EXIT
    # Same mirror as the machine's own sources, suite bookworm-backports; private apt state, no system change.
    uri="$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)"
    [ -n "$uri" ] || uri="$(awk '$1=="deb"{print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)"
    [ -n "$uri" ] || { echo "[setup] cannot find the Debian mirror in /etc/apt/sources*" >&2; exit 1; }
    echo "deb $uri bookworm-backports main" > "$work/sources.list"
    mkdir -p "$work/lists/partial" "$work/cache/archives/partial" "$work/debs" "$work/root"
    opts=(-o "Dir::Etc::SourceList=$work/sources.list" -o "Dir::Etc::SourceParts=-"
          -o "Dir::State::Lists=$work/lists" -o "Dir::Cache=$work/cache" -o "APT::Sandbox::User=root")
    apt-get "${opts[@]}" update -qq
    (cd "$work/debs" && apt-get "${opts[@]}" download -qq \
      mesa-vulkan-drivers/bookworm-backports libdrm2/bookworm-backports)
    for deb in "$work"/debs/*.deb; do dpkg-deb -x "$deb" "$work/root"; done
    lib="$work/root/usr/lib/$(uname -m)-linux-gnu"
    mkdir -p "$VENV/vulkan.tmp"
    cp "$lib/libvulkan_lvp.so" "$lib/libdrm.so.2" "$VENV/vulkan.tmp/"
    api="$(sed -n 's/.*"api_version": *"\([^"]*\)".*/\1/p' "$work/root/usr/share/vulkan/icd.d/lvp_icd.json")"
    # A library_path with a slash is relative to the manifest: the venv can move.
    printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "./libvulkan_lvp.so", "api_version": "%s"}}\n' \
      "$api" > "$VENV/vulkan.tmp/lvp_icd.json"
    rm -rf "$VENV/vulkan"; mv "$VENV/vulkan.tmp" "$VENV/vulkan"   # appears whole or not at all
  fi
fi

# ---- 3. virtual environment, torch, project --------------------------------------------------------------
[ -x "$VENV/bin/python" ] || { log "creating .venv with $PY"; mkdir -p "$VENV"; "$PY" -m venv "$VENV"; }
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check -q)

if ! "$VENV/bin/python" -c 'import torch' 2>/dev/null; then
  if has_gpu; then
    log "installing torch $TORCH_VERSION (CUDA build, GPU machine)"
    "${PIP[@]}" install "torch==$TORCH_VERSION"
  else
    # The CPU wheel alone from the machine's local wheel store if it has one (its dependencies come from the
    # ordinary index below), else PyTorch's CPU index. Never both: the store may hold torch without its
    # dependencies, and a retry against an index this machine cannot reach waits minutes per package.
    log "installing torch $TORCH_VERSION (CPU build)"
    if "${PIP[@]}" install --no-index --no-deps "torch==$TORCH_VERSION" 2>/dev/null; then
      "${PIP[@]}" install "torch==$TORCH_VERSION"
    else
      "${PIP[@]}" install "torch==$TORCH_VERSION" --index-url https://download.pytorch.org/whl/cpu
    fi
  fi
fi

stamp="$VENV/.e3flow-install-stamp"
want="$(cat "$ROOT/pyproject.toml" <(echo "$EXTRAS") | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  log "installing the project with extras [$EXTRAS]"
  "${PIP[@]}" install -e "$ROOT[$EXTRAS]"
  echo "$want" > "$stamp"
fi

"$VENV/bin/python" -c 'from envs.rendering import brdf_lut; brdf_lut()'
log "ready: $("$VENV/bin/python" -c 'import torch, sapien; print("torch", torch.__version__, "| sapien", sapien.__version__)' 2>/dev/null)"
