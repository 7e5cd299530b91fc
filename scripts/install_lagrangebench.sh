#!/usr/bin/env bash
# Install LagrangeBench 0.2.0 and the JAX stack it was released with into .venv (or $VENV), for
# scripts/train_lagrangebench.py and the real-client tests (tests/test_lagrangebench.py).
#   bash scripts/install_lagrangebench.sh
# LagrangeBench 0.2.0 pins torch 2.3.1 and Python < 3.11 in its metadata but runs with the torch
# and Python here, so it goes in without its dependencies, which follow pinned to the versions
# tested (docs/datasets.md, "Training with LagrangeBench").
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PIP=("$VENV/bin/pip" install -q --disable-pip-version-check)
"${PIP[@]}" --no-deps --ignore-requires-python lagrangebench==0.2.0 jax-sph==0.1.0
"${PIP[@]}" "jax[cpu]==0.4.29" jaxlib==0.4.29 dm-haiku==0.0.12 e3nn-jax==0.20.3 jmp==0.0.4 jraph==0.0.6.dev0 \
    omegaconf==2.4.0 optax==0.1.7 ott-jax==0.4.9 jax-md==0.2.8 cloudpickle pyyaml wandb pyvista pandas h5py \
    wget==3.2 "matscipy>=0.8"
"$VENV/bin/python" -c "import lagrangebench, jax; print('LagrangeBench', lagrangebench.__version__, 'with JAX', jax.__version__)"
