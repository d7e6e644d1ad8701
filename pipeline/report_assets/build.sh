#!/usr/bin/env bash
# Rebuilds three_bundle.min.js from the npm registry with the pinned versions in package-lock.json.
# Build-time only (the report needs no Node at run time): installs into a temp folder so no node_modules/
# lands in the source tree, bundles viewer_entry.js with esbuild, and refreshes THREE_LICENSE.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
cp "$HERE/package.json" "$HERE/viewer_entry.js" "$WORK/"
[ -f "$HERE/package-lock.json" ] && cp "$HERE/package-lock.json" "$WORK/"
cd "$WORK"
if [ -f package-lock.json ]; then npm ci --no-audit --no-fund; else npm install --no-audit --no-fund; fi
npm run build
cp three_bundle.min.js "$HERE/three_bundle.min.js"
cp node_modules/three/LICENSE "$HERE/THREE_LICENSE"
cp package-lock.json "$HERE/package-lock.json"
echo "built $HERE/three_bundle.min.js ($(wc -c < three_bundle.min.js) bytes), three $(node -p "require('./node_modules/three/package.json').version")"
