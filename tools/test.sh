#!/usr/bin/env bash
# The test suite, as the README states it: set-up (weights) if needed, then every test on every
# backend (flex, ndarray, wgpu). wgpu tests skip with a note where no Vulkan adapter exists,
# unless USV_REQUIRE_WGPU=1 (CI sets it, with Mesa lavapipe installed).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash tools/fetch_yolov5s.sh
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
lvp=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$lvp" ] && ! ls /usr/share/vulkan/icd.d/ 2>/dev/null | grep -qv lvp; then
  export VK_DRIVER_FILES="$lvp"
fi
exec cargo test --release --features ndarray,wgpu "$@"
