#!/usr/bin/env python3
"""Does the release's network learn the overfit probe? Its network and losses through this
project's port of its training step, beside this project's paper preset, on ``presets.probe``.

Usage (from the repository root, in this project's environment; no torch)::

    python scripts/release/probe.py --net release --steps 300 --out docs/results/release/probe_release.json
    python scripts/release/probe.py --net paper --steps 300 --set model.norm=batch \
        --out docs/results/release/probe_paper_bn.json
    python scripts/release/probe.py --plot docs/results/release/probe_release.json \
        docs/results/release/probe_paper_bn.json --png docs/results/release/probe.png

Both nets see the probe's batches (``presets.probe``: 8 two-part samples of a Bracket and a Mug,
fresh point samples and SO(3) rotations every step, 512 points) and the probe's optimiser (Adam,
peak rate 1e-3 -- the release's configured rate --, 50-step warm-up, cosine decay to 1 %, no
clipping), for ``--steps`` steps, and are evaluated as ``bin/eval --split train --repeats 4``
evaluates the probe: the same 8 samples with other points and rotations (seed 12345), 4 times,
32 objects; GD, PA and RMSE(T) of :func:`jax_assembly.metrics.object_metrics`.

* ``--net release``: the release's ``VNNModel`` (``VN_DGCNN`` with VN batch norm + ``Ori_Regressor``
  with batch norm, ``pc_feat_dim = 512``, ``n_knn = 20``) as :mod:`jax_assembly.release` ports it,
  its own initialisation replaced by this project's (``init_params`` of the paper preset, running
  statistics mean 0 / variance 1), trained by :func:`jax_assembly.release.vnn_train_step`: the
  release's losses (geodesic rotation + squared translation, weights 1, mean over objects),
  batch norm in train mode over the batch's parts; evaluated in eval mode (running averages).
* ``--net paper``: this project's training step (:func:`jax_assembly.train.make_train_step`) on the
  paper preset's model (``presets.PAPER_MODEL``: VN-DGCNN, part correlation, MLP head) with the
  probe's losses (rotation, translation, point, translation distance), ``--set`` overrides applied
  (``model.norm=batch`` trains with the release's batch norm).

The JSON holds the per-step training loss, the evaluations every ``--eval-every`` steps (8 objects)
and at the end (32 objects), the command, the step time and the machine.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shlex
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
K_RELEASE = 20          # VN_DGCNN's n_knn
EVAL_SEED = 12345       # bin/eval's seed for the evaluation split
REPEATS = 4             # bin/eval --repeats of the probe


def probe_config(net, sets, steps):
    from jax_assembly import presets
    from jax_assembly.config import override
    c = presets.get("probe")
    # the probe's schedule compressed to the budget: warm-up 5 % of the steps (50 of its 1000)
    warmup = max(1, round(c.train.warmup_steps * steps / c.train.steps))
    c = dataclasses.replace(c, train=dataclasses.replace(c.train, steps=steps, warmup_steps=warmup, eval_every=0,
                                                         ckpt_every=0))
    if net in ("release", "paper"):
        c = dataclasses.replace(c, model=presets.PAPER_MODEL)
    if net == "release":   # the release's VN_DGCNN: its batch norm, n_knn 20, 21 edge channels, 512 features
        c = dataclasses.replace(c, model=dataclasses.replace(c.model, norm="batch", k=K_RELEASE))
    return override(c, sets)


def _batches(config):
    from jax_assembly.train.data import DatasetBatchSource, ensure_benchmark, eval_batches, open_split
    d = config.data
    ensure_benchmark(d, progress=False)
    train_ds = open_split(d, "train", seed=config.train.seed)
    eval_ds = open_split(d, d.eval_split, seed=EVAL_SEED, rotation=d.eval_rotation)
    source = DatasetBatchSource(train_ds, d.batch_size, prefetch=2)
    return source, (lambda epochs: eval_batches(eval_ds, d.eval_batch_size, epochs=epochs)())


def _ori_regressor_layer_norm(params, stats, F_Bxfx3, train, mask_B=None):
    """The release's Ori_Regressor with LayerNorm (per sample, flax's epsilon 1e-6) where it has
    batch norm, as this project's MLP pose head normalises; otherwise the release's function
    (its 6D output scaled to unit length, its rows the two vectors). Same parameter tree;
    ``stats`` pass through unchanged."""
    import jax
    import jax.numpy as jnp

    def dense(p, x):
        return x @ p["kernel"] + p["bias"]

    def ln_act(p, x):
        m = jnp.mean(x, axis=-1, keepdims=True)
        v = jnp.mean(jnp.square(x - m), axis=-1, keepdims=True)
        return jax.nn.leaky_relu((x - m) * jax.lax.rsqrt(v + 1e-6) * p["scale"] + p["bias"], 0.2)

    x = F_Bxfx3.reshape(F_Bxfx3.shape[0], -1)
    h = ln_act(params["LayerNorm_0"], dense(params["Dense_0"], x))
    h = ln_act(params["LayerNorm_1"], dense(params["Dense_1"], h))
    out = {head: dense(params[head]["Dense_1"], ln_act(params[head]["LayerNorm_0"], dense(params[head]["Dense_0"], h)))
           for head in ("rot", "trans")}
    r6 = out["rot"] / jnp.maximum(jnp.linalg.norm(out["rot"], axis=-1, keepdims=True), 1e-12)
    return r6.reshape(-1, 2, 3), out["trans"], stats


def _regressor(head_norm):
    from jax_assembly import release
    return {"batch": release.ori_regressor_apply, "layer": _ori_regressor_layer_norm}[head_norm]


def _rotation(r6, columns):
    """The release's rotation from the regressor's 6D output, or (``columns``) its transpose: the
    orthonormal vectors as columns, as this project's MLP head read them until ``--rot-columns``
    showed the rows learn the probe no worse (docs/research/release-parity.md)."""
    import jax.numpy as jnp
    from jax_assembly import release
    R = release.release_rotation(r6)
    return jnp.swapaxes(R, -1, -2) if columns else R


def _fast_vnn_train_step(optimizer, mcfg, head_norm="batch", rot_columns=False):
    """:func:`jax_assembly.release.vnn_train_step` with the VN_DGCNN's ``F`` computed by this
    project's encoder with ``model.norm="batch"`` (channels-last layout, several times faster on
    CPU; the same function: ``tests/test_norm_state.py`` compares it with
    ``release.vn_dgcnn_apply``, and the leaky-ReLU epsilon is set to the release's by
    :func:`main`); the Ori_Regressor, the rotation and the losses are the port's own."""
    import jax
    import optax
    from jax_assembly import release
    from jax_assembly.model.norm_state import encode_parts_batch_norm

    def loss(params, stats, pts, valid, R_gt, t_gt):
        B, P, N, _ = pts.shape
        mask = valid.reshape(B * P).astype(bool)
        enc = params["encoder"]["encoder"]
        F, _, s_enc = encode_parts_batch_norm(enc, {"encoder": stats["encoder"]["encoder"]}, pts.reshape(B * P, N, 3),
                                              mask, mcfg, True)
        r6, t, s_pose = _regressor(head_norm)(params["pose_predictor"], stats["pose_predictor"], F, True, mask)
        R = _rotation(r6, rot_columns).reshape(B, P, 3, 3)
        rot, trans, total = release.pose_losses(R, t.reshape(B, P, 3), R_gt, t_gt, valid)
        new_enc = dict(stats["encoder"]["encoder"], **s_enc["encoder"])   # the std head's stay (F does not read it)
        return total, (rot, trans, {"encoder": {"encoder": new_enc}, "pose_predictor": s_pose})

    def step(params, stats, opt_state, batch):
        (total, (rot, trans, new)), grads = jax.value_and_grad(loss, has_aux=True)(params, stats, *batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new, opt_state, (total, rot, trans)
    return step


def release_net(config, literal=False, head_norm="batch", rot_columns=False):
    """``(params, stats, train_step, predict)`` of the ported release network at the probe's optimiser."""
    import jax
    import jax.numpy as jnp
    import optax
    from jax_assembly import batch_norm, release
    from jax_assembly.model import init_params
    from jax_assembly.train.state import make_schedule

    gen = init_params(jax.random.PRNGKey(config.train.seed), config.model)["gen"]
    params = {"encoder": {"encoder": gen["encoder"], "g_proj": gen["g_proj"]}, "pose_predictor": gen["head"]}

    def stats_like(tree):
        """Running statistics (mean 0, variance 1) for every norm layer of ``tree``."""
        if isinstance(tree, dict) and set(tree) == {"gamma", "beta"}:
            return batch_norm.init(tree["gamma"].shape[0])[1]
        if isinstance(tree, dict) and set(tree) == {"scale", "bias"}:
            return batch_norm.init(tree["scale"].shape[0])[1]
        if isinstance(tree, dict):
            out = {k: stats_like(v) for k, v in tree.items()}
            return {k: v for k, v in out.items() if v}
        return {}

    stats = {"encoder": {"encoder": stats_like(params["encoder"]["encoder"])},
             "pose_predictor": stats_like(params["pose_predictor"])}
    stats["encoder"]["encoder"]["std"] = {"b1": stats["encoder"]["encoder"]["std"]["b1"]["norm"],
                                          "b2": stats["encoder"]["encoder"]["std"]["b2"]["norm"]}
    for i in range(1, 7):
        stats["encoder"]["encoder"][f"conv{i}"] = stats["encoder"]["encoder"][f"conv{i}"]["norm"]
    params = jax.tree_util.tree_map(jnp.asarray, params)
    opt = optax.adam(make_schedule(config.train.lr, config))
    if literal:
        step = jax.jit(release.vnn_train_step(opt, K_RELEASE))
    else:
        step = jax.jit(_fast_vnn_train_step(opt, config.model, head_norm, rot_columns))

    @jax.jit
    def predict(params, stats, pts_BxPxNx3, mask_BxP):
        B, P, N, _ = pts_BxPxNx3.shape
        flat = pts_BxPxNx3.reshape(B * P, N, 3)
        c = jnp.mean(flat, axis=1)
        if literal:
            F, _, _, _ = release.vn_dgcnn_apply(params["encoder"], stats["encoder"], flat - c[:, None], K_RELEASE, False)
        else:
            from jax_assembly.model.norm_state import encode_parts_batch_norm
            F = encode_parts_batch_norm(params["encoder"]["encoder"], {"encoder": stats["encoder"]["encoder"]},
                                        flat - c[:, None], jnp.ones((B * P,), bool), config.model, False)[0]
        r6, t, _ = _regressor(head_norm)(params["pose_predictor"], stats["pose_predictor"], F, False)
        R = _rotation(r6, rot_columns)
        t = t - jnp.einsum("bij,bj->bi", R, c)
        return R.reshape(B, P, 3, 3), t.reshape(B, P, 3)

    return params, stats, opt.init(params), step, predict


def _evaluate(predict, batches):
    import jax.numpy as jnp
    from jax_assembly.metrics import object_metrics
    rows = []
    for b in batches:
        R, t = predict(jnp.asarray(b["points"]), jnp.asarray(b["mask"]))
        m = object_metrics(jnp.asarray(b["points"]), jnp.asarray(b["mask"]), R, t, jnp.asarray(b["rot"]),
                           jnp.asarray(b["trans"]))
        keep = np.asarray(b["mask"]).any(axis=1)
        rows.append({k: np.asarray(m[k])[keep] for k in ("gd", "pa", "rmse_t", "rmse_r")})
    return {k: float(np.mean(np.concatenate([r[k] for r in rows]))) for k in rows[0]} | {
        "objects": int(sum(len(r["gd"]) for r in rows))}


def run(args):
    import jax
    import jax.numpy as jnp
    config = probe_config(args.net, args.set, args.steps)
    source, eval_sets = _batches(config)
    batches = source.iterate(0)
    curve, evals, times = [], [], []
    if args.net == "release":
        if args.literal and (args.head_norm != "batch" or args.rot_columns):
            raise SystemExit("--literal runs release.vnn_train_step itself (batch norm in its Ori_Regressor, the "
                             "rotation's rows): --head-norm layer and --rot-columns need the default (fast) path")
        params, stats, opt_state, step_fn, predict_fn = release_net(config, args.literal, args.head_norm,
                                                                    args.rot_columns)
        predict = lambda pts, mask: predict_fn(params, stats, pts, mask)

        def one(batch):
            nonlocal params, stats, opt_state
            b = (jnp.asarray(batch["points"]), jnp.asarray(batch["mask"]), jnp.asarray(batch["rot"]),
                 jnp.asarray(batch["trans"]))
            params, stats, opt_state, (loss, rot, trans) = step_fn(params, stats, opt_state, b)
            return {"loss": float(loss), "rot": float(jnp.mean(rot)), "trans": float(jnp.mean(trans))}
    else:
        from jax_assembly.model import forward
        from jax_assembly.train import create_state, make_train_step
        state = create_state(jax.random.PRNGKey(config.train.seed), config)
        step_fn = make_train_step(config)
        fwd = jax.jit(lambda p, pts, mask: forward(p, pts, mask, config.model))

        def predict(pts, mask):
            out = fwd(state.params, pts, mask)
            return out["rot"], out["trans"]

        def one(batch):
            nonlocal state
            from jax_assembly.batch import arrays
            state, m = step_fn(state, arrays(batch))
            m = jax.device_get(m)
            return {"loss": float(m["loss"]), "rot": float(m["loss/rot"]), "trans": float(m["loss/trans"])}

    t_start = time.time()
    done = 0
    for s in range(1, args.steps + 1):
        if args.max_minutes and time.time() - t_start > 60 * args.max_minutes:
            print(f"stopped at step {done}: --max-minutes {args.max_minutes:g} reached", flush=True)
            break
        t0 = time.perf_counter()
        rec = one(next(batches))
        times.append(time.perf_counter() - t0)
        curve.append(rec)
        done = s
        if s % 10 == 0 or s == 1:
            print(f"step {s}: loss {rec['loss']:.4f} rot {rec['rot']:.4f} trans {rec['trans']:.5f} "
                  f"({times[-1]:.2f} s)", flush=True)
        if args.eval_every and s % args.eval_every == 0 and s < args.steps:
            e = _evaluate(predict, eval_sets(1))
            evals.append({"step": s, **e})
            print(f"step {s}: eval GD {e['gd']:.3f} PA {100 * e['pa']:.1f}% RMSE(T) {100 * e['rmse_t']:.2f}e-2",
                  flush=True)
            _write(args, config, done, None, evals, curve, times, t_start)
    final = _evaluate(predict, eval_sets(REPEATS))
    evals.append({"step": done, **final})
    print(f"final ({final['objects']} objects): GD {final['gd']:.3f} PA {100 * final['pa']:.1f}% "
          f"RMSE(T) {100 * final['rmse_t']:.2f}e-2", flush=True)
    _write(args, config, done, final, evals, curve, times, t_start)
    print(f"wrote {args.out}")


def _write(args, config, done, final, evals, curve, times, t_start):
    """The result JSON: written at every evaluation (``final`` None, ``partial`` true) and at the end,
    so that a run cut short keeps its curve."""
    from jax_assembly.config import to_dict
    result = {
        "partial": final is None,
        "net": args.net, "literal": bool(getattr(args, "literal", False)), "head_norm": args.head_norm,
        "rot_columns": bool(getattr(args, "rot_columns", False)),
        "mlp_rotation": "rows" if args.net == "paper" and config.model.rot_head == "mlp" else None, "steps": args.steps, "steps_done": done, "sets": args.set,
        "schedule": {"lr": config.train.lr, "warmup_steps": config.train.warmup_steps, "decay": config.train.schedule,
                     "final_lr_fraction": config.train.final_lr_fraction, "clip_norm": config.train.clip_norm},
        "command": "python scripts/release/probe.py " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "final": final, "evals": evals, "curve": {k: [r[k] for r in curve] for k in curve[0]},
        "seconds_per_step_median": float(np.median(times[1:])) if len(times) > 1 else float(times[0]),
        "first_step_seconds": float(times[0]), "wall_seconds": time.time() - t_start,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_average_at_end": list(os.getloadavg()),
                    "note": "a shared 2-core CPU, no GPU"},
        "config": to_dict(config),
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
        f.write("\n")


def plot(paths, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.2 + 0.22 * (len(paths) + 1)))
    longest = 0
    for i, p in enumerate(paths):
        with open(p) as f:
            r = json.load(f)
        longest = max(longest, r["steps_done"])
        label = {"release": "release network (port)", "paper": "paper preset here"}[r["net"]]
        label += f", {r['steps_done']} of a {r['steps']}-step schedule"
        label += "".join(f", {s}" for s in r["sets"])
        label += ", head LayerNorm" if r.get("head_norm") == "layer" else ""
        label += ", rotation's columns" if r.get("rot_columns") else ""
        if r["net"] == "paper":   # files written before the MLP head read the rows have no "mlp_rotation"
            label += f", MLP head reads the {r.get('mlp_rotation') or 'columns'}"
        loss = np.asarray(r["curve"]["rot"])
        w = min(10, len(loss))
        smooth = np.convolve(loss, np.ones(w) / w, mode="valid")
        a.plot(np.arange(w, len(loss) + 1), smooth, color=f"C{i}", label=label)
        b.plot([e["step"] for e in r["evals"]], [e["gd"] for e in r["evals"]], "o-", color=f"C{i}", label=label)
    ref = os.path.join(REPO, "docs", "results", "probe", "probe_n512.metrics.jsonl")
    if os.path.isfile(ref):   # the probe's own recipe run (its 1000-step schedule), 25-step means
        with open(ref) as f:
            recs = [json.loads(line) for line in f]
        recs = [r for r in recs if r["split"] == "train" and r["step"] <= max(longest, 200)]
        a.plot([r["step"] for r in recs], [r["loss/rot"] for r in recs], "k--", lw=1,
               label="the probe's recipe (1000-step schedule), 25-step mean")
    a.set_xlabel("step")
    a.set_ylabel("training rotation loss (rad, 10-step mean)")
    b.set_xlabel("step")
    b.set_ylabel("eval GD (rad, fresh samples and rotations)")
    for ax in (a, b):
        ax.grid(alpha=0.3)
    handles, labels = a.get_legend_handles_labels()   # one legend under both panels
    fig.legend(handles, labels, loc="lower center", fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.07 * (len(paths) + 1), 1, 1))
    fig.savefig(png, dpi=80)
    print(f"wrote {png}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--net", choices=("release", "paper"), default="release")
    ap.add_argument("--steps", type=int, default=1000, help="training steps (the probe's budget: %(default)s)")
    ap.add_argument("--eval-every", type=int, default=100, help="evaluate on 8 objects every this many steps")
    ap.add_argument("--max-minutes", type=float, default=0, help="stop training after this long (0: never)")
    ap.add_argument("--set", action="append", default=[], help="config override for --net paper (key=value)")
    ap.add_argument("--out", default=os.path.join(REPO, "docs", "results", "release", "probe_release.json"))
    ap.add_argument("--plot", nargs="+", help="plot these result JSONs instead of training")
    ap.add_argument("--png", default=os.path.join(REPO, "docs", "results", "release", "probe.png"))
    ap.add_argument("--head-norm", choices=("batch", "layer"), default="batch",
                    help="--net release: the Ori_Regressor's norms, the release's batch norm (default) or "
                         "LayerNorm as this project's MLP pose head has them")
    ap.add_argument("--rot-columns", action="store_true",
                    help="--net release: read the rotation's columns from the 6D output (this project's MLP head "
                         "until it read the rows) instead of its rows (the release)")
    ap.add_argument("--literal", action="store_true",
                    help="--net release: release.vnn_train_step itself (the release's layout; slower) instead of "
                         "the same function with this project's encoder layout")
    args = ap.parse_args(argv)
    if args.net == "release":
        from jax_assembly import release, vn
        vn.EPS = release.RELEASE_EPS   # the release's leaky-ReLU epsilon (1e-9) in the encoder's layers
    if args.plot:
        return plot(args.plot, args.png)
    if args.net == "release" and args.set:
        ap.error("--set applies to --net paper (the release network is fixed)")
    run(args)


if __name__ == "__main__":
    main()
