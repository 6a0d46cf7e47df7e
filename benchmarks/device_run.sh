#!/usr/bin/env bash
# On the GPU machine, from the repo root: installs the carried site folder once per machine
# (benchmarks/install_device_site.sh, if /tmp/site is not there yet), lays the package out as
# pyproject's package-dir mapping installs it (benchmarks/device_setup.sh), then runs its
# arguments with the caches in /tmp (JAX compilation cache, Warp kernels) so that later calls
# on the same warm machine skip the compiles. The arguments run in /tmp/rt1pkg (the laid-out
# package), not the repo root, whose robotics_transformer/ lacks the mapped subpackages and
# would shadow it under `python -m`; relative config paths resolve the same there, and
# a benchmarks/ script is named by its absolute path, expanded by the calling shell (the
# arguments are exec'd, not re-read by a shell, so a quoted '$RT1_REPO' stays literal);
# $RT1_REPO names the repo root for the command's own use:
#   bash benchmarks/device_run.sh python -m robotics_transformer.train \
#       --config=robotics_transformer/configs/training.py:small --workdir=/tmp/w
#   bash benchmarks/device_run.sh python "$PWD"/benchmarks/sim_throughput.py ...
set -euo pipefail
if [ ! -f /tmp/site/.installed ]; then
  bash benchmarks/install_device_site.sh
fi
source benchmarks/device_setup.sh
export PYTHONPATH="${PYTHONPATH}:/tmp/site" PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache WARP_CACHE_PATH=/tmp/warpcache
mkdir -p "$JAX_COMPILATION_CACHE_DIR" "$WARP_CACHE_PATH"
export RT1_REPO=$PWD
cd /tmp/rt1pkg
exec "$@"
