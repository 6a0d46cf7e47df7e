#!/usr/bin/env bash
# Packs everything the GPU machine lacks for the TensorFlow + MuJoCo benchmarks (demo collection,
# the real input pipeline, paper_table.py, sim evaluation) as ONE installed site folder,
# xz-compressed and split into parts of at most 61 MiB under ./.devsite/ (one device call
# carries at most 64 MiB). Installing ahead of time and dropping tensorflow/include (C++
# headers, 283 MB, never imported) makes it 6 carry calls instead of the 10 of the two wheel
# sets (.tfwhl/ from prepare_tf_wheels.sh, .whl/ from ../shared/device's MuJoCo/Warp script),
# whose wheels it installs. Needs a Python 3.12 with pip (the device's version):
#
#   PY312=/path/to/python3.12 bash benchmarks/prepare_device_site.sh   # DEST=<dir>: not .devsite
#
# On the device, one call per part, back to back (the warm machine is given back ~30 s after a
# call, and /tmp with it):
#   run(carry=[".devsite/part-00"], command="mkdir -p /tmp/sitestash && cp .devsite/part-* /tmp/sitestash/")
#   ... and in the call with the last part:
#   cp .devsite/part-* /tmp/sitestash/ && bash benchmarks/install_device_site.sh && export PYTHONPATH=$PYTHONPATH:/tmp/site
set -euo pipefail
PY312=${PY312:-python3.12}
DEST=${DEST:-.devsite}
"$PY312" -c 'import sys; assert sys.version_info[:2] == (3, 12), sys.version'
for part in .tfwhl/part-00 .whl/part-00 .devwheels; do
  [ -e "$part" ] || { echo "missing $part: build the wheel sets first" >&2; exit 1; }
done
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
mkdir -p "$tmp/wheels" "$tmp/site"
cat .tfwhl/part-* | tar xf - -C "$tmp/wheels"
(cd "$tmp/wheels" && sha256sum -c --quiet SHA256SUMS)
cat .whl/part-* | tar xf - -C "$tmp/wheels"
"$PY312" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir \
  --target "$tmp/site" "$tmp"/wheels/*.whl .devwheels/*.whl
rm -rf "$tmp/site/tensorflow/include"
grep -qx '/.devsite/' .git/info/exclude 2>/dev/null || echo '/.devsite/' >> .git/info/exclude
tar cf - -C "$tmp/site" . | xz -6 -T0 > "$tmp/site.tar.xz"
rm -rf "$DEST" && mkdir -p "$DEST"
sha256sum < "$tmp/site.tar.xz" > "$DEST/SHA256"
split -b 61m -d "$tmp/site.tar.xz" "$DEST/part-"
ls -l "$DEST"
