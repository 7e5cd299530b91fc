"""Files written so that a crash never leaves a half-written one: temporary file, then rename."""

from __future__ import annotations

import json
import os
import platform
import zipfile

import numpy as np
import torch

from .._version import __version__


def versions() -> dict:
    """Package versions stored with every output."""
    return {"torchsph": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "python": platform.python_version()}


def atomic_npz(path: str, **arrays) -> None:
    """A compressed ``.npz`` (readable by ``np.load``) written to a temporary file and renamed.
    Zip entries get a fixed timestamp, so the same arrays give the same bytes."""
    tmp = path + ".tmp.npz"
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=True)
    os.replace(tmp, path)


def atomic_json(path: str, data, **dump_kw) -> None:
    """``json.dump`` to a temporary file, then rename."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, **dump_kw)
    os.replace(tmp, path)


def atomic_text(path: str, text: str) -> None:
    """A text file written to a temporary file, then renamed."""
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def reopen_after(path: str, keep: int, unit: str, what: str):
    """``path`` cut to its first ``keep`` lines (atomically) and opened to append after them: a
    resumed run's file up to its checkpoint. Fewer lines than that is an error naming ``what``
    the file should hold (``unit``: what a line is)."""
    with open(path) as f:
        lines = f.readlines()
    if len(lines) < keep:
        raise ValueError(f"{path} has {len(lines)} {unit} but the checkpoint holds {keep}; it is not this run's {what}")
    atomic_text(path, "".join(lines[:keep]))
    return open(path, "a", newline="")
