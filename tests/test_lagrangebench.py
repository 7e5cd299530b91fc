"""LagrangeBench as the client: its Trainer trains and its infer rolls out on the files of each 2D
family, and the padding that gives a dataset one particle count changes none of its features,
losses or predictions of the real particles. Skips where LagrangeBench is not installed
(docs/datasets.md says how to install it)."""

import importlib.util
import json
import math
import os
import shutil
from collections import namedtuple

import numpy as np
import pytest

from torchsph.data import FAMILIES, GenerateConfig, generate

lb = pytest.importorskip("lagrangebench", reason="LagrangeBench is not installed (docs/datasets.md, "
                                                  "'Training with LagrangeBench')")
jax = pytest.importorskip("jax")
h5py = pytest.importorskip("h5py")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROLLOUT = 5  # validation rollout steps
# LagrangeBench picks a case's force file by the folder's name ({2D|3D}_{ABC}_...)
FOLDER = {"dam_break_2d": "2D_DAM", "drop_2d": "2D_DRP", "periodic_box_2d": "2D_PBX", "shear_wave": "2D_SHW",
          "tgv_2d": "2D_TGV", "rpf_2d": "2D_RPF", "ldc_2d": "2D_LDC"}


def _script():
    spec = importlib.util.spec_from_file_location("train_lagrangebench", os.path.join(ROOT, "scripts",
                                                                                      "train_lagrangebench.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _dataset(tmp_path, family, **kw):
    cfg = GenerateConfig(**{**dict(family=family, train=3, valid=1, test=1, frames=6 + ROLLOUT + 2, write_every=2,
                                   dt=0.004, spacing=0.1, batch=5, source="DI"), **kw})
    out = str(tmp_path / f"{FOLDER[family]}_tiny")
    generate(cfg, out, progress=False)
    return out


def test_every_2d_family_is_registered_here():
    two_d = {name for name, fam in FAMILIES.items() if fam.fixed.get("dim", 2) == 2 and not name.endswith("_3d")}
    assert two_d == set(FOLDER)


@pytest.mark.slow
@pytest.mark.parametrize("family", sorted(FOLDER))
def test_trainer_trains_and_infer_rolls_out(tmp_path, family):
    """LagrangeBench's Trainer, batch size 2, at its default neighbour backend: every loss finite,
    the loss on fixed training windows lower after 20 steps than before, and its infer's rollout
    of a validation trajectory finite."""
    out = _dataset(tmp_path, family)
    res = _script().train(out, steps=20, batch_size=2, rollout_steps=ROLLOUT, log=lambda *a: None)
    assert len(res["loss"]) == 21 and all(math.isfinite(x) for x in res["loss"])
    assert res["loss_after"] < res["loss_before"], res
    assert math.isfinite(res["rollout_mse"]) and math.isfinite(res["rollout_mse_untrained"])


def _strip(src: str, dst: str, index: int) -> int:
    """A copy of dataset ``src`` holding only its train and valid trajectory ``index``, without its
    padding; returns the train trajectory's particle count."""
    shutil.copytree(src, dst)
    meta = json.load(open(os.path.join(src, "metadata.json")))
    counts = []
    for split in ("train", "valid"):
        with h5py.File(os.path.join(src, f"{split}.h5")) as f, h5py.File(os.path.join(dst, f"{split}.h5"), "w") as g:
            key = sorted(f.keys())[index if split == "train" else 0]
            ptype = f[key]["particle_type"][:]
            real = ptype != -1
            g.create_dataset("00000/particle_type", data=ptype[real])
            g.create_dataset("00000/position", data=f[key]["position"][:][:, real])
            counts.append(int(real.sum()))
    meta["num_particles_max"] = max(counts)
    json.dump(meta, open(os.path.join(dst, "metadata.json"), "w"))
    return counts[0]


def test_padding_changes_no_feature_loss_or_prediction(tmp_path):
    """The oracle: the same trajectory without its padding, in a dataset of its own count. The
    features, the training loss and the GNS's predictions of the real particles agree; the
    rollout MSE LagrangeBench reports (a mean over every particle of the frame, kinematic ones
    included, as its own padding for the matscipy backend does) is the real particles' MSE times
    their share of the frame."""
    import haiku as hk
    from lagrangebench.train.trainer import _mse

    out = _dataset(tmp_path, "dam_break_2d")
    meta = json.load(open(os.path.join(out, "metadata.json")))
    n_max = meta["num_particles_max"]
    index = int(np.argmin(meta["num_particles_train"]))
    assert meta["num_particles_train"][index] < n_max  # a padded trajectory
    bare = str(tmp_path / "2D_DAM_bare")
    n = _strip(out, bare, index)
    assert n == meta["num_particles_train"][index]

    def setup(root):
        ds = lb.data.H5Dataset("train", root, input_seq_length=6)
        m = ds.metadata
        case = lb.case_builder(box=[hi - lo for lo, hi in m["bounds"]], metadata=m, input_seq_length=6,
                               external_force_fn=ds.external_force_fn)
        return ds, case

    padded_ds, padded_case = setup(out)
    bare_ds, bare_case = setup(bare)
    k = index * (len(padded_ds) // len(meta["num_particles_train"]))  # the first window of that trajectory
    padded, plain = padded_ds[k], bare_ds[0]
    np.testing.assert_array_equal(padded[0][:n], plain[0])
    assert (padded[1][n:] == -1).all()

    def gns(x):
        return lb.models.GNS(particle_dimension=2, latent_size=16, blocks_per_step=2, num_mp_steps=3,
                             particle_type_embedding_size=8)(x)

    model = hk.without_apply_rng(hk.transform_with_state(gns))
    _, f_pad, t_pad, _ = padded_case.allocate(jax.random.PRNGKey(0), padded, noise_std=0.0)
    _, f_bare, t_bare, _ = bare_case.allocate(jax.random.PRNGKey(0), plain, noise_std=0.0)
    params, state = model.init(jax.random.PRNGKey(1), (f_bare, plain[1]))
    compared = []
    for name, value in f_bare.items():  # the per-particle features; the edges enter the predictions below
        if np.ndim(value) and np.shape(value)[0] == n and np.shape(f_pad[name])[0] == n_max:
            np.testing.assert_allclose(np.asarray(f_pad[name])[:n], np.asarray(value), rtol=1e-6, atol=1e-7, err_msg=name)
            compared.append(name)
    assert {"vel_hist", "bound", "force", "abs_pos"} <= set(compared), compared
    for name in t_bare:
        np.testing.assert_allclose(np.asarray(t_pad[name])[:n], np.asarray(t_bare[name]), rtol=1e-6, atol=1e-7)
    pred_pad, _ = model.apply(params, state, (f_pad, padded[1]))
    pred_bare, _ = model.apply(params, state, (f_bare, plain[1]))
    for name in pred_bare:
        np.testing.assert_allclose(np.asarray(pred_pad[name])[:n], np.asarray(pred_bare[name]), rtol=1e-5, atol=1e-6)
    w = namedtuple("loss_weight", "acc vel pos")(1.0, 0.0, 0.0)  # the Trainer's default: the acceleration
    loss_pad, _ = _mse(params, state, f_pad, padded[1], t_pad, model_fn=model.apply, loss_weight=w)
    loss_bare, _ = _mse(params, state, f_bare, plain[1], t_bare, model_fn=model.apply, loss_weight=w)
    assert float(loss_pad) == pytest.approx(float(loss_bare), rel=1e-5)

    # the rollout of the validation trajectory by LagrangeBench's infer, padded and bare
    def rollout_mse(root, case):
        valid = lb.data.H5Dataset("valid", root, input_seq_length=6, extra_seq_length=ROLLOUT)
        metrics = lb.infer(model, case, valid, params=params, state=state, n_rollout_steps=ROLLOUT,
                           cfg_eval_infer={"n_trajs": 1, "batch_size": 1, "metrics": ["mse"], "out_type": "none"})
        return float(next(iter(metrics.values()))["mse"].mean())

    n_valid = meta["num_particles_valid"][0]
    mse_pad, mse_bare = rollout_mse(out, padded_case), rollout_mse(bare, bare_case)
    assert mse_bare > 0
    assert mse_pad == pytest.approx(mse_bare * n_valid / n_max, rel=1e-4)
