"""The step statistics that see expansion: the full-neighbourhood test, the density deficit and
the volume that counts under-density, on a lattice and on a free flow that spreads apart."""

import pytest
import torch

from torchsph import Simulation, find_neighbors, get_kernel, make_scene, ops
from torchsph.diagnostics import FULL_NEIGHBORHOOD, full_neighborhood
from torchsph.domain import Domain
from torchsph.pairs import PairSums
from torchsph.scenes import Scene
from torchsph.scenes.geometry import block


def _C(st, spacing, dim):
    k = get_kernel("cubic_spline", dim, spacing)
    nb = find_neighbors(st.pos, k.support)
    nb = nb.select(st.fluid[nb.i])
    return PairSums(nb, st.mass, ops.kernel_gradients(nb, k)).C


@pytest.mark.parametrize("dim", [2, 3])
def test_full_neighbourhood_is_the_inside_of_the_fluid(dim):
    scene = make_scene("hydrostatic", dim=dim, spacing=0.1, depth=0.6, width=0.6)
    st = scene.initial_state()
    k = get_kernel("cubic_spline", dim, 0.1)
    counts = torch.bincount(find_neighbors(st.pos, k.support).i, minlength=st.num_particles)
    full = full_neighborhood(_C(st, 0.1, dim), 1000.0, 0.1, st.fluid, counts, 7 if dim == 2 else 20)
    y = st.pos[:, 1]
    top = float(y[st.fluid].max())
    # the top row (free surface) is not full; rows two spacings below it and the rows on the walls are
    assert not bool(full[st.fluid & (y > top - 0.05)].any())
    assert bool(full[st.fluid & (y < top - 0.15)].all())
    assert not bool(full[st.boundary].any())
    assert 0 < FULL_NEIGHBORHOOD < 0.45
    # a particle alone has no colour gradient but no neighbourhood either
    alone = torch.zeros(st.num_particles, dtype=torch.bool)
    alone[int(st.fluid.nonzero()[0])] = True
    assert not bool(full_neighborhood(torch.zeros_like(st.pos), 1000.0, 0.1, alone, torch.zeros_like(counts), 7).any())


def spreading(v0=2.0, n=16, h=0.05):
    """A square of fluid, no gravity, no walls, moving apart at v = v0 x / L (x from its centre)."""
    pos = block([0.0, 0.0], [n, n], h)
    centre = pos.mean(0)
    vel = v0 * (pos - centre) / (n * h / 2)
    L = 6 * n * h
    return Scene(name="spreading", params={}, spacing=h, domain=Domain([-L, -L], [L, L]), fluid_pos=pos,
                 fluid_vel=vel, boundary_pos=torch.empty(0, 2, dtype=pos.dtype), forces=[], clamp_pressure=True,
                 cfl=0.4, dt_max=0.002, on_exit="error")


def test_a_flow_that_spreads_shows_in_the_new_statistics_only():
    """A fluid pulled apart is clamped at p >= 0 and cannot stop it (no tension): today's
    statistics, which count only over-density, read perfect, and the deficit and the volume
    that counts under-density see it."""
    sim = Simulation(spreading(), source="DI")
    infos = [sim.step() for _ in range(30)]
    last = infos[-1]
    assert last.density_error_avg[0] < 1e-3 and abs(last.volume_ratio[0] - 1) < 0.02
    assert last.density_deficit_avg[0] > 0.05
    assert last.volume_ratio_full[0] > 1.05
    # the measure grows with the spreading, from 1 at the start
    assert abs(infos[0].volume_ratio_full[0] - 1) < 0.02
    assert infos[-1].volume_ratio_full[0] > infos[10].volume_ratio_full[0]
    assert "density_deficit_avg" in last.scene(0) and "volume_ratio_full" in last.scene(0)


def test_a_fluid_at_rest_has_no_deficit():
    sim = Simulation(make_scene("hydrostatic", spacing=0.1, depth=0.6, width=0.6), source="DI")
    info = [sim.step() for _ in range(5)][-1]
    assert info.density_deficit_avg[0] < 2e-3 and abs(info.volume_ratio_full[0] - 1) < 5e-3
