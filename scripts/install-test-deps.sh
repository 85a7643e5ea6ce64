#!/usr/bin/env bash
# System packages the test suite needs beyond the Python venv: Debian's headless Chromium and its
# WebDriver for tests/test_ui_browser.py. Never downloads a browser of its own.
# Idempotent; a no-op when they are there. Needs root (CI runs as root); otherwise it says what to run.
set -euo pipefail

missing=()
[[ -x /usr/bin/chromium ]] || missing+=(chromium)
[[ -x /usr/bin/chromedriver ]] || missing+=(chromium-driver)
if [[ ${#missing[@]} -eq 0 ]]; then
  exit 0
fi
if [[ $(id -u) -ne 0 ]]; then
  echo "install-test-deps: not root; run: sudo apt-get install -y ${missing[*]} (the browser test skips meanwhile)" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -q
apt-get install -y -q "${missing[@]}"
