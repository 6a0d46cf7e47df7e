#!/usr/bin/env bash
# On the GPU machine (no internet, no TensorFlow): make `robotics_transformer` importable without
# pip by laying out the package as pyproject's package-dir mapping installs it, plus any small
# wheels carried in .devwheels/ (ml_collections, absl). Usage, from the repo root there:
#   source benchmarks/device_setup.sh && python benchmarks/model_forward.py ...
# RT1_LAYOUT=keep reuses an existing /tmp/rt1pkg (a process may be running from it).
set -e
if [ "${RT1_LAYOUT:-}" != keep ] || [ ! -d /tmp/rt1pkg/robotics_transformer ]; then
  rm -rf /tmp/rt1pkg && mkdir -p /tmp/rt1pkg
  cp -r robotics_transformer /tmp/rt1pkg/robotics_transformer
  for sub in tokenizers film_efficientnet sequence_agent; do
    cp -r "$sub" "/tmp/rt1pkg/robotics_transformer/$sub"
  done
  if compgen -G ".devwheels/*.whl" > /dev/null; then
    python3 -m pip install -q --no-index --no-deps --target /tmp/rt1pkg .devwheels/*.whl
  fi
fi
export PYTHONPATH="/tmp/rt1pkg${PYTHONPATH:+:$PYTHONPATH}"
set +e
