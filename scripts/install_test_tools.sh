#!/usr/bin/env bash
# The test suite's non-Python tools, installed locally into the repository (both folders are git-ignored):
#   .validator/   the Khronos glTF Validator (npm), run by tests/gltf_validator.py
#   .playwright/  playwright-core (npm), which drives Debian's Chromium in tests/report/test_viewer.py
# Debian's chromium is installed with apt-get when it is missing and this runs as root; otherwise the viewer
# test skips and says so.
set -euo pipefail
cd "$(dirname "$0")/.."
npm install -s --prefix .validator gltf-validator@2.0.0-dev.3.10
npm install -s --prefix .playwright playwright-core@1.66.0
if [ ! -x /usr/bin/chromium ] && [ "$(id -u)" = 0 ]; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
    || echo "chromium could not be installed: tests/report/test_viewer.py will be skipped"
fi
