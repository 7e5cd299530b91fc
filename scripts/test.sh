#!/usr/bin/env bash
# Set up .venv (torch, torchsph with its test extra, torch-cluster) and run the test suite.
#   bash scripts/test.sh                 # everything
#   TORCHSPH_NO_CLUSTER=1 bash scripts/test.sh   # skip the optional torch-cluster build (~12 min once)
#   TORCHSPH_NO_LAGRANGEBENCH=1 bash scripts/test.sh   # skip installing LagrangeBench (its tests then skip)
#   bash scripts/test.sh -k neighbors    # extra arguments go to pytest
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/_venv.sh
if [ "${TORCHSPH_NO_CLUSTER:-0}" != 1 ]; then
    # torch-cluster imports torch while it builds, so it needs torch installed first and no
    # build isolation; pip caches the wheel it builds.
    "$VENV/bin/python" -c "import torch_cluster" 2>/dev/null \
        || "$VENV/bin/pip" install --no-build-isolation "torch-cluster>=1.6"
fi
if [ "${TORCHSPH_NO_LAGRANGEBENCH:-0}" != 1 ]; then
    # the real client of the LagrangeBench datasets (tests/test_lagrangebench.py); a failed
    # install leaves those tests to skip, saying why, rather than stopping the suite
    "$VENV/bin/python" -c "import lagrangebench" 2>/dev/null \
        || bash scripts/install_lagrangebench.sh \
        || echo "LagrangeBench could not be installed: its tests skip (see docs/datasets.md)"
fi
exec "$VENV/bin/python" -m pytest "$@"
