"""Training windows from a generated dataset, in any of the registered formats."""

from __future__ import annotations

import json
import os
from typing import List, Optional, Tuple

import numpy as np
import torch

from .._checks import check_choice
from .config import SPLITS
from .formats import get_format


class TrajectoryDataset(torch.utils.data.Dataset):
    """Training windows from a generated dataset (any format), like LagrangeBench's loader:
    item = (positions of ``input_seq_length`` frames ``[S, N, d]``, target position of the next
    frame ``[N, d]``, particle types ``[N]``). Trajectories may differ in ``N``: batch them with
    ``DataLoader(ds, batch_size=B, collate_fn=collate)``."""

    def __init__(self, root: str, split: str = "train", input_seq_length: int = 6, format: Optional[str] = None):
        check_choice("split", split, SPLITS)
        self.meta = json.load(open(os.path.join(root, "metadata.json")))
        fmt = get_format(format or self.meta["format"])
        self.input_seq_length = int(input_seq_length)
        self.trajs: List[Tuple[np.ndarray, np.ndarray]] = fmt.read(root, split, self.meta)
        length = [t[0].shape[0] - self.input_seq_length for t in self.trajs]
        if any(x < 1 for x in length):
            raise ValueError(f"input_seq_length {input_seq_length} leaves no target in trajectories of "
                             f"{self.trajs[0][0].shape[0]} frames")
        self.index = [(k, s) for k, n in enumerate(length) for s in range(n)]

    def __len__(self):
        return len(self.index)

    def __getitem__(self, i):
        k, s = self.index[i]
        pos, kind = self.trajs[k]
        window = pos[s : s + self.input_seq_length]
        target = pos[s + self.input_seq_length]
        return torch.from_numpy(np.ascontiguousarray(window)), torch.from_numpy(np.ascontiguousarray(target)), \
            torch.from_numpy(np.asarray(kind))


def collate(items):
    """Batch windows of different particle counts PyG-style, along the particle axis:
    ``(window [S, sum N, d], target [sum N, d], kind [sum N], batch [sum N])`` with ``batch``
    the index of the item each particle came from (sorted), the layout of a batch of scenes in
    :class:`torchsph.Simulation`. For ``torch.utils.data.DataLoader(..., collate_fn=collate)``."""
    if not items:
        raise ValueError("collate needs at least one item")
    windows, targets, kinds = zip(*items)
    batch = torch.cat([torch.full((t.shape[0],), k, dtype=torch.long) for k, t in enumerate(targets)])
    return torch.cat(windows, dim=1), torch.cat(targets), torch.cat(kinds), batch
