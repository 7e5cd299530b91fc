"""The boundary models of ``torchsph.boundary_models.BOUNDARY_MODELS``, each against the pair
formula it states (a brute-force loop over the pairs), the operator's diagonal against the
matrix it applies, the wall pressure it reports, and hydrostatics at the floor."""

import pytest
import torch

from conftest import iisph_setup
from torchsph import Simulation, make_scene, ops
from torchsph.boundary_models import BOUNDARY_MODELS, get_boundary_model

# p_b of each model, for a wall neighbour b of fluid particle i (the oracle's statement)
WALL_PRESSURE = {"akinci": lambda p_i: 0.0 * p_i, "mirror": lambda p_i: p_i}


def test_every_model_has_an_oracle():
    assert set(BOUNDARY_MODELS) == set(WALL_PRESSURE)


def setup(name):
    st, k, nb, rho, sums, op = iisph_setup(make_scene("hydrostatic", dim=2, spacing=0.1, depth=0.4, width=0.4),
                                           wall_model=name)
    return st, k, nb, rho, sums, get_boundary_model(name), op


@pytest.mark.parametrize("name", sorted(BOUNDARY_MODELS))
def test_pressure_acceleration_is_the_symmetric_pair_formula(name):
    st, k, nb, rho, sums, model, op = setup(name)
    p = torch.rand(st.num_particles, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 500 * st.fluid
    gw = ops.kernel_gradients(nb, k)
    wall = st.boundary[nb.j]
    p_j = torch.where(wall, WALL_PRESSURE[name](p[nb.i]), p[nb.j])
    rho_j = torch.where(wall, rho[nb.i], rho[nb.j])  # mirrored density: the receiver's
    term = st.mass[nb.j] * (p[nb.i] / rho[nb.i] ** 2 + p_j / rho_j**2)
    want = -ops.scatter_sum(term.unsqueeze(1) * gw, nb.i, st.num_particles)
    torch.testing.assert_close(op.acceleration(p), want, rtol=1e-11, atol=1e-9)


@pytest.mark.parametrize("name", sorted(BOUNDARY_MODELS))
def test_operator_diagonal_is_the_matrix_diagonal(name):
    st, *_, op = setup(name)
    n = st.num_particles
    A = torch.stack([op.apply(torch.eye(n, dtype=torch.float64)[c]) for c in range(n)], 1)
    f = st.fluid
    torch.testing.assert_close(op.diag[f], A.diag()[f], rtol=1e-12, atol=0)


def test_mirrored_walls_carry_the_fluid_pressure():
    st, k, nb, rho, sums, model, op = setup("mirror")
    p = torch.full((st.num_particles,), 700.0, dtype=torch.float64) * st.fluid
    pw = model.wall_pressure(sums, k, p, st.boundary)
    touched = torch.zeros(st.num_particles, dtype=torch.bool)
    touched[nb.j[st.boundary[nb.j] & (sums.kernel_values(k) > 0)]] = True
    assert bool(touched.any())
    torch.testing.assert_close(pw[touched], torch.full_like(pw[touched], 700.0))
    assert bool((pw[~touched] == 0).all())
    assert bool((get_boundary_model("akinci").wall_pressure(sums, k, p, st.boundary) == 0).all())


def _floor_layer_ratio(model, source="VD+PS", t_end=1.5):
    """Time-averaged pressure of the fluid layer on the floor over rho g (H - y) of that layer."""
    scene = make_scene("hydrostatic", spacing=0.05, depth=0.5, width=0.5)
    sim = Simulation(scene, source=source, boundary_model=model)
    y0 = float(scene.fluid_pos[:, 1].min())
    top = float(scene.fluid_pos[:, 1].max()) + 0.5 * scene.spacing
    ratios = []
    while sim.t < t_end:
        sim.step()
        if sim.t > t_end / 2:
            st = sim.state
            f = st.fluid
            y, p = st.pos[f, 1], st.p[f]
            row = y < y0 + 0.5 * scene.spacing
            ratios.append(float(p[row].mean() / (1000.0 * 9.81 * (top - y[row]).mean())))
    return sum(ratios) / len(ratios)


@pytest.mark.slow
def test_mirrored_walls_take_the_overpressure_off_the_floor_layer():
    """With p_b = 0 the floor layer carries about 1.6 times the hydrostatic pressure (DI and
    VD+PS); mirrored, within 10 % of it (measured 1.04 and 1.05)."""
    for source in ("DI", "VD+PS"):
        akinci, mirror = _floor_layer_ratio("akinci", source), _floor_layer_ratio("mirror", source)
        assert 1.3 < akinci < 1.8 and abs(mirror - 1.0) < 0.1, (source, akinci, mirror)


def test_conjugate_gradients_refuse_an_unsymmetric_wall_term():
    """The mirrored wall term breaks the operator's symmetry: unasked, the solves take relaxed
    Jacobi; asked for conjugate gradients, the simulation says why not."""
    scene = make_scene("hydrostatic", spacing=0.1, depth=0.3, width=0.3)
    info = Simulation(scene, source="VD+PS", boundary_model="mirror").step()
    assert info.converged["VD"][0]
    with pytest.raises(ValueError, match="solver 'cg' needs a symmetric pressure operator.*use solver 'jacobi'"):
        Simulation(scene, source="VD+PS", boundary_model="mirror", solver={"solver_vd": "cg"}).step()


def test_unknown_boundary_model_is_a_one_line_error():
    with pytest.raises(ValueError, match="unknown boundary model 'ghost'.*akinci.*mirror"):
        Simulation(make_scene("hydrostatic", spacing=0.1, depth=0.3, width=0.3), boundary_model="ghost")


def test_the_command_line_picks_the_model_and_the_summary_says_which(tmp_path):
    import json

    from torchsph.cli import main

    out = tmp_path / "run"
    assert main(["run", "hydrostatic", "--source", "DI", "--spacing", "0.1", "--t-end", "0.02", "--boundary-model",
                 "mirror", "--out", str(out), "--quiet", "--no-tensorboard"]) == 0
    assert json.loads((out / "summary.json").read_text())["boundary_model"] == "mirror"
