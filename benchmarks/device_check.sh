#!/usr/bin/env bash
# The accelerator checks, in one short run on a machine with a CUDA GPU (issue 13's device row):
#
#   bash benchmarks/device_check.sh --wheels   # here, first: the wheels the device's Python lacks
#   bash benchmarks/device_check.sh            # there, from the repository root (carry .device-wheels)
#
# It runs the agent-step benchmark with the policy on the GPU, in float32 and in bfloat16, and the
# client's device tests (tests/client/test_device.py) and the DUET-shaped adapter test on the GPU
# (ASSETBRIDGE_TEST_DEVICE=cuda). The device image has torch with CUDA, numpy, numba, httpx,
# safetensors and scikit-learn but not pydantic, pybase64 or platformdirs: --wheels downloads
# those for its Python (3.12, manylinux x86_64) into .device-wheels/ (git-ignored, about 3 MB),
# and the check installs them into a folder of its own, never over the image's packages. The
# project is imported through a tree of links (nothing is installed), and the rows through a live
# server are left out (--no-server: the server's packages are not on the image, and the network's
# share of a step does not depend on the policy's device). The tables and the test log go to $OUT
# (or device-out/). CHECK_DEVICE=cpu runs the same script here, to check the script itself.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
wheels="$root/.device-wheels"
missing_on_image="pydantic pybase64 platformdirs"

if [ "${1:-}" = "--wheels" ]; then
  python="${PYTHON:-.venv/bin/python}"
  "$python" -m pip download --quiet --disable-pip-version-check --only-binary=:all: --implementation cp \
    --python-version 3.12 --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux_2_28_x86_64 --dest "$wheels" $missing_on_image
  ls "$wheels"
  exit 0
fi

device="${CHECK_DEVICE:-cuda}"
out="${OUT:-$root/device-out}"
mkdir -p "$out"
work="$(mktemp -d)"
mkdir -p "$work/tree/assetbridge"
for layer in core schemas client server migrations digitnav babyai; do
  ln -s "$root/$layer" "$work/tree/assetbridge/$layer"
done
missing="$(python -c "
import importlib.util
print(' '.join(name for name in '$missing_on_image'.split() if importlib.util.find_spec(name) is None))
")"
deps=""
if [ -n "$missing" ]; then
  [ -d "$wheels" ] || { echo "missing $missing and no $wheels: run 'bash $0 --wheels' first and carry it" >&2; exit 2; }
  python -m pip install --quiet --disable-pip-version-check --no-index --find-links "$wheels" \
    --target "$work/deps" $missing
  deps=":$work/deps"
fi
export PYTHONPATH="$work/tree:$root$deps"

python -c "
import torch
where = torch.cuda.get_device_name(0) if '$device'.startswith('cuda') else 'CPU'
print(f'torch {torch.__version__}, {where}')
" | tee "$out/device.txt"
for dtype in float32 bfloat16; do
  python benchmarks/agent_step.py --device "$device" --dtype "$dtype" --no-server --no-write \
    | tee "$out/agent_step_${device%%:*}_$dtype.md"
done
# --noconftest: the suite's conftest loads the server's fixtures, whose packages the image lacks;
# these tests need none of them
ASSETBRIDGE_TEST_DEVICE="$device" python -m pytest -q --noconftest -p no:cacheprovider \
  tests/client/test_device.py \
  "tests/client/test_policy_adapter.py::test_duet_shaped_model_with_masks_and_graph_distances" \
  | tee "$out/device_tests.txt"
