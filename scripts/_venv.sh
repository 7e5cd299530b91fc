# Sourced by the set-up scripts: create .venv once and install torchsph into it (editable).
# TORCH_SPEC picks the torch build; the default is the CPU build this project is tested with.
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install -q --disable-pip-version-check "${TORCH_SPEC:-torch==2.13.0}"
"$VENV/bin/pip" install -q --disable-pip-version-check -e ".[test]"
