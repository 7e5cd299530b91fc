import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from torchsph.data import (FAMILIES, Family, GenerateConfig, TrajectoryDataset, collate, generate, register_family,
                           shard_path)

h5py = pytest.importorskip("h5py")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TINY = dict(family="dam_break_2d", train=3, valid=1, test=1, frames=4, write_every=2, dt=0.004, spacing=0.1, batch=2)


def make(tmp_path, name="data", **kw):
    cfg = GenerateConfig(**{**TINY, **kw})
    out = str(tmp_path / name)
    return cfg, out, generate(cfg, out, progress=False)


def shard(out, split, i):
    with np.load(shard_path(out, split, i)) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("fmt", ["lagrangebench", "gns", "native"])
def test_round_trip(tmp_path, fmt):
    cfg, out, summary = make(tmp_path, format=fmt)
    assert summary["kept"] == {"train": 3, "valid": 1, "test": 1}
    ds = TrajectoryDataset(out, "train", input_seq_length=2)
    assert len(ds) == 3 * (4 - 2)
    window, target, kind = ds[1]  # trajectory 0, frames 1-2 -> 3
    sh = shard(out, "train", 0)
    np.testing.assert_array_equal(window.numpy(), sh["position"][1:3])
    np.testing.assert_array_equal(target.numpy(), sh["position"][3])
    fluid_type = {"lagrangebench": 0, "gns": 5, "native": 0}[fmt]
    assert ((kind.numpy() == fluid_type) == (sh["kind"] == 0)).all()
    assert window.dtype == torch.float32 and window.shape == (2, sh["kind"].shape[0], 2)


def test_a_dataloader_batches_trajectories_of_different_sizes_with_collate(tmp_path):
    """The oracle: each item of the batch, cut out of the batched tensors by its batch index."""
    cfg, out, _ = make(tmp_path, format="native")
    ds = TrajectoryDataset(out, "train", input_seq_length=2)
    sizes = sorted(ds[i][1].shape[0] for i in range(len(ds)))
    assert len(set(sizes)) > 1  # the family samples the column's size
    seen = 0
    for window, target, kind, batch in torch.utils.data.DataLoader(ds, batch_size=4, collate_fn=collate):
        assert window.shape[1] == target.shape[0] == kind.shape[0] == batch.shape[0]
        assert torch.all(batch[1:] >= batch[:-1])
        for k in range(int(batch.max()) + 1):
            w, t, c = ds[seen + k]
            rows = batch == k
            assert torch.equal(window[:, rows], w) and torch.equal(target[rows], t) and torch.equal(kind[rows], c)
        seen += int(batch.max()) + 1
    assert seen == len(ds)
    shuffled = [int(n) for *_, batch in torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, collate_fn=collate)
                for n in torch.bincount(batch)]
    assert sorted(shuffled) == sizes
    with pytest.raises(ValueError, match="at least one item"):
        collate([])


def test_lagrangebench_layout_and_metadata(tmp_path):
    cfg, out, _ = make(tmp_path)
    meta = json.load(open(os.path.join(out, "metadata.json")))
    real = {s: [shard(out, s, i)["kind"].shape[0] for i in range(n)] for s, n in (("train", 3), ("valid", 1), ("test", 1))}
    assert len(set(sum(real.values(), []))) > 1  # the family samples the column's size: padding is needed
    assert meta["num_particles_max"] == max(sum(real.values(), [])) and meta["pad_type"] == -1
    assert all(meta[f"num_particles_{s}"] == real[s] for s in real)
    with h5py.File(os.path.join(out, "train.h5"), "r") as f:  # the way LagrangeBench reads it
        assert sorted(f.keys()) == ["00000", "00001", "00002"]
        for i in range(3):
            g = f[f"{i:05d}"]
            assert set(g.keys()) == {"particle_type", "position"}
            pos, ptype = g["position"], g["particle_type"][:]
            assert pos.dtype == np.float32 and pos.compression == "gzip" and pos.shape == (4, meta["num_particles_max"], 2)
            n = real["train"][i]
            np.testing.assert_array_equal(pos[:, :n], shard(out, "train", i)["position"])
            assert (ptype[n:] == -1).all() and (ptype[:n] >= 0).all()  # padding at the end, as LagrangeBench pads
            pads = pos[:, n:]
            assert (pads == pads[:1]).all()  # at rest
            # brute force: no padding particle within a connectivity radius of a real particle
            # in any frame, or of another padding particle
            r = meta["default_connectivity_radius"]
            real_xy = pos[:, :n].reshape(-1, 2)
            assert np.linalg.norm(pads[0][:, None, :] - real_xy[None, :, :], axis=-1).min() > r
            d = np.linalg.norm(pads[0][:, None, :] - pads[0][None, :, :], axis=-1)
            np.fill_diagonal(d, np.inf)
            assert d.min() > r
            # and past the box's extent on the last axis, where LagrangeBench's cell list hashes no cell
            lo, hi = meta["bounds"][1]
            assert (pads[0, :, 1] > max(hi, hi - lo)).all()
    for key in ("case", "solver", "dim", "dx", "dt", "write_every", "t_end", "sequence_length_train",
                "sequence_length_test", "num_trajs_train", "num_trajs_test", "num_particles_max",
                "periodic_boundary_conditions", "bounds", "default_connectivity_radius", "vel_mean", "vel_std",
                "acc_mean", "acc_std"):
        assert key in meta, key
    assert meta["dt"] == 0.004 and meta["write_every"] == 2 and meta["frame_dt"] == pytest.approx(0.008)
    assert meta["t_end"] == pytest.approx(3 * 0.008) and meta["sequence_length_train"] == 3
    assert meta["num_trajs_train"] == 3 and meta["num_trajs_test"] == 1 and meta["dim"] == 2
    assert meta["periodic_boundary_conditions"] == [False, False]
    # statistics: finite differences of the stored train frames, fluid particles only
    vel, acc = [], []
    for i in range(3):
        sh = shard(out, "train", i)
        x = sh["position"][:, sh["kind"] == 0].astype(np.float64)
        v = x[1:] - x[:-1]
        vel.append(v.reshape(-1, 2))
        acc.append((v[1:] - v[:-1]).reshape(-1, 2))
    vel, acc = np.concatenate(vel), np.concatenate(acc)
    np.testing.assert_allclose(meta["vel_mean"], vel.mean(0), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(meta["vel_std"], vel.std(0), rtol=1e-6)
    np.testing.assert_allclose(meta["acc_std"], acc.std(0), rtol=1e-6)


@pytest.mark.parametrize("bounds", [[[-0.2, 2.2], [-0.2, 1.8]], [[0.0, 1.0], [0.0, 0.5], [-0.1, 0.3]],
                                    [[0.0, 0.1], [0.0, 0.1]]])
def test_padding_positions_are_out_of_reach(bounds):
    """Brute force, in 2D and 3D and in a box narrower than the pads' lattice: every pad is more
    than a connectivity radius from every point of the box and from every other pad, and its
    last coordinate lies past the box's extent on that axis (out of LagrangeBench's cell list)."""
    from torchsph.data.formats import pad_positions

    r = 0.075
    meta = dict(bounds=bounds, default_connectivity_radius=r, periodic_boundary_conditions=[False] * len(bounds))
    pads = pad_positions(500, meta)
    lo, hi = np.array(bounds).T
    assert pads.shape == (500, len(bounds)) and np.isfinite(pads).all()
    inside = np.random.default_rng(0).uniform(lo, hi, size=(4000, len(bounds)))
    corners = np.array(np.meshgrid(*bounds)).reshape(len(bounds), -1).T
    box = np.concatenate([inside, corners])
    assert np.linalg.norm(pads[:, None] - box[None], axis=-1).min() > r
    d = np.linalg.norm(pads[:, None] - pads[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() > r
    assert (pads[:, -1] > max(hi[-1], hi[-1] - lo[-1])).all()


def test_padding_refused_where_it_cannot_be_hidden():
    """A periodic dataset of trajectories of different sizes: LagrangeBench wraps every axis, so
    no place is far from the fluid. One count, or no periodic axis, needs nothing refused."""
    from torchsph.data.formats import check_padding

    meta = dict(num_particles_train=[10, 12], num_particles_valid=[11], num_particles_test=[],
                periodic_boundary_conditions=[True, False])
    with pytest.raises(ValueError, match="10 to 12 particles and the domain is periodic.*--format native or gns"):
        check_padding(meta)
    check_padding({**meta, "num_particles_train": [11, 11]})
    check_padding({**meta, "periodic_boundary_conditions": [False, False]})


def test_periodic_statistics_use_the_minimum_image(tmp_path):
    cfg, out, _ = make(tmp_path, family="periodic_box_2d", spacing=0.1, dt=0.01, frames=6, write_every=5,
                       format="gns", train=1, valid=0, test=0)
    meta = json.load(open(os.path.join(out, "metadata.json")))
    assert meta["periodic_boundary_conditions"] == [True, True]
    # a displacement across the period would be ~1 m; per frame the fluid moves < 0.05 m
    assert max(meta["vel_std"]) < 0.05
    with np.load(os.path.join(out, "train.npz"), allow_pickle=True) as z:
        pos, kind = z["simulation_trajectory_0"]
    assert pos.shape[0] == 6 and (kind == 5).all()


def test_statistics_of_known_motion():
    """Uniform motion along x (one period wrap included), none along y: vel std along y is 0 and
    is stored as 1; acceleration is 0 everywhere; the wrap does not show as a jump."""
    from torchsph.data import statistics

    t = np.arange(5, dtype=np.float64)[:, None, None]
    x0 = np.array([[0.1, 0.5], [0.7, 0.2], [0.95, 0.9]])[None]
    pos = x0 + t * np.array([0.1, 0.0])
    pos[..., 0] %= 1.0
    sh = dict(position=pos.astype(np.float32), kind=np.array([0, 0, 1]), lower=np.array([0.0, 0.0]),
              upper=np.array([1.0, 1.0]), periodic=np.array([True, False]))
    st = statistics([sh])
    np.testing.assert_allclose(st["vel_mean"], [0.1, 0.0], atol=1e-6)
    assert st["vel_std"][1] == 1.0 and st["acc_std"] == [1.0, 1.0]
    assert st["vel_std"][0] == 1.0  # every fluid particle moves exactly 0.1 per frame: std 0 -> 1


def test_deterministic_and_independent_of_batch(tmp_path):
    _, a, _ = make(tmp_path, "a", batch=2)
    _, b, _ = make(tmp_path, "b", batch=2)
    _, c, _ = make(tmp_path, "c", batch=3)
    for split, n in (("train", 3), ("valid", 1), ("test", 1)):
        for i in range(n):
            sa, sb, sc = shard(a, split, i), shard(b, split, i), shard(c, split, i)
            np.testing.assert_array_equal(sa["position"], sb["position"])
            np.testing.assert_allclose(sa["position"], sc["position"], rtol=0, atol=1e-5)
            assert str(sa["params"]) == str(sb["params"])
    # identical files, not only identical arrays
    import hashlib

    for name in ("train.h5", "valid.h5", "metadata.json", "shards/train/00000.npz", "shards/test/00000.npz"):
        digest = [hashlib.sha256(open(os.path.join(d, name), "rb").read()).hexdigest() for d in (a, b)]
        assert digest[0] == digest[1], name
    ma = json.load(open(os.path.join(a, "metadata.json")))
    assert ma["config_hash"] == json.load(open(os.path.join(c, "metadata.json")))["config_hash"]
    assert ma["versions"]["torchsph"] and ma["seed"] == 0


def test_quarantine_replaces_blown_up_members(tmp_path):
    """A family whose members sometimes get a gravity of 1e5: those blow up, are quarantined
    with their reason, and fresh seeds fill the dataset to the size asked for."""
    register_family(Family("test_unstable", "dam_break_2d",
                           lambda r: dict(g=2e4 if r.uniform() < 0.5 else 9.81),
                           fixed=dict(tank_length=2.0, tank_height=1.6, closed=True, width=0.4, height=0.5)))
    try:
        cfg, out, summary = make(tmp_path, family="test_unstable", train=4, valid=0, test=0, batch=4, frames=3,
                                 write_every=3)
    finally:
        FAMILIES.pop("test_unstable")
    assert summary["kept"]["train"] == 4
    q = summary["quarantined"]
    assert q and all(e["params"]["g"] == 2e4 for e in q)
    assert all(("speed" in e["reason"]) or ("left the domain" in e["reason"]) or ("density" in e["reason"])
               or ("NaN" in e["reason"]) for e in q)
    manifest = json.load(open(os.path.join(out, "manifest_rank0.json")))
    assert all(v["params"]["g"] == 9.81 for v in manifest["completed"].values())


def cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "torchsph", "generate", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


GEN_ARGS = ["dam_break_2d", "--train", "6", "--valid", "0", "--test", "0", "--frames", "6", "--write-every", "3",
            "--dt", "0.004", "--spacing", "0.08", "--batch", "1", "--quiet"]


def test_resume_after_a_killed_run(tmp_path):
    full = tmp_path / "full"
    assert cli(*GEN_ARGS, "--out", str(full)).wait(timeout=600) == 0
    part = tmp_path / "part"
    proc = cli(*GEN_ARGS, "--out", str(part))
    deadline = time.time() + 300
    while time.time() < deadline and not (part / "shards" / "train" / "00001.npz").exists():
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = sorted(os.listdir(part / "shards" / "train"))
    assert "00001.npz" in done_before and "00005.npz" not in done_before  # killed mid-way
    assert cli(*GEN_ARGS, "--out", str(part)).wait(timeout=600) == 0
    # every shard, and no temporary file of the killed run left behind (the rerun rewrote it)
    assert sorted(os.listdir(part / "shards" / "train")) == [f"{i:05d}.npz" for i in range(6)]
    for i in range(6):
        np.testing.assert_array_equal(shard(str(full), "train", i)["position"], shard(str(part), "train", i)["position"])
    with h5py.File(full / "train.h5", "r") as f, h5py.File(part / "train.h5", "r") as g:
        for key in f:
            np.testing.assert_array_equal(f[key]["position"][:], g[key]["position"][:])


def test_torchrun_two_processes_equal_one(tmp_path):
    args = ["dam_break_2d", "--train", "3", "--valid", "1", "--test", "0", "--frames", "4", "--write-every", "2",
            "--dt", "0.004", "--spacing", "0.1", "--batch", "1", "--quiet"]
    one = tmp_path / "one"
    assert cli(*args, "--out", str(one)).wait(timeout=600) == 0
    two = tmp_path / "two"
    env = dict(os.environ, TORCHSPH_DIST_BACKEND="gloo", OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           "-m", "torchsph", "generate", *args, "--out", str(two)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (two / "manifest_rank0.json").exists() and (two / "manifest_rank1.json").exists()
    m0 = json.load(open(two / "manifest_rank0.json"))["completed"]
    m1 = json.load(open(two / "manifest_rank1.json"))["completed"]
    assert m0 and m1 and not set(m0) & set(m1)  # the work was split
    for split, n in (("train", 3), ("valid", 1)):
        for i in range(n):
            np.testing.assert_allclose(shard(str(one), split, i)["position"], shard(str(two), split, i)["position"],
                                       rtol=0, atol=1e-5)
    a = json.load(open(one / "metadata.json"))
    b = json.load(open(two / "metadata.json"))
    np.testing.assert_allclose(a["vel_std"], b["vel_std"], rtol=1e-4)


def test_a_family_name_is_registered_once():
    with pytest.raises(ValueError, match="^family 'dam_break_2d' is already registered; pick another name$"):
        register_family(Family("dam_break_2d", "drop", lambda r: {}))
    assert FAMILIES["dam_break_2d"].scene == "dam_break_2d"


def test_bad_config():
    with pytest.raises(ValueError, match="unknown family 'dambreak'"):
        GenerateConfig(family="dambreak")
    with pytest.raises(ValueError, match="unknown format 'hdf'"):
        GenerateConfig(family="dam_break_2d", format="hdf")
    for flag, value, least in (("frames", 1, 2), ("write_every", 0, 1), ("batch", 0, 1)):
        with pytest.raises(ValueError, match=f"--{flag.replace('_', '-')} must be >= {least}"):
            GenerateConfig(family="dam_break_2d", **{flag: value})


def test_other_configuration_in_the_same_folder_is_refused(tmp_path):
    make(tmp_path)
    with pytest.raises(ValueError, match="made with other settings \\(--seed 0 -> 1\\)"):
        make(tmp_path, seed=1)


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_every_family_samples_a_scene(name):
    import numpy as np

    from torchsph import make_scene

    fam = FAMILIES[name]
    params = fam.params(np.random.default_rng(0), None)
    scene = make_scene(fam.scene, **params)
    assert scene.num_fluid > 0


def test_relaxation_moves_particles_but_keeps_the_initial_velocity(tmp_path):
    _, plain, _ = make(tmp_path, "plain", family="periodic_box_2d", train=1, valid=0, test=0, spacing=0.1, dt=0.01)
    _, relaxed, _ = make(tmp_path, "relaxed", family="periodic_box_2d", train=1, valid=0, test=0, spacing=0.1,
                         dt=0.01, relax_steps=3)
    a, b = shard(plain, "train", 0), shard(relaxed, "train", 0)
    assert not np.array_equal(a["position"][0], b["position"][0])
    np.testing.assert_array_equal(a["velocity"][0], b["velocity"][0])
    with pytest.raises(ValueError, match="nothing to generate"):
        GenerateConfig(family="dam_break_2d", train=0, valid=0, test=0)


def _load_force_fn(path):
    """force.py's force_fn, with numpy standing in for jax.numpy."""
    import types

    src = open(path).read().replace("import jax.numpy as jnp", "import numpy as jnp")
    mod = types.ModuleType("force_module")
    exec(compile(src, path, "exec"), mod.__dict__)
    return mod.force_fn


@pytest.mark.parametrize("family, force", [("dam_break_2d", lambda r: [0.0, -9.81]),
                                           ("rpf_2d", lambda r: [1.0 if r[1] < 1.0 else -1.0, 0.0]),
                                           ("ldc_2d", None), ("tgv_2d", None)])
def test_lagrangebench_force_file_and_moving_wall_types(tmp_path, family, force):
    """A body-force family writes force.py (LagrangeBench's loader needs it for DAM and RPF),
    evaluating to the simulated acceleration; the cavity's lid particles are MOVING_WALL = 2."""
    cfg, out, _ = make(tmp_path, family=family, spacing=0.1 if family != "rpf_2d" else 0.1, train=1, valid=1,
                       test=1, frames=3, batch=3)
    path = os.path.join(out, "force.py")
    if force is None:
        assert not os.path.exists(path)
    else:
        fn = _load_force_fn(path)
        for r in ([0.3, 0.2], [0.5, 1.5]):
            np.testing.assert_allclose(np.asarray(fn(np.array(r))), force(r))
    with h5py.File(os.path.join(out, "train.h5")) as f:
        types = set(np.unique(f["00000/particle_type"][:]).tolist()) - {-1}  # less the padding
    assert types == {"ldc_2d": {0, 1, 2}, "dam_break_2d": {0, 1}, "rpf_2d": {0}, "tgv_2d": {0}}[family]


@pytest.mark.parametrize("family, folder", [("dam_break_2d", "2D_DAM_tiny"), ("rpf_2d", "2D_RPF_tiny"),
                                            ("ldc_2d", "2D_LDC_tiny"), ("tgv_2d", "2D_TGV_tiny")])
def test_lagrangebench_loads_the_files(tmp_path, family, folder):
    """LagrangeBench's own loader and case builder take each family's files in a folder named by
    its convention (skips where LagrangeBench is not installed)."""
    lb = pytest.importorskip("lagrangebench", reason="LagrangeBench is not installed (docs/datasets.md)")
    cfg, out, _ = make(tmp_path, name=folder, family=family, train=2, valid=1, test=1, frames=10, batch=2,
                       spacing=0.1)
    ds = lb.data.H5Dataset("train", out, input_seq_length=6)
    pos, types = ds[0]
    assert pos.shape[1] == 7 and np.isfinite(pos).all()
    if family in ("dam_break_2d", "rpf_2d"):
        assert ds.external_force_fn is not None
    # the case builder allocates a neighbour list and features from a sample, as training does
    import jax

    bounds = np.array(ds.metadata["bounds"])
    case = lb.case_builder(box=bounds[:, 1] - bounds[:, 0], metadata=ds.metadata, input_seq_length=6,
                           external_force_fn=ds.external_force_fn, noise_std=0.0)
    key, features, target, neighbors = case.allocate(jax.random.PRNGKey(0), (pos, types))
    assert not bool(neighbors.did_buffer_overflow)
    assert all(np.isfinite(np.asarray(v)).all() for v in features.values())


def _gns_loader():
    """The data loader of the GNS trainer (geoelements/gns, a checkout on PYTHONPATH; it is not on
    PyPI, where a package of the same name is something else)."""
    try:
        from gns import data_loader
    except ImportError:
        data_loader = None
    if not hasattr(data_loader, "SamplesDataset"):
        pytest.skip("the GNS trainer's loader (geoelements/gns, gns/data_loader.py) is not importable: "
                    "put a checkout of it on PYTHONPATH")
    return data_loader


def test_gns_loader_batches_trajectories_of_different_sizes(tmp_path):
    """GNS's own loader takes our npz with trajectories of different sizes: its collate
    concatenates the windows along the particle axis, and every window comes back whole."""
    dl = _gns_loader()
    cfg, out, _ = make(tmp_path, format="gns", frames=8)
    ours = TrajectoryDataset(out, "train", input_seq_length=6)
    sizes = set()
    for (pos, ptype, n_per), label in dl.get_data_loader_by_samples(os.path.join(out, "train.npz"), 6, batch_size=3,
                                                                   shuffle=False):
        assert pos.shape[0] == ptype.shape[0] == label.shape[0] == int(n_per.sum())
        sizes.update(n_per.tolist())
    assert len(sizes) > 1
    first = next(iter(dl.SamplesDataset(os.path.join(out, "train.npz"), 6)))
    window, target, kind = ours[0]
    np.testing.assert_array_equal(first[0][0], window.numpy().transpose(1, 0, 2))
    np.testing.assert_array_equal(first[1], target.numpy())
    np.testing.assert_array_equal(first[0][1], kind.numpy())


def test_the_bounds_hold_every_member_of_a_family_whose_domain_varies(tmp_path):
    """The drops size their domain by the drop height: the metadata's box is the union of the
    members' domains, so that it holds every particle of every trajectory (LagrangeBench's
    cell list drops what lies past it), and the padding sits past all of them."""
    cfg, out, _ = make(tmp_path, family="drop_2d", spacing=0.06, train=3, valid=1, test=1, frames=3, batch=5)
    meta = json.load(open(os.path.join(out, "metadata.json")))
    uppers = {float(shard(out, s, i)["upper"][1]) for s, n in (("train", 3), ("valid", 1), ("test", 1))
              for i in range(n)}
    assert len(uppers) > 1 and meta["bounds"][1][1] == max(uppers)
    lo, hi = np.array(meta["bounds"]).T
    with h5py.File(os.path.join(out, "train.h5"), "r") as f:
        for key in f:
            pos, ptype = f[key]["position"][:], f[key]["particle_type"][:]
            real = pos[:, ptype != -1]
            assert (real >= lo - 1e-6).all() and (real <= hi + 1e-6).all()
            if (ptype == -1).any():
                assert pos[:, ptype == -1, 1].min() > hi[1] + meta["default_connectivity_radius"]
