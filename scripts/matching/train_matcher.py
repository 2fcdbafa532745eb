#!/usr/bin/env python3
"""Train the learned matcher (jax_assembly.model.matcher) on a benchmark's train split: Adam on
``matcher.matcher_loss`` (the assignment's cross-entropy with its "no partner" slot, the saliency's
and the touch score's binary cross-entropies, all labelled by the ground truth alone), batches of
the split as the training loader gives them (points resampled and every piece turned uniformly at
random each epoch). Stops after ``--steps`` or ``--minutes``, whichever comes first; the parameters
(``--out``, a small ``.npz``) and the loss curve (``--curve``, JSON: the mean of every
``--log-every`` steps, with wall time) are written every ``--save-every`` steps, so a run cut short
is still usable. ``--fixed`` draws the points and poses once and cycles those batches (a probe a
network can memorise: failing it is an optimisation or capacity fault, not one of generalisation);
``--true-candidates`` gives the assignment each piece's true contact points as its candidates.

    python -u scripts/matching/train_matcher.py --minutes 35 --out runs/matcher/matcher.npz --curve docs/results/matching/matcher_train.json

``--init-encoder fracture`` starts the point network from a shipped checkpoint's encoder (its widths
must be the matcher's: ``--k 16 --channels 16 --width 64`` for ``fracture``).
"""
import argparse
import dataclasses
import itertools
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import write_json  # noqa: E402  (scripts/common.py)
from jax_assembly import presets
from jax_assembly.model import matcher as mm
from jax_assembly.train.data import DatasetBatchSource, ensure_benchmark, open_split


def make_step(cfg, opt, true_candidates=False):
    """The jitted training step ``(params, opt_state, batch arrays) -> (params, opt_state, loss, parts)``;
    ``true_candidates``: the candidates are each piece's true contact points (``matcher.contact_candidates``)."""
    @jax.jit
    def step(params, opt_state, pts, mask, rot, trans):
        cand = None
        if true_candidates:
            cand = jax.vmap(lambda *a: mm.contact_candidates(*a, cfg.candidates, cfg.eps))(pts, mask, rot, trans)
        (loss, parts), grads = jax.value_and_grad(mm.matcher_loss, has_aux=True)(params, pts, mask, rot, trans, cfg, cand)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, parts
    return step


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="fracture")
    p.add_argument("--root", default="", help="the benchmark's folder (default: the preset's)")
    p.add_argument("--split", default="train")
    p.add_argument("--limit", type=int, default=0, help="use only the first LIMIT shapes of the split, all their samples (0: all)")
    p.add_argument("--points", type=int, default=0,
                   help="points sampled per piece (0: the preset's data.num_points)")
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=100000)
    p.add_argument("--minutes", type=float, default=35.0)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--clip", type=float, default=1.0, help="global gradient-norm clip")
    p.add_argument("--k", type=int, default=16)
    p.add_argument("--channels", type=int, default=16)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--dim", type=int, default=32)
    p.add_argument("--layers", type=int, default=1)
    p.add_argument("--candidates", type=int, default=64)
    p.add_argument("--distance-bins", type=int, default=0, help="geometric self-attention: Gaussian bins of the candidates' distances (0: off)")
    p.add_argument("--distance-max", type=float, default=1.0, help="largest bin centre of --distance-bins")
    p.add_argument("--descriptor", default="fa", choices=mm.DESCRIPTORS, help="point descriptors (MatcherConfig.descriptor)")
    p.add_argument("--w-unmatched", type=float, default=1.0, help="weight of the rows without a partner (their target: the slot)")
    p.add_argument("--train-edges", action="store_true", help="also train the point network's edge convolutions")
    p.add_argument("--fixed", action="store_true",
                   help="draw the split's points and poses once (epoch 0) and cycle those batches: a probe that can be memorised")
    p.add_argument("--true-candidates", action="store_true",
                   help="candidates: each piece's true contact points (matcher.contact_candidates), not the saliency's top K")
    p.add_argument("--init-encoder", default="", help="a shipped checkpoint (or run) whose encoder starts the point network")
    p.add_argument("--log-every", type=int, default=20)
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/matcher/matcher.npz")
    p.add_argument("--curve", default="")
    args = p.parse_args()

    data = presets.get(args.preset).data
    if args.root:
        data = dataclasses.replace(data, root=args.root)
    if args.points:
        data = dataclasses.replace(data, num_points=args.points)
    if not os.path.isfile(os.path.join(data.root, f"{data.subset_name}.{args.split}.txt")):
        ensure_benchmark(data)
    ds = open_split(data, args.split, seed=args.seed, limit=args.limit)
    cfg = mm.MatcherConfig(k=args.k, channels=args.channels, width=args.width, dim=args.dim, layers=args.layers,
                           candidates=args.candidates, train_edges=args.train_edges,
                           distance_bins=args.distance_bins, distance_max=args.distance_max,
                           descriptor=args.descriptor, w_unmatched=args.w_unmatched)
    params = mm.matcher_init(jax.random.PRNGKey(args.seed), cfg)
    if args.init_encoder and args.descriptor == "ppf":
        p.error("--init-encoder starts the frame-averaged point network; --descriptor ppf has none (fa+ppf has one)")
    if args.init_encoder:
        import jax_assembly as ja
        enc_params, _ = ja.load_checkpoint(args.init_encoder)
        params = mm.init_encoder_from(params, enc_params["gen"]["encoder"])
    opt = optax.chain(optax.clip_by_global_norm(args.clip), optax.adam(args.lr))
    opt_state = opt.init(params)
    step = make_step(cfg, opt, args.true_candidates)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    curve, window, t0, compile_s = [], [], time.perf_counter(), None
    doc = {"command": "python scripts/matching/train_matcher.py " + " ".join(sys.argv[1:]),
           "config": dataclasses.asdict(cfg), "preset": args.preset, "split": args.split, "samples": len(ds),
           "batch": args.batch, "lr": args.lr, "init_encoder": args.init_encoder, "devices": str(jax.devices())}

    def save(n):
        mm.save_params(args.out, params, cfg)
        if args.curve:
            write_json(args.curve, dict(doc, steps=n, minutes=(time.perf_counter() - t0) / 60,
                                        compile_seconds=compile_s, curve=curve))

    n = 0
    if args.fixed:
        batches = itertools.cycle(list(ds.batches(args.batch, 0, drop_last=True)))
    else:
        batches = DatasetBatchSource(ds, args.batch).iterate(0)
    for n, batch in enumerate(batches, 1):
        arrays = [jnp.asarray(batch[k]) for k in ("points", "mask", "rot", "trans")]
        ts = time.perf_counter()
        params, opt_state, loss, parts = step(params, opt_state, *arrays)
        loss = float(loss)
        if compile_s is None:
            compile_s = time.perf_counter() - ts
        if not np.isfinite(loss):
            raise FloatingPointError(f"loss {loss} at step {n}")
        window.append([loss] + [float(parts[k]) for k in ("match", "match_pos", "saliency", "touch")])
        if n % args.log_every == 0:
            mean = np.mean(window, 0)
            curve.append({"step": n, "minutes": (time.perf_counter() - t0) / 60, "loss": mean[0], "match": mean[1],
                          "match_pos": mean[2], "saliency": mean[3], "touch": mean[4]})
            window = []
            print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in curve[-1].items()}), flush=True)
        if n % args.save_every == 0:
            save(n)
        if n >= args.steps or time.perf_counter() - t0 > 60 * args.minutes:
            break
    save(n)
    print(f"{n} steps in {(time.perf_counter() - t0) / 60:.1f} min; params -> {args.out}", flush=True)


if __name__ == "__main__":
    main()
