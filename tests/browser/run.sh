#!/usr/bin/env bash
# The web page in a real browser: headless Chromium (Debian's chromium and chromium-driver) driven
# by selenium against a live `hemirad serve`. Installs what it needs when it is missing (apt as
# root, a virtualenv for the Python packages) and fails, never skips, when it cannot.
#
#   tests/browser/run.sh                              # release build, screenshots into docs/
#   HEMIRAD=target/debug/hemirad tests/browser/run.sh # another binary (skips the build)
#   SHOTS=/tmp/shots tests/browser/run.sh             # screenshots elsewhere
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/../.." && pwd)
VENV=${VENV:-/tmp/hemirad-browser-venv}

missing=()
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v chromedriver >/dev/null 2>&1 || missing+=(chromium-driver)
if [ ${#missing[@]} -gt 0 ]; then
    echo "browser test: installing ${missing[*]} with apt"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
"$VENV/bin/pip" install --quiet --disable-pip-version-check -r "$ROOT/tests/browser/requirements.txt"

# The vendored three.js files are the pinned npm package's, byte for byte.
"$ROOT/web/vendor/sync.sh" --check

if [ -z "${HEMIRAD:-}" ]; then
    (cd "$ROOT" && cargo build --release --quiet --bin hemirad)
    HEMIRAD="$ROOT/target/release/hemirad"
fi
export HEMIRAD
exec "$VENV/bin/python" "$ROOT/tests/browser/test_page.py" "$@"
