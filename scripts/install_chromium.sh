#!/usr/bin/env bash
# Install Debian's chromium for the report's browser test (test/browser.py), if missing.
# Used by `make test` (and so by CI on a fresh machine); needs root or password-less sudo.
set -euo pipefail
for name in chromium chromium-browser google-chrome; do
  if command -v "$name" >/dev/null 2>&1; then exit 0; fi
done
if [ "$(id -u)" -eq 0 ]; then
  SUDO=
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
  SUDO=sudo
else
  echo "install_chromium: chromium is missing and this user cannot apt-get install it;" \
       "install it (apt-get install chromium) and re-run" >&2
  exit 1
fi
echo "install_chromium: installing Debian's chromium (once) for the report's browser test"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends chromium >/dev/null
command -v chromium >/dev/null
