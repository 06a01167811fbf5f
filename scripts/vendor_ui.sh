#!/usr/bin/env bash
# Refresh the web page's vendored Leaflet (service/ui/vendor/leaflet/) from the npm
# registry, checked against the registry's integrity hash. The files are committed, so the
# Docker image and CI need neither node nor the registry; run this only to change the
# version: bash scripts/vendor_ui.sh 1.9.4
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=${1:-1.9.4}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
(cd "$work" && npm pack "leaflet@$VERSION" --silent >/dev/null)
tarball="$work/leaflet-$VERSION.tgz"
expected=$(npm view "leaflet@$VERSION" dist.integrity)
actual="sha512-$(openssl dgst -sha512 -binary "$tarball" | base64 -w0)"
if [ "$expected" != "$actual" ]; then
    echo "leaflet $VERSION: integrity $actual, the registry says $expected" >&2
    exit 1
fi
tar -xzf "$tarball" -C "$work"
dest=service/ui/vendor/leaflet
rm -rf "$dest"
mkdir -p "$dest/images"
cp "$work/package/dist/leaflet.js" "$work/package/dist/leaflet.css" "$work/package/LICENSE" "$dest/"
cp "$work/package/dist/images/"*.png "$dest/images/"
echo "leaflet $VERSION from npm, $expected" > "$dest/VERSION"
echo "== vendored leaflet $VERSION into $dest"
