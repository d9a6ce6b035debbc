#!/usr/bin/env bash
# The test suite, as the README states it: set-up (weights) if needed, then every test on every
# backend (flex, ndarray, wgpu), with each test's own output shown: the wgpu adapter it ran on,
# and what it skipped and why. wgpu tests skip with a note where no adapter exists, and the f16
# tests where the adapter has no f16 shaders (Mesa's OpenGL llvmpipe, which wgpu falls back to
# without a Vulkan driver); USV_REQUIRE_WGPU=1 (CI, with Mesa's Vulkan lavapipe) makes a skip a
# failure. Arguments go to cargo test (a filter, or `-- --exact NAME`).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bash tools/fetch_yolov5s.sh
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
lvp=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$lvp" ] && ! ls /usr/share/vulkan/icd.d/ 2>/dev/null | grep -qv lvp; then
  export VK_DRIVER_FILES="$lvp"
fi
harness=(--show-output)
for arg in "$@"; do
  [ "$arg" = -- ] && { exec cargo test --release --features ndarray,wgpu "$@" "${harness[@]}"; }
done
exec cargo test --release --features ndarray,wgpu "$@" -- "${harness[@]}"
