#!/usr/bin/env bash
# Re-vendor Leaflet (BSD-2-Clause) from the npm registry into bsdpipe/view/vendor/leaflet/:
# the minified JS and CSS and the licence, checked against the recorded sha256 sums. Run at
# development time only; the installed package ships the files, and a viewer page loads
# nothing from the network.
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=${1:-1.9.4}
dest=bsdpipe/view/vendor/leaflet
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
(cd "$work" && npm pack --loglevel=error "leaflet@$VERSION" >/dev/null && tar xzf "leaflet-$VERSION.tgz")
cp "$work/package/dist/leaflet.js" "$work/package/dist/leaflet.css" "$work/package/LICENSE" "$dest/"
(cd "$dest" && sha256sum -c SHA256SUMS) || {
  echo "vendor_leaflet: sums differ from $dest/SHA256SUMS (new version?): review, then run" >&2
  echo "  (cd $dest && sha256sum leaflet.js leaflet.css LICENSE > SHA256SUMS)" >&2
  exit 1
}
echo "leaflet $VERSION vendored into $dest"
