#!/usr/bin/env python
"""Train LagrangeBench's GNS on a dataset made by ``torchsph generate --format lagrangebench``,
with LagrangeBench's own case builder, ``Trainer`` and ``infer`` (docs/datasets.md).

    torchsph generate dam_break_2d --out data/2D_DAM_x --train 6 --valid 2 --test 2 --frames 60 \\
        --write-every 2 --dt 0.002 --spacing 0.05 --batch 4 --seed 3 --format lagrangebench
    python scripts/train_lagrangebench.py data/2D_DAM_x --steps 50 --batch-size 2

Prints the training loss at every step, the rollout error of a validation trajectory
(LagrangeBench's ``infer``, its MSE over the rollout) and the time each part took. Needs
LagrangeBench 0.2.0 and JAX (docs/datasets.md says how to install them); the folder's name
must follow LagrangeBench's convention (``2D_DAM_...``, ``2D_TGV_...``) where the case has a
body force, since its loader picks the force file by that name.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import sys
import time


def window_loss(model, case, trainer, params, state, samples) -> float:
    """LagrangeBench's training loss (its ``_mse``: the normalised acceleration error over the
    particles that are not kinematic, i.e. neither walls nor padding), averaged over ``samples``
    taken without noise."""
    import jax
    from lagrangebench.train.trainer import _mse

    total = 0.0
    for sample in samples:
        _, features, target, _ = case.allocate(jax.random.PRNGKey(0), sample, noise_std=0.0)
        value, _ = _mse(params, state, features, sample[1], target, model_fn=model.apply,
                        loss_weight=trainer.loss_weight)
        total += float(value)
    return total / len(samples)


def train(dataset: str, steps: int = 50, batch_size: int = 2, rollout_steps: int = 20, lr: float = 1e-3,
          input_seq_length: int = 6, latent_size: int = 32, num_mp_steps: int = 4, backend: str = "jaxmd_vmap",
          seed: int = 0, held_windows: int = 4, noise_std: float = 3e-4, log=print) -> dict:
    """Train a small GNS on ``dataset`` for ``steps`` steps with LagrangeBench's ``Trainer`` and
    roll it out on a validation trajectory with its ``infer``. Returns ``{"loss": [per step],
    "loss_before", "loss_after" (on ``held_windows`` fixed training windows), "rollout_mse",
    "train_s", "infer_s", ...}``."""
    import haiku as hk
    import jax
    import lagrangebench as lb

    train_ds = lb.data.H5Dataset("train", dataset, input_seq_length=input_seq_length, nl_backend=backend)
    valid_ds = lb.data.H5Dataset("valid", dataset, input_seq_length=input_seq_length,
                                 extra_seq_length=rollout_steps, nl_backend=backend)
    meta = train_ds.metadata
    box = [hi - lo for lo, hi in meta["bounds"]]

    def gns(x):
        return lb.models.GNS(particle_dimension=meta["dim"], latent_size=latent_size, blocks_per_step=2,
                             num_mp_steps=num_mp_steps, particle_type_embedding_size=8)(x)

    model = hk.without_apply_rng(hk.transform_with_state(gns))
    case = lb.case_builder(box=box, metadata=meta, input_seq_length=input_seq_length,
                           external_force_fn=train_ds.external_force_fn,
                           cfg_neighbors={"backend": backend, "multiplier": 1.25})
    trainer = lb.Trainer(
        model, case, train_ds, valid_ds,
        cfg_train={"batch_size": batch_size, "step_max": steps, "num_workers": 0, "noise_std": noise_std,
                   "optimizer": {"lr_start": lr, "lr_final": lr * 0.1, "lr_decay_steps": max(steps, 1)}},
        cfg_eval={"n_rollout_steps": rollout_steps, "train": {"n_trajs": 1, "batch_size": batch_size},
                  "infer": {"batch_size": 1}},
        cfg_logging={"log_steps": 1, "eval_steps": steps + 10, "wandb": False},
        input_seq_length=input_seq_length, seed=seed)
    # the model's initial parameters, made as the Trainer makes them, so that the loss on a fixed
    # set of training windows can be taken before and after training
    held = [train_ds[i] for i in range(0, len(train_ds), max(len(train_ds) // held_windows, 1))][:held_windows]
    key, features, _, _ = case.allocate(jax.random.PRNGKey(seed), held[0])
    params0, state0 = model.init(jax.random.PRNGKey(seed + 1), (features, held[0][1]))
    loss_before = window_loss(model, case, trainer, params0, state0, held)
    t0 = time.perf_counter()
    out = io.StringIO()
    with contextlib.redirect_stdout(out):  # the Trainer prints "<step>, train/loss: <loss>." per step
        params, state, _ = trainer.train(step_max=steps, params=params0, state=state0)
    train_s = time.perf_counter() - t0
    loss = [float(m) for m in re.findall(r"train/loss: ([-+0-9.eEnaif]+)\.\s*$", out.getvalue(), re.M)]
    for k, value in enumerate(loss):
        log(f"step {k:4d}  loss {value:.5g}")
    loss_after = window_loss(model, case, trainer, params, state, held)
    log(f"loss on {len(held)} fixed training windows (no noise): {loss_before:.5g} before, {loss_after:.5g} after")

    def rollout(p, s):
        metrics = lb.infer(model, case, valid_ds, params=p, state=s, n_rollout_steps=rollout_steps,
                           cfg_eval_infer={"n_trajs": 1, "batch_size": 1, "metrics": ["mse"], "out_type": "none"})
        return [float(v["mse"].mean()) for v in metrics.values()]

    mse0 = rollout(params0, state0)  # the untrained model, for scale
    t0 = time.perf_counter()
    mse = rollout(params, state)
    infer_s = time.perf_counter() - t0
    # LagrangeBench's MSE is a mean over every particle of the frame, the kinematic ones (walls,
    # padding) included at zero error: over the trajectory's own particles it is larger by
    # num_particles_max / N
    n_real = meta.get("num_particles_valid", [meta["num_particles_max"]])[0]
    result = dict(loss=loss, loss_before=loss_before, loss_after=loss_after, rollout_mse=mse[0],
                  rollout_mse_unpadded=mse[0] * meta["num_particles_max"] / n_real, rollout_mse_untrained=mse0[0], rollout_steps=rollout_steps, train_s=train_s, infer_s=infer_s,
                  steps=steps, batch_size=batch_size, backend=backend, noise_std=noise_std, jax=jax.__version__,
                  num_particles_max=meta["num_particles_max"])
    log(f"rollout MSE over {rollout_steps} steps of a validation trajectory: {result['rollout_mse']:.4g} as "
        f"LagrangeBench reports it ({meta['num_particles_max']} particles a frame), "
        f"{result['rollout_mse_unpadded']:.4g} over its own {n_real}; untrained: {mse0[0]:.4g}")
    log(f"training {train_s:.1f} s ({steps} steps, batch {batch_size}), rollout {infer_s:.1f} s")
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("dataset", help="a folder written by torchsph generate --format lagrangebench")
    ap.add_argument("--steps", type=int, default=50, help="training steps")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--rollout-steps", type=int, default=20, help="steps of the validation rollout")
    ap.add_argument("--lr", type=float, default=1e-3, help="initial learning rate (decays 10x over the run)")
    ap.add_argument("--backend", default="jaxmd_vmap", choices=["jaxmd_vmap", "jaxmd_scan", "matscipy"],
                    help="LagrangeBench's neighbour-list backend")
    ap.add_argument("--noise-std", type=float, default=3e-4,
                    help="std of the random-walk noise on the input positions (LagrangeBench's default)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    if not os.path.isfile(os.path.join(args.dataset, "metadata.json")):
        ap.error(f"{args.dataset} holds no metadata.json: give a folder written by torchsph generate")
    for name in ("steps", "batch_size", "rollout_steps"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        import lagrangebench  # noqa: F401
    except ImportError:
        ap.error("LagrangeBench is not installed: see docs/datasets.md, 'Training with LagrangeBench'")
    if not args.noise_std >= 0:
        ap.error(f"--noise-std must be >= 0, got {args.noise_std}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        ap.error(f"--lr must be a finite number > 0, got {args.lr}")
    meta = json.load(open(os.path.join(args.dataset, "metadata.json")))
    if not meta.get("num_trajs_valid"):
        ap.error(f"{args.dataset} has no validation trajectory to roll out: generate it with --valid 1 or more")
    if meta["sequence_length_train"] + 1 < 6 + args.rollout_steps:
        ap.error(f"--rollout-steps {args.rollout_steps} with 6 input frames needs trajectories of "
                 f"{6 + args.rollout_steps} frames; these have {meta['sequence_length_train'] + 1}")
    result = train(args.dataset, args.steps, args.batch_size, args.rollout_steps, args.lr, backend=args.backend,
                   seed=args.seed, noise_std=args.noise_std)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
