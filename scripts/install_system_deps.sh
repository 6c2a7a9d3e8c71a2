#!/usr/bin/env bash
# System packages the suite needs on Debian/Ubuntu. Runs apt-get as root or through sudo;
# prints what is missing and carries on otherwise (the Python install may still work).
# STUDIO_ARAVIS=1 also installs Aravis and the GObject-introspection headers PyGObject builds on.
# chromium: the headless browser the report's test opens the page in (through Playwright, whose
# own browser downloads are not used).
set -eu
pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libgles2 libglib2.0-0 libusb-1.0-0 git chromium)
if [ "${STUDIO_ARAVIS:-0}" = "1" ]; then
  pkgs+=(aravis-tools gir1.2-aravis-0.8 libaravis-0.8-0 libgirepository1.0-dev libcairo2-dev pkg-config iproute2 util-linux)
fi
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && { echo "system packages: all present"; exit 0; }
if ! command -v apt-get >/dev/null; then
  echo "not a Debian/Ubuntu system: install the equivalents of: ${missing[*]}" >&2; exit 0
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
  if command -v sudo >/dev/null && sudo -n true 2>/dev/null; then SUDO="sudo -n"; else
    echo "missing system packages (run as root or with sudo): apt-get install ${missing[*]}" >&2; exit 0
  fi
fi
echo "installing system packages: ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
