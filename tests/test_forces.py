"""The non-pressure forces against oracles: analytic fields, conservation laws, symmetry, and
the scenes that use them. The registry drives the generic tests: every registered force needs an
example in EXAMPLES."""

import dataclasses
import math

import pytest
import torch
from conftest import jittered_lattice

from torchsph import FORCES, Domain, ParticleState, Simulation, find_neighbors, get_kernel, make_scene
from torchsph.boundary import Belt, Rotation, Translation
from torchsph.context import StepContext
from torchsph.forces import (XSPH, Adhesion, Gravity, LaminarViscosity, ParticleShifting, Remeshing,
                             ReversePoiseuilleForce, SurfaceTension)
from torchsph.forces.remeshing import m4prime
from torchsph.forces.surface_tension import adhesion_kernel, cohesion_kernel
from torchsph.pairs import BACKENDS, PairSums

H = 0.05
EXAMPLES = {
    "gravity": Gravity([0.0, -9.81]),
    "viscosity": LaminarViscosity(0.01),  # also form="monaghan", below
    "xsph": XSPH(0.1),
    "surface_tension": SurfaceTension(0.5),
    "adhesion": Adhesion(0.5),
    "reverse_poiseuille": ReversePoiseuilleForce(1.0, 0.3),
    "shifting": ParticleShifting(2.0),  # a position correction: correct(ctx, pos, vel)
    "remesh": Remeshing(5),  # a position correction too
}


def context(state, domain=None, backend="csr", dt=1e-3, h=H):
    kernel = get_kernel("cubic_spline", state.dim, h)
    nb = find_neighbors(state.pos, kernel.support, domain=domain, receivers=state.fluid, batch=state.batch)
    from torchsph.ops import kernel_gradients

    sums = PairSums(nb, state.mass, kernel_gradients(nb, kernel), backend=backend)
    rho = torch.where(state.fluid, sums.density(kernel), torch.full_like(state.mass, 1000.0))
    return StepContext(state=state, nbrs=nb, sums=sums, kernel=kernel, rho=rho, rho0=1000.0, dt=dt, t=0.0,
                       domain=domain or Domain([-10.0] * state.dim, [10.0] * state.dim), num_scenes=1)


def periodic_block(n=20, dim=2, vel=None):
    """A periodic lattice of spacing H: every particle is an interior particle."""
    L = n * H
    pos = jittered_lattice(n, dim, spacing=H, jitter=0.0) + 0.5 * H
    dom = Domain([0.0] * dim, [L] * dim, periodic=[True] * dim)
    st = ParticleState.create(pos, 1000.0 * H**dim, vel=vel(pos) if vel else None)
    return st, dom


def test_every_registered_force_has_an_example():
    assert set(EXAMPLES) == set(FORCES), "add an example of the new force to EXAMPLES"


@pytest.mark.parametrize("name", sorted(EXAMPLES))
@pytest.mark.parametrize("backend", BACKENDS)
def test_pair_forces_conserve_momentum_among_fluid_particles(name, backend):
    """sum_i m_i a_i = 0 for the pair forces on a jittered, moving, fluid-only cloud (equal masses)."""
    if name in ("gravity", "adhesion", "reverse_poiseuille", "shifting", "remesh"):
        pytest.skip("an external force (gravity, reverse_poiseuille), a fluid-wall force (adhesion) or a "
                    "position correction (shifting, remesh; remeshing's momentum is tested below)")
    g = torch.Generator().manual_seed(2)
    pos = jittered_lattice(12, 2, spacing=H, jitter=0.4, seed=3)
    st = ParticleState.create(pos, 1000.0 * H**2, vel=torch.randn(pos.shape, generator=g, dtype=torch.float64))
    acc = EXAMPLES[name].acceleration(context(st, backend=backend))
    total = (st.mass.unsqueeze(1) * acc).sum(0)
    scale = (st.mass.unsqueeze(1) * acc).abs().sum()
    if name == "viscosity":
        # pair terms are symmetric only for equal volumes m_j / rho_j: conserved to the density spread
        assert float(total.abs().max()) < 2e-2 * float(scale)
    else:
        assert float(total.abs().max()) < 1e-12 * float(scale) and float(scale) > 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_laminar_viscosity_of_a_linear_shear_vanishes(backend):
    st, dom = periodic_block(vel=lambda x: torch.stack([0.0 * x[:, 0] + 0.3, 0.0 * x[:, 1]], 1))
    # a shear u = c y is not periodic: use the open interior of a non-periodic block instead
    pos = jittered_lattice(24, 2, spacing=H, jitter=0.0)
    vel = torch.stack([2.0 * pos[:, 1], -0.5 * pos[:, 0]], 1)
    st = ParticleState.create(pos, 1000.0 * H**2, vel=vel)
    acc = LaminarViscosity(0.1).acceleration(context(st, backend=backend))
    centre = (pos - pos.mean(0)).abs().max(1).values < 8 * H
    assert float(acc[centre].abs().max()) < 1e-10


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dim", [2, 3])
def test_laminar_viscosity_of_a_parabola_is_nu_laplacian(backend, dim):
    """u_x = y^2 and u_x = x^2 + z^2...: nu laplacian(u_x) = 2 nu per curved axis; the Morris form
    matches within 1.5 % on a lattice in 2D and 3D, the Monaghan form only for the mix its
    anisotropic lattice sums favour (the measured bias the docstring quotes)."""
    n = 24 if dim == 2 else 12
    pos = jittered_lattice(n, dim, spacing=H, jitter=0.0)
    x = pos - pos.mean(0)
    centre = x.abs().max(1).values < (8 if dim == 2 else 3) * H
    nu = 0.1
    for field in ("y2", "x2"):
        u = x[:, 1] ** 2 if field == "y2" else x[:, 0] ** 2
        vel = torch.zeros_like(pos)
        vel[:, 0] = u
        st = ParticleState.create(pos, 1000.0 * H**dim, vel=vel)
        ctx = context(st, backend=backend)
        acc = LaminarViscosity(nu).acceleration(ctx)
        torch.testing.assert_close(acc[centre, 0], torch.full_like(acc[centre, 0], 2 * nu), rtol=0.015, atol=0)
        assert float(acc[centre, 1:].abs().max()) < 1e-9
        mon = LaminarViscosity(nu, form="monaghan").acceleration(ctx)[centre, 0].mean()
        # continuum: nu (laplacian u + 2 grad div u): 2 nu for y^2 (div-free), 6 nu for x^2
        want = 2 * nu if field == "y2" else 6 * nu
        bias = {("y2", 2): 0.658, ("x2", 2): 1.119, ("y2", 3): 0.708, ("x2", 3): 1.216}[field, dim]
        assert float(mon) == pytest.approx(bias * want, rel=0.01)


def test_laminar_viscosity_walls_no_slip_and_free_slip():
    """A fluid layer sliding over a static wall is braked with no-slip walls, not with free-slip."""
    wall = torch.stack([torch.arange(-10, 11, dtype=torch.float64) * H, torch.zeros(21, dtype=torch.float64)], 1)
    fluid = torch.tensor([[0.0, 1.1 * H]], dtype=torch.float64)
    kind = torch.tensor([0] + [1] * 21, dtype=torch.int8)
    st = ParticleState.create(torch.cat([fluid, wall]), torch.tensor([2.5] + [1.5] * 21, dtype=torch.float64),
                              vel=torch.tensor([[1.0, 0.0]] + [[0.0, 0.0]] * 21, dtype=torch.float64), kind=kind)
    ctx = context(st)
    no_slip = LaminarViscosity(0.01, walls="no-slip").acceleration(ctx)
    free = LaminarViscosity(0.01, walls="free-slip").acceleration(ctx)
    assert float(no_slip[0, 0]) < 0 and float(free[0].abs().max()) == 0.0
    with pytest.raises(ValueError, match="unknown wall condition 'sticky'"):
        LaminarViscosity(0.01, walls="sticky")


def test_xsph_pulls_velocities_together_and_leaves_a_uniform_flow_alone():
    st, dom = periodic_block(vel=lambda x: torch.stack([torch.sin(2 * math.pi * x[:, 1]), 0 * x[:, 1]], 1))
    ctx = context(st, domain=dom)
    acc = XSPH(0.2).acceleration(ctx)
    # smoothing reduces the kinetic energy of a non-uniform field
    v1 = st.vel + ctx.dt * acc
    assert float((v1**2).sum()) < float((st.vel**2).sum())
    st2, dom2 = periodic_block(vel=lambda x: torch.ones_like(x) * 0.7)
    assert float(XSPH(0.2).acceleration(context(st2, domain=dom2)).abs().max()) < 1e-12


def test_surface_tension_on_a_flat_layer_has_no_tangential_part():
    """A slab periodic along x with free surfaces at top and bottom: the surface force is normal."""
    n = 20
    pos = jittered_lattice(n, 2, spacing=H, jitter=0.0) + 0.5 * H
    pos = pos[pos[:, 1] < 8 * H]
    dom = Domain([0.0, -1.0], [n * H, 2.0], periodic=[True, False])
    st = ParticleState.create(pos, 1000.0 * H**2)
    acc = SurfaceTension(1.0).acceleration(context(st, domain=dom))
    assert float(acc[:, 0].abs().max()) < 1e-9 * max(float(acc[:, 1].abs().max()), 1.0)
    top = pos[:, 1] > pos[:, 1].max() - 0.5 * H
    bottom = pos[:, 1] < pos[:, 1].min() + 0.5 * H
    # the surface layers are pulled into the fluid
    assert float(acc[top, 1].mean()) < 0 < float(acc[bottom, 1].mean())


def test_akinci_kernels():
    c = 0.1
    r = torch.linspace(0, 0.12, 241, dtype=torch.float64)
    C, A = cohesion_kernel(r, c), adhesion_kernel(r, c)
    assert float(C[r > c].abs().max()) == 0 and float(A[(r > c) | (2 * r <= c)].abs().max()) == 0
    assert float(C[(r > 0) & (r < 0.02)].max()) < 0 < float(C[(r > 0.04) & (r < 0.06)].min())  # repulsive, then cohesive
    peak = r[C.argmax()]
    assert abs(float(peak) - c / 2) < c / 10
    # the two branches meet at c/2 (continuous)
    half = torch.tensor([c / 2 - 1e-9, c / 2 + 1e-9], dtype=torch.float64)
    assert abs(float(cohesion_kernel(half, c)[0] - cohesion_kernel(half, c)[1])) < 1e-6 * float(C.max())


def test_adhesion_pulls_fluid_towards_a_wall():
    wall = torch.stack([torch.arange(-10, 11, dtype=torch.float64) * H, torch.zeros(21, dtype=torch.float64)], 1)
    fluid = torch.tensor([[0.0, 1.5 * H]], dtype=torch.float64)
    st = ParticleState.create(torch.cat([fluid, wall]), torch.tensor([2.5] + [1.5] * 21, dtype=torch.float64),
                              kind=torch.tensor([0] + [1] * 21, dtype=torch.int8))
    acc = Adhesion(1.0).acceleration(context(st))
    assert float(acc[0, 1]) < 0 and abs(float(acc[0, 0])) < 1e-12


# ------------------------------------------------------------------------------- in a scene


def test_a_fixed_step_above_the_viscous_limit_is_refused_and_the_adaptive_step_respects_it():
    scene = make_scene("dam_break_2d", spacing=0.1, viscosity=1.0)
    limit = 0.125 * 0.1**2 / 1.0
    with pytest.raises(ValueError, match=r"exceeds the explicit stability limit .*0\.00125 s"):
        Simulation(scene, source="DI", dt=0.002)
    sim = Simulation(scene, source="DI")
    assert sim.dt_limit == pytest.approx(limit) and sim.time_step() <= limit
    assert sim.step().dt <= limit


def test_a_wall_moving_at_zero_velocity_equals_a_static_wall():
    ref = Simulation(make_scene("dam_break_2d", spacing=0.1), source="DI", dt=0.004)
    scene = make_scene("dam_break_2d", spacing=0.1)
    everything = torch.ones(scene.num_boundary, dtype=torch.bool)
    scene.wall_motions = [(everything, Translation([0.0, 0.0]))]
    moving = Simulation(scene, source="DI", dt=0.004)
    for _ in range(5):
        ref.step()
        moving.step()
    torch.testing.assert_close(moving.state.pos, ref.state.pos, rtol=0, atol=1e-13)
    torch.testing.assert_close(moving.state.vel, ref.state.vel, rtol=0, atol=1e-12)


def test_wall_motions_move_and_carry_velocity():
    x = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
    belt = Belt([1.0, 0.0])
    assert torch.equal(belt.advance(x, 0.0, 0.1), x) and belt.velocity_at(x, 0.0).tolist() == [[1.0, 0.0]] * 2
    tr = Translation(lambda t: [t, 0.0])
    torch.testing.assert_close(tr.advance(x, 1.0, 0.5), x + torch.tensor([0.625, 0.0], dtype=torch.float64))
    rot = Rotation([0.0, 0.0], math.pi / 2)
    torch.testing.assert_close(rot.advance(x, 0.0, 1.0), torch.tensor([[0.0, 1.0], [-2.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(rot.velocity_at(x, 0.0), math.pi / 2 * torch.tensor([[0.0, 1.0], [-2.0, 0.0]],
                                                                                    dtype=torch.float64))
    rot3 = Rotation([0.0, 0.0, 0.0], [0.0, 0.0, math.pi])
    x3 = torch.tensor([[1.0, 0.0, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(rot3.advance(x3, 0.0, 1.0), torch.tensor([[-1.0, 0.0, 0.5]], dtype=torch.float64))


def batched_and_alone(a, b, steps, **kw):
    """Scenes ``a`` and ``b`` stepped together and each alone: the batch's parts equal the runs
    alone. Returns the batch's parts."""
    together = Simulation([a, b], source="DI", **kw)
    alone = [Simulation(s, source="DI", **kw) for s in (a, b)]
    for _ in range(steps):
        together.step()
        for s in alone:
            s.step()
    parts = together.state.split()
    for part, sim in zip(parts, alone):
        torch.testing.assert_close(part.pos, sim.state.pos, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(part.vel, sim.state.vel, rtol=1e-9, atol=1e-10)
    return parts


def test_batched_scenes_with_different_forces_equal_the_scenes_alone():
    parts = batched_and_alone(make_scene("dam_break_2d", spacing=0.1, viscosity=0.01),
                              make_scene("dam_break_2d", spacing=0.1), 5, dt=0.002)
    assert not torch.allclose(parts[0].vel, parts[1].vel)  # the viscosity made a difference


def test_reverse_poiseuille_force_changes_sign_at_the_split():
    pos = torch.tensor([[0.1, 0.2], [0.1, 0.5], [0.2, 0.29]], dtype=torch.float64)
    acc = ReversePoiseuilleForce(2.0, 0.3).acceleration(context(ParticleState.create(pos, 1.0)))
    assert acc.tolist() == [[2.0, 0.0], [-2.0, 0.0], [2.0, 0.0]]


def test_a_piston_pushes_the_fluid_and_keeps_it_out():
    """The left wall of a tank moves right as a piston (Translation with a velocity of time):
    it moves exactly as prescribed, no fluid particle passes it, the fluid gains momentum along
    +x, and the wall volumes are recomputed as the piston slides along the floor."""
    scene = make_scene("hydrostatic", dim=2, spacing=0.05, depth=0.3, width=0.5)
    wall = scene.boundary_pos
    piston = (wall[:, 0] < 1e-9) & (wall[:, 1] > 1e-9)
    speed = lambda t: [0.5 * min(t / 0.05, 1.0), 0.0]  # ramps up to 0.5 m/s in 50 ms
    scene.wall_motions = [(piston, Translation(speed))]
    sim = Simulation(scene, source="DI", dt=0.002)
    mass0 = sim.state.mass.clone()
    sim.run(0.2)
    st = sim.state
    walls = st.boundary.nonzero().squeeze(1)
    moved = st.pos[walls[piston], 0]
    expected = 0.5 * (0.2 - 0.025)  # the ramp's mean is half the speed over its 50 ms
    torch.testing.assert_close(moved, torch.full_like(moved, expected), rtol=1e-9, atol=1e-12)
    assert bool((st.pos[st.fluid, 0] > expected).all())
    assert float((st.mass[st.fluid].unsqueeze(1) * st.vel[st.fluid])[:, 0].sum()) > 0
    assert not torch.equal(st.mass[walls], mass0[walls])  # Akinci volumes of the moved walls recomputed
    assert sim.particle_types()[walls[piston]].eq(2).all()


def test_vdps_shift_neighbourhood_has_the_walls_where_they_will_be():
    """VD+PS's shift solve at x** sees a moving wall advanced over the step (and the wall
    volumes made anew for it), static walls where they are, and the fluid where it is sent."""
    scene = make_scene("hydrostatic", dim=2, spacing=0.05, depth=0.3, width=0.5)
    wall = scene.boundary_pos
    piston = (wall[:, 0] < 1e-9) & (wall[:, 1] > 1e-9)
    scene.wall_motions = [(piston, Translation([0.5, 0.0]))]
    sim = Simulation(scene, source="VD+PS", dt=0.002)
    sim.step()
    st = sim.state
    nb, sums = sim._pairs()
    ctx = sim._context(nb, sums, sim._density(sums), 0.002)
    target = st.pos + 0.01 * st.fluid.to(st.pos.dtype).unsqueeze(1)
    moved = ctx.at(target).state
    walls = st.boundary.nonzero().squeeze(1)
    expected = st.pos[walls].clone()
    expected[piston, 0] += 0.5 * 0.002
    torch.testing.assert_close(moved.pos[walls], expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(moved.pos[st.fluid], target[st.fluid])
    assert not torch.equal(moved.mass[walls], st.mass[walls])  # Akinci volumes for the moved piston
    assert torch.equal(sim.state.pos, st.pos)  # the simulation's own state is left alone


def test_a_paddle_rotates_about_its_hinge():
    """A flap wave maker: a wall rotating about a hinge on the floor with an oscillating angular
    velocity, its particles staying at their distance from the hinge."""
    scene = make_scene("hydrostatic", dim=2, spacing=0.05, depth=0.3, width=0.5)
    wall = scene.boundary_pos
    flap = (wall[:, 0] < 1e-9) & (wall[:, 1] > 0.1)
    hinge = [0.0, 0.05]
    scene.wall_motions = [(flap, Rotation(hinge, lambda t: -0.5 * math.sin(2 * math.pi * t / 0.4)))]
    sim = Simulation(scene, source="DI", dt=0.002)
    r0 = (sim.state.pos[sim.state.boundary][flap] - torch.tensor(hinge, dtype=torch.float64)).norm(dim=1)
    sim.run(0.1)
    st = sim.state
    p = st.pos[st.boundary][flap]
    r1 = (p - torch.tensor(hinge, dtype=torch.float64)).norm(dim=1)
    torch.testing.assert_close(r1, r0, rtol=1e-12, atol=1e-12)
    assert float(p[:, 0].max()) > 0.01  # the top of the flap swung into the tank
    assert torch.isfinite(st.vel).all()


# ------------------------------------------------------------------------------ particle shifting
def _brute_grad_concentration(st, rho, kernel, domain):
    """sum_j m_j / rho0 gradW_ij by a double loop over all particles (minimum image)."""
    L = torch.tensor(domain.upper, dtype=torch.float64) - torch.tensor(domain.lower, dtype=torch.float64)
    out = torch.zeros_like(st.pos)
    for i in range(st.num_particles):
        r = st.pos[i] - st.pos
        r = r - L * torch.round(r / L)
        d = r.norm(dim=1)
        near = (d > 0) & (d < kernel.support)
        out[i] = ((st.mass[near] / 1000.0 * kernel.dW(d[near]) / d[near]).unsqueeze(1) * r[near]).sum(0)
    return out


def test_shifting_is_the_fickian_formula_and_moves_particles_down_the_concentration_gradient():
    """dr_i = -A h |v_i| dt grad C_i (brute-force oracle) on a jittered periodic block, capped at
    max_shift spacings; the shift lowers the spread of the particle concentration."""
    pos = jittered_lattice(12, 2, spacing=H, jitter=0.5, seed=4) + 0.5 * H
    dom = Domain([0.0, 0.0], [12 * H, 12 * H], periodic=[True, True])
    st = ParticleState.create(pos, 1000.0 * H**2, vel=torch.full_like(pos, 0.7))
    ctx = context(st, domain=dom, dt=0.01)
    shift = ParticleShifting(2.0, max_shift=0.5, surface=0.0, correct_velocity=False)
    new_pos, new_vel = shift.correct(ctx, st.pos, st.vel)
    expected = -2.0 * H * (0.7 * math.sqrt(2)) * 0.01 * _brute_grad_concentration(st, ctx.rho, ctx.kernel, dom)
    assert float(expected.norm(dim=1).max()) < 0.5 * H  # no cap hit
    torch.testing.assert_close(new_pos - st.pos, expected, rtol=1e-9, atol=1e-14)
    torch.testing.assert_close(new_vel, st.vel)

    def spread(p):
        c = context(ParticleState.create(dom.wrap(p), 1000.0 * H**2), domain=dom)
        return float(c.rho.std())

    assert spread(new_pos) < 0.8 * spread(st.pos)
    capped, _ = ParticleShifting(2.0, max_shift=0.01, surface=0.0).correct(ctx, st.pos, st.vel)
    assert float((capped - st.pos).norm(dim=1).max()) <= 0.01 * H * (1 + 1e-12)


def test_shifting_leaves_a_lattice_alone_and_carries_a_linear_velocity_field():
    st, dom = periodic_block(12, vel=lambda p: torch.stack([torch.full_like(p[:, 0], 1.0), 0 * p[:, 0]], 1))
    ctx = context(st, domain=dom, dt=0.01)
    pos, vel = ParticleShifting(2.0).correct(ctx, st.pos, st.vel)
    torch.testing.assert_close(pos, st.pos, rtol=0, atol=1e-15)  # grad C = 0 on a lattice
    # a linear field v = (0.3 y, 0) on a jittered cloud away from its edge: v(x + dr) to the SPH
    # gradient's accuracy on the cloud
    pos0 = jittered_lattice(16, 2, spacing=H, jitter=0.3, seed=5)
    st = ParticleState.create(pos0, 1000.0 * H**2, vel=torch.stack([0.3 * pos0[:, 1], 0 * pos0[:, 0]], 1))
    ctx = context(st, dt=0.01)
    pos, vel = ParticleShifting(2.0, surface=0.0).correct(ctx, st.pos, st.vel)
    inner = ((pos0 > 3 * H) & (pos0 < 12 * H)).all(1)
    moved = (pos - pos0)[inner]
    assert float(moved.norm(dim=1).max()) > 1e-5 * H
    exact = 0.3 * pos[inner, 1]
    err = (vel[inner, 0] - exact).abs() / (0.3 * moved[:, 1].abs()).clamp_min(1e-30)
    assert float(err.median()) < 0.1  # the velocity moved with the particle (uncorrected: 1)


def test_shifting_leaves_free_surface_particles_in_place():
    """A block with a free surface: particles below the surface threshold are not shifted (they
    would be pushed outwards), interior particles are; with surface=0 the surface moves too."""
    pos = jittered_lattice(10, 2, spacing=H, jitter=0.3, seed=6)
    st = ParticleState.create(pos, 1000.0 * H**2, vel=torch.full_like(pos, 1.0))
    ctx = context(st, dt=0.01)
    surface = ctx.rho / 1000.0 < 0.9
    assert 10 < int(surface.sum()) < st.num_particles // 2
    moved, _ = ParticleShifting(2.0, max_shift=0.5, correct_velocity=False).correct(ctx, st.pos, st.vel)
    step = (moved - st.pos).norm(dim=1)
    assert float(step[surface].max()) == 0.0 and float(step[~surface].max()) > 1e-3 * H
    none, _ = ParticleShifting(2.0, max_shift=0.5, surface=0.0, correct_velocity=False).correct(ctx, st.pos, st.vel)
    outward = ((none - st.pos) * ctx.sums.C).sum(1)  # C points into the fluid: the shift points out
    assert float(outward[surface].max()) < 0 and float((none - st.pos)[surface].norm(dim=1).max()) > 1e-3 * H


def test_shifting_in_a_simulation_only_moves_the_scene_that_asks_for_it():
    parts = batched_and_alone(make_scene("taylor_green_2d", spacing=0.1, shifting=2.0),
                              make_scene("taylor_green_2d", spacing=0.1), 4)
    assert not torch.allclose(parts[0].pos, parts[1].pos, atol=1e-9)  # the shifting made a difference
    with pytest.raises(ValueError, match="coefficient"):
        ParticleShifting(0.0)
    with pytest.raises(ValueError, match="max_shift"):
        ParticleShifting(2.0, max_shift=2.0)
    for bad in ("a", None, float("inf"), float("nan"), True):
        with pytest.raises(ValueError, match="shifting coefficient must be"):
            ParticleShifting(bad)
    with pytest.raises(ValueError, match="viscosity nu must be a finite number"):
        LaminarViscosity(float("inf"))


def _periodic_context(n, dim, shift, vel, jitter=0.0, seed=0):
    """A periodic box of n^dim particles of spacing H moved off its lattice by ``shift`` (in
    spacings) plus a random jitter, with velocities ``vel(pos)``, as a remeshing context."""
    st, dom = periodic_block(n, dim)
    g = torch.Generator().manual_seed(seed)
    pos = st.pos + H * torch.tensor(shift, dtype=torch.float64)  # off the box's cell-centred lattice
    pos = dom.wrap(pos + jitter * H * (2 * torch.rand(pos.shape, generator=g, dtype=torch.float64) - 1))
    st = ParticleState.create(pos, 1000.0 * H**dim, vel=vel(pos))
    ctx = context(st, domain=dom)
    return st, dom, dataclasses.replace(ctx, mean_free=torch.tensor([True]))


def test_m4prime_is_an_interpolating_partition_of_unity():
    q = torch.linspace(-3, 3, 601, dtype=torch.float64)
    assert float(m4prime(torch.tensor(0.0))) == 1 and float(m4prime(torch.tensor(1.0))) == 0
    for x in (0.0, 0.3, 0.77):  # sum over the integer lattice of W(x - k) = 1, and of (x - k) W = 0, (x - k)^2 W = 0
        k = torch.arange(-4, 5, dtype=torch.float64)
        w = m4prime(x - k)
        assert abs(float(w.sum()) - 1) < 1e-14
        assert abs(float(((x - k) * w).sum())) < 1e-14 and abs(float(((x - k) ** 2 * w).sum())) < 1e-14
    assert float(m4prime(q).min()) > -0.08 and float(m4prime(q[q.abs() >= 2]).abs().max()) == 0


def test_remeshing_a_lattice_is_the_identity_and_conserves_momentum_of_a_jittered_cloud():
    def field(p):
        return torch.stack([torch.sin(2 * math.pi * p[:, 1] / (12 * H)), torch.cos(2 * math.pi * p[:, 0] / (12 * H))], 1)

    st, dom, ctx = _periodic_context(12, 2, [0.0, 0.0], field)
    pos, vel = Remeshing(1).correct(ctx, st.pos, st.vel)
    assert torch.allclose(pos, st.pos, atol=1e-12) and torch.allclose(vel, st.vel, atol=1e-12)
    st, dom, ctx = _periodic_context(12, 2, [0.2, 0.4], field, jitter=0.3, seed=4)
    pos, vel = Remeshing(1).correct(ctx, st.pos, st.vel)
    assert torch.allclose((st.mass.unsqueeze(1) * vel).sum(0), (st.mass.unsqueeze(1) * st.vel).sum(0), atol=1e-10)
    axis = H * (torch.arange(12, dtype=torch.float64) + 0.5)
    nodes = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    assert torch.allclose(pos, nodes, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_remeshing_a_shifted_lattice_interpolates_a_smooth_field_to_third_order(dim):
    """Particles on a lattice shifted by a fraction of a spacing carry v = exact(x_p); the node
    velocities converge to exact(x_n) at third order in the spacing (M4' is exact for quadratics)."""
    errors = []
    for n in ((8, 16) if dim == 3 else (16, 32)):
        L = n * H
        def field(p, L=L):
            return torch.stack([torch.sin(2 * math.pi * p[:, a] / L + a) for a in range(dim)], 1)

        st, dom, ctx = _periodic_context(n, dim, [0.3, 0.45, 0.1][:dim], field)
        pos, vel = Remeshing(1).correct(ctx, st.pos, st.vel)
        errors.append(float((vel - field(pos)).abs().max()))
    assert errors[0] / errors[1] > 6, errors  # 8 for third order


def test_remeshing_runs_every_few_steps_and_refuses_scenes_it_cannot_remesh():
    st, dom, ctx = _periodic_context(8, 2, [0.3, 0.3], lambda p: torch.ones_like(p))
    unchanged = Remeshing(3).correct(ctx, st.pos, st.vel)  # step 0 is the first of three
    assert unchanged[0] is st.pos
    pos, _ = Remeshing(3).correct(dataclasses.replace(ctx, step=2), st.pos, st.vel)
    assert not torch.allclose(pos, st.pos)
    with pytest.raises(ValueError, match="fully periodic fluid without walls"):
        Remeshing(1).correct(dataclasses.replace(ctx, mean_free=None), st.pos, st.vel)
    with pytest.raises(ValueError, match="one particle per lattice node"):
        few = ParticleState.create(st.pos[:-1], 1000.0 * H**2)
        few_ctx = dataclasses.replace(context(few, domain=dom), mean_free=torch.tensor([True]))
        Remeshing(1).correct(few_ctx, few.pos, few.vel)
    for bad in (0, -1, 2.5, True, "5"):
        with pytest.raises(ValueError, match="remesh every must be a positive whole number"):
            Remeshing(bad)
    with pytest.raises(ValueError, match="remesh"):
        make_scene("taylor_green_2d", spacing=0.1, remesh=2.5)


def test_remeshing_in_a_simulation_only_moves_the_scene_that_asks_for_it():
    parts = batched_and_alone(make_scene("taylor_green_2d", spacing=0.1, remesh=2),
                              make_scene("taylor_green_2d", spacing=0.1), 4)
    assert not torch.allclose(parts[0].pos, parts[1].pos, atol=1e-9)
    # a scene without the force is not checked either: one particle short of the lattice, which
    # remeshing itself would refuse
    full = make_scene("taylor_green_2d", spacing=0.1)
    other = dataclasses.replace(full, fluid_pos=full.fluid_pos[:-1], fluid_vel=full.fluid_vel[:-1])
    batched_and_alone(make_scene("taylor_green_2d", spacing=0.1, remesh=2), other, 4)


def test_the_first_remeshing_of_an_untouched_scene_lattice_is_the_identity():
    """The nodes are the scene's own cell-centred lattice: at zero velocity nothing moves."""
    scene = make_scene("taylor_green_2d", spacing=0.1, remesh=1)
    scene = dataclasses.replace(scene, fluid_vel=torch.zeros_like(scene.fluid_vel))
    sim = Simulation(scene, source="DI")
    start = sim.state.pos.clone()
    sim.step()
    torch.testing.assert_close(sim.state.pos, start, rtol=0, atol=1e-12)


def test_remeshing_refuses_unequal_masses():
    st, dom, ctx = _periodic_context(8, 2, [0.3, 0.3], lambda p: torch.ones_like(p))
    heavy = st.replace(mass=st.mass * torch.linspace(1, 2, st.mass.numel(), dtype=torch.float64))
    with pytest.raises(ValueError, match="remeshing needs equal particle masses"):
        Remeshing(1).correct(dataclasses.replace(ctx, state=heavy), heavy.pos, heavy.vel)


@pytest.mark.parametrize("source", ["DI", "VD+PS"])
def test_taylor_green_with_remeshing_decays_at_the_exact_rate(source):
    """Regression band of docs/validation.md: at 20 particles per side, 0.5 s, the energy decay
    rate with remeshing every 5 steps within 15 % of 16 pi^2 / Re for DI (measured +0.7 %) and
    30 % for VD+PS (+26 % with the shift solved at x**, +17 % with eq. 19's approximation on the
    neighbourhood of x(t); at 40 particles per side both give +4.2 %, so the gap is this coarse
    resolution's); without it, at least 30 % off."""
    errors = []
    for remesh in (5, 0):
        sim = Simulation(make_scene("taylor_green_2d", spacing=0.05, remesh=remesh), source=source)
        m = sim.state.mass
        e0 = float((m * (sim.state.vel**2).sum(1)).sum())
        sim.run(0.5)
        e = float((m * (sim.state.vel**2).sum(1)).sum()) / e0
        errors.append(-math.log(e) / sim.t / (16 * math.pi**2 / 100) - 1)
    assert abs(errors[0]) < (0.15 if source == "DI" else 0.30) and errors[1] > 0.3, errors


def test_surface_tension_depth_2d_scales_the_cohesion_only():
    """In 2D the cohesion is linear in depth_2d and the curvature term does not see it; the
    default depth is the spacing; in 3D depth_2d changes nothing."""
    from torchsph.forces.surface_tension import normals

    sim = Simulation(make_scene("droplet", spacing=0.04), source="DI")
    sim.step()
    nb, sums = sim._pairs()
    ctx = sim._context(nb, sums, sim._density(sums), 1e-3)
    a = {d: SurfaceTension(0.3, depth_2d=d).acceleration(ctx) for d in (1.0, 2.0, 3.0)}
    torch.testing.assert_close(a[3.0] - a[2.0], a[2.0] - a[1.0])  # linear in the depth
    h = ctx.kernel.h
    torch.testing.assert_close(SurfaceTension(0.3).acceleration(ctx), SurfaceTension(0.3, depth_2d=h).acceleration(ctx))
    curvature = 2 * a[1.0] - a[2.0]  # the part at depth 0
    K = 2 * ctx.rho0 / (ctx.rho[nb.i] + ctx.rho[nb.j]) * sim.state.fluid.to(torch.float64)[nb.j]
    torch.testing.assert_close(curvature, 0.3 * ctx.sums.difference(K, normals(ctx)))
    sim3 = Simulation(make_scene("droplet", dim=3, spacing=0.05), source="DI")
    nb3, sums3 = sim3._pairs()
    ctx3 = sim3._context(nb3, sums3, sim3._density(sums3), 1e-3)
    torch.testing.assert_close(SurfaceTension(0.3, depth_2d=0.01).acceleration(ctx3), SurfaceTension(0.3).acceleration(ctx3))
    for bad in (0.0, -1.0, float("inf"), True, "x"):
        with pytest.raises(ValueError, match="depth_2d must be a positive length"):
            SurfaceTension(0.3, depth_2d=bad)
