#!/usr/bin/env bash
# The rasteriser's kernels on Mesa lavapipe (Vulkan on the CPU): installs the driver if it is
# missing and runs the engine's GPU tests with SCOUT_REQUIRE_GPU=1, so that a missing adapter fails
# instead of skipping. `.ci/run` does the same install; this script is for running just these.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! dpkg -s mesa-vulkan-drivers libvulkan1 >/dev/null 2>&1; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1
fi
export SCOUT_REQUIRE_GPU=1
cargo test -p scout-slam --locked --lib gpu "$@"
