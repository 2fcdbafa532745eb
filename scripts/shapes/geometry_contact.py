#!/usr/bin/env python3
"""Does local surface geometry find the fracture surface on shapes a model never saw? A contact
head trained on its own: the learned matcher's per-point descriptors (``--descriptor``: the
frame-averaged point network, the point-pair features of ``matcher.local_geometry``, or both) and
its saliency head, trained by binary cross-entropy against the true contact points
(``losses.contact_labels``, radius 0.04) of a mating (or fracture) root's train split, nothing else
in the loss. Each part sees only itself, so what it learns is what a fracture surface looks like
from the part alone; with ``--cross L`` every point's descriptor then attends, in ``L`` residual
blocks, to the descriptors of the *other* valid parts of its sample (every ``--cross-stride``-th
point of each; the keys are the descriptors before the blocks), so that a point can learn whether
some other part carries a surface that meets it. The descriptors are pose-invariant, so the head
stays invariant to every part's pose.

It is scored as ``scripts/together/contact_transfer.py`` scores the shipped contact heads: per
part, the share of the true contact points among its top ``--fraction`` of points by logit
("contact found", the top set's recall), with the precision of that top set and the contact share
(a random choice's precision), one row per split named in ``--eval`` (``ROOT:SUBSET:SPLIT[:DRAWS]``).

    python -u scripts/shapes/geometry_contact.py --root data/families --descriptor ppf --minutes 30 \\
        --eval data/families:mating:testcat data/families:mating:testfam data/families:mating:heldout data/external:external:test:8 \\
        --out runs/geocontact_ppf/result.json
"""
import argparse
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import write_json  # noqa: E402  (scripts/common.py)
from jax_assembly import geometry as g  # noqa: E402
from jax_assembly import losses  # noqa: E402
from jax_assembly.data import open_dataset  # noqa: E402
from jax_assembly.data.errors import LayoutError  # noqa: E402
from jax_assembly.model import matcher as mm  # noqa: E402
from jax_assembly.train.data import DatasetBatchSource  # noqa: E402


def _labels(batch, radius):
    pts, mask = jnp.asarray(batch["points"]), jnp.asarray(batch["mask"])
    gt = g.apply_pose(jnp.asarray(batch["rot"]), jnp.asarray(batch["trans"]), pts)
    return pts, mask, losses.contact_labels(gt, mask, radius)


def cross_blocks_init(key, cfg, n):
    """``n`` attention blocks of the descriptors' width: the learned matcher's cross-attention
    blocks as :func:`matcher.matcher_init` makes them (each starts near the identity)."""
    return mm.matcher_init(key, dataclasses.replace(cfg, layers=n))["cross"]


def _layer_norm(x, p, eps=1e-5):
    mean, var = jnp.mean(x, -1, keepdims=True), jnp.var(x, -1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["gamma"] + p["beta"]


def _cross_block(p, x_QxD, y_MxD, allowed_QxM):
    """``x`` updated by one masked attention over ``y`` (the matcher's residual block form)."""
    d = x_QxD.shape[-1]
    q, k, v = x_QxD @ p["q"]["w"], y_MxD @ p["k"]["w"], y_MxD @ p["v"]["w"]
    s = jnp.where(allowed_QxM, q @ k.T / np.sqrt(d), -1e9)
    a = jax.nn.softmax(s, -1) * jnp.any(allowed_QxM, -1, keepdims=True)
    h = jnp.concatenate([x_QxD, a @ v], -1)
    h = jax.nn.leaky_relu(_layer_norm(h @ p["m1"]["w"] + p["m1"]["b"], p["ln"]), 0.2)
    return x_QxD + h @ p["m2"]["w"] + p["m2"]["b"]


def _sample_logits(params, pts_PxNx3, mask_P, cfg, stride):
    """The contact logits ``[P, N]`` of one sample: without ``params["xattn"]`` each part's own
    saliency; with it, the descriptors attend to the other valid parts' before the saliency."""
    desc, sal = jax.vmap(lambda p: mm.point_descriptors(params, p, cfg))(pts_PxNx3)
    blocks = params.get("xattn", [])
    if not blocks:
        return sal
    P, N, D = desc.shape
    keys = desc[:, ::stride]
    M = keys.shape[1]
    owner_q, owner_k = jnp.repeat(jnp.arange(P), N), jnp.repeat(jnp.arange(P), M)
    allowed = mask_P.astype(bool)[owner_k][None, :] & (owner_q[:, None] != owner_k[None, :])
    x, y = desc.reshape(P * N, D), keys.reshape(P * M, D)
    for blk in blocks:
        x = _cross_block(blk, x, y, allowed)
    out = x @ params["saliency"]["w"][:, 0] + params["saliency"]["b"][0]
    return out.reshape(P, N)


def _logits(params, pts_BxPxNx3, mask_BxP, cfg, stride=4):
    return jax.vmap(lambda p, m: _sample_logits(params, p, m, cfg, stride))(pts_BxPxNx3, mask_BxP)


def _loss(params, pts, mask, labels, cfg, stride):
    logit = _logits(params, pts, mask, cfg, stride)
    y = labels.astype(logit.dtype)
    bce = jnp.maximum(logit, 0.0) - logit * y + jnp.log1p(jnp.exp(-jnp.abs(logit)))
    m = mask.astype(logit.dtype)[..., None]
    return jnp.sum(bce * m) / jnp.maximum(jnp.sum(m) * pts.shape[2], 1.0)


def score(logits_fn, params, ds, fraction, radius, chunk=16):
    """``(found, precision, share)`` per valid part of ``ds`` (one draw, epoch 0); ``logits_fn``:
    the jitted ``(params, pts_BxPxNx3, mask_BxP) -> logits_BxPxN``, shared by every split and draw."""
    found, prec, share = [], [], []
    for i in range(0, len(ds), chunk):
        batch = ds.batch(np.arange(i, min(i + chunk, len(ds))), epoch=0)
        pts, mask, labels = _labels(batch, radius)
        logit, labels, m = np.asarray(logits_fn(params, pts, mask)), np.asarray(labels), np.asarray(mask, bool)
        k = max(1, int(round(fraction * pts.shape[2])))
        top = np.argsort(-logit, axis=-1)[..., :k]
        hit = np.take_along_axis(labels, top, axis=-1).sum(-1)
        found.append(hit[m] / np.maximum(labels.sum(-1)[m], 1))
        prec.append(hit[m] / k)
        share.append(labels.mean(-1)[m])
    return tuple(np.concatenate(a) for a in (found, prec, share))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="the training root (Breaking Bad layout)")
    p.add_argument("--subset", default="mating")
    p.add_argument("--split", default="train")
    p.add_argument("--points", type=int, default=512, help="points per part (512: the shipped mating models' own)")
    p.add_argument("--descriptor", default="ppf", choices=mm.DESCRIPTORS)
    p.add_argument("--init-encoder", default="", help="a shipped checkpoint (or run) whose encoder starts the point network")
    p.add_argument("--train-edges", action="store_true", help="also train the point network's edge convolutions")
    p.add_argument("--k", type=int, default=16)
    p.add_argument("--channels", type=int, default=16, help="the point network's edge widths (with --init-encoder: the encoder's)")
    p.add_argument("--width", type=int, default=64, help="the point features' width (with --init-encoder: the encoder's)")
    p.add_argument("--dim", type=int, default=32)
    p.add_argument("--cross", type=int, default=0, help="attention blocks over the other parts' descriptors (0: each part alone)")
    p.add_argument("--cross-stride", type=int, default=4, help="every this-many-th point of each other part is a key")
    p.add_argument("--save", default="", help="write the trained head (matcher.save_params .npz) here")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--steps", type=int, default=100000)
    p.add_argument("--minutes", type=float, default=20.0)
    p.add_argument("--radius", type=float, default=0.04)
    p.add_argument("--fraction", type=float, default=0.3)
    p.add_argument("--eval", nargs="+", default=[], metavar="ROOT:SUBSET:SPLIT[:DRAWS]")
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    if args.init_encoder and args.descriptor == "ppf":
        p.error("--init-encoder starts the frame-averaged point network; --descriptor ppf has none")
    evals = []
    for spec in args.eval:
        parts = spec.split(":")
        if len(parts) not in (3, 4):
            p.error(f"--eval {spec!r}: expected ROOT:SUBSET:SPLIT or ROOT:SUBSET:SPLIT:DRAWS")
        if not os.path.isfile(os.path.join(parts[0], f"{parts[1]}.{parts[2]}.txt")):
            p.error(f"--eval {spec!r}: no file {parts[1]}.{parts[2]}.txt under {parts[0]}")
        try:                                                # fail before training, not after it
            open_dataset(parts[0], subset=parts[1], split=parts[2], num_points=args.points)
        except LayoutError as e:
            p.error(f"--eval {spec!r}: {e}")
        evals.append((parts[0], parts[1], parts[2], int(parts[3]) if len(parts) == 4 else 1))

    channels, width, enc_params = args.channels, args.width, None
    if args.init_encoder:                                   # the point network takes the encoder's widths
        import jax_assembly as ja
        enc_params, enc_config = ja.load_checkpoint(args.init_encoder)
        if enc_config.model.encoder != "fa":
            p.error(f"--init-encoder {args.init_encoder}: its encoder is {enc_config.model.encoder!r}, not the frame-averaged one")
        channels, width = enc_config.model.fa_channels, enc_config.model.fa_width
    cfg = mm.MatcherConfig(k=args.k, channels=channels, width=width, dim=args.dim, descriptor=args.descriptor,
                           train_edges=args.train_edges)
    params = mm.matcher_init(jax.random.PRNGKey(args.seed), cfg)
    if enc_params is not None:
        params = mm.init_encoder_from(params, enc_params["gen"]["encoder"])
    keep = {"encoder", "ppf", "proj", "proj_ln", "saliency"}
    params = {k: v for k, v in params.items() if k in keep}
    if args.cross:
        params["xattn"] = cross_blocks_init(jax.random.PRNGKey(args.seed + 1), cfg, args.cross)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(args.lr))
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, pts, mask, labels):
        loss, grads = jax.value_and_grad(_loss)(params, pts, mask, labels, cfg, args.cross_stride)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    ds = open_dataset(args.root, subset=args.subset, split=args.split, num_points=args.points, seed=args.seed,
                      rotation="so3")
    label_fn = jax.jit(lambda pts, mask, rot, trans: losses.contact_labels(g.apply_pose(rot, trans, pts), mask, args.radius))
    doc = {"command": "python scripts/shapes/geometry_contact.py " + " ".join(sys.argv[1:]),
           "config": dataclasses.asdict(cfg), "train_samples": len(ds), "batch": args.batch, "lr": args.lr,
           "init_encoder": args.init_encoder, "cross": args.cross, "cross_stride": args.cross_stride, "fraction": args.fraction, "radius": args.radius,
           "devices": str(jax.devices())}
    curve, window, times, t0, n = [], [], [], time.perf_counter(), 0
    for n, batch in enumerate(DatasetBatchSource(ds, args.batch).iterate(0), 1):
        pts, mask = jnp.asarray(batch["points"]), jnp.asarray(batch["mask"])
        labels = label_fn(pts, mask, jnp.asarray(batch["rot"]), jnp.asarray(batch["trans"]))
        ts = time.perf_counter()
        params, opt_state, loss = step(params, opt_state, pts, mask, labels)
        loss = float(loss)
        if n > 1:
            times.append(time.perf_counter() - ts)
        if not np.isfinite(loss):
            raise SystemExit(f"step {n}: the loss is {loss}; stopping")
        window.append(loss)
        if n % args.log_every == 0:
            curve.append({"step": n, "minutes": round((time.perf_counter() - t0) / 60, 3),
                          "loss": round(float(np.mean(window)), 4)})
            print(curve[-1], flush=True)
            window = []
        if n >= args.steps or time.perf_counter() - t0 > 60 * args.minutes:
            break
    doc.update(steps=n, minutes=round((time.perf_counter() - t0) / 60, 2),
               median_step_seconds=round(float(np.median(times)), 4) if times else None, curve=curve, rows={})
    if args.save:
        mm.save_params(args.save, params, cfg)
    logits_fn = jax.jit(lambda prm, pts, mask: _logits(prm, pts, mask, cfg, args.cross_stride))
    for root, subset, split, draws in evals:
        res = []
        for r in range(draws):
            eds = open_dataset(root, subset=subset, split=split, num_points=args.points, seed=r, rotation="so3")
            res.append(score(logits_fn, params, eds, args.fraction, args.radius))
        found, prec, share = (np.concatenate(a) for a in zip(*res))
        name = f"{os.path.basename(os.path.normpath(root))}:{subset}:{split} ({draws} draws)"
        doc["rows"][name] = dict(parts=int(len(found)), contact_found=float(found.mean()),
                                 top_precision=float(prec.mean()), contact_share=float(share.mean()))
        print(f"{name}: {len(found)} parts, contact found {found.mean():.3f}, precision of the top "
              f"{args.fraction:.0%} {prec.mean():.3f} (contact share {share.mean():.3f})", flush=True)
    write_json(args.out, doc)


if __name__ == "__main__":
    main()
