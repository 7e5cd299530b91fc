import pytest
import torch

torch.set_num_threads(max(1, torch.get_num_threads()))

DTYPES = [torch.float32, torch.float64]


@pytest.fixture(autouse=True)
def _split_small_passes(monkeypatch):
    """The compiled passes split over threads from 50k pairs in the tests (the default,
    ``torchsph._native.PARALLEL_MIN_PAIRS``, is a speed setting for this machine), so that test
    scenes of test size run the threaded path their names promise."""
    from torchsph import _native

    monkeypatch.setattr(_native, "PARALLEL_MIN_PAIRS", 50_000)


@pytest.fixture(params=DTYPES, ids=["float32", "float64"])
def dtype(request):
    return request.param


def jittered_lattice(n_per_axis, dim, spacing=1.0, jitter=0.1, seed=0, dtype=torch.float64):
    """A lattice ``n_per_axis^dim`` with uniform noise of +-jitter*spacing/2 per coordinate."""
    g = torch.Generator().manual_seed(seed)
    axes = [torch.arange(n_per_axis, dtype=dtype) * spacing] * dim
    pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    return pts + (torch.rand(pts.shape, generator=g, dtype=dtype) - 0.5) * jitter * spacing


def pair_set(nbrs):
    return set(zip(nbrs.i.tolist(), nbrs.j.tolist()))
