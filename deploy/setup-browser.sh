#!/usr/bin/env bash
# Installs what the viewer's browser tests use (idempotent):
#   - Debian's Chromium (headless, driven by Playwright);
#   - the IIIF clients OpenSeadragon and Mirador from the npm registry, unpacked into
#     tests/viewer/clients/<name>/ (their prebuilt browser bundles: openseadragon.min.js and Mirador's
#     self-contained UMD build mirador.min.js, which the tests load from a local static server).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
CLIENTS="$ROOT/tests/viewer/clients"
PACKAGES=(openseadragon@6.1.1 mirador@4.0.0)
if [ "$(id -u)" != "0" ]; then SUDO=sudo; else SUDO=""; fi
export DEBIAN_FRONTEND=noninteractive
apt_updated=""
need() {  # need COMMAND DEBIAN_PACKAGE
  command -v "$1" >/dev/null 2>&1 && return 0
  if [ -z "$apt_updated" ]; then $SUDO apt-get update -qq >/dev/null; apt_updated=1; fi
  $SUDO apt-get install -y -qq "$2" >/dev/null
}
need chromium chromium
command -v chromium

stamp="$CLIENTS/.installed-$(echo "${PACKAGES[*]}" | tr ' @' '_-')"
if [ ! -f "$stamp" ]; then
  need npm npm
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  (cd "$tmp" && npm pack --silent --no-audit --no-fund "${PACKAGES[@]}" >/dev/null)
  rm -rf "$CLIENTS" && mkdir -p "$CLIENTS"
  for spec in "${PACKAGES[@]}"; do
    name="${spec%@*}" version="${spec##*@}"
    mkdir -p "$CLIENTS/$name"
    tar xzf "$tmp/$name-$version.tgz" -C "$CLIENTS/$name" --strip-components=1 --exclude='*.map' --exclude='package/src'
  done
  touch "$stamp"
fi
ls "$CLIENTS/openseadragon/build/openseadragon/openseadragon.min.js" "$CLIENTS/mirador/dist/mirador.min.js" >/dev/null
echo "IIIF clients in $CLIENTS: ${PACKAGES[*]}"
