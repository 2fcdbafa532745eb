#!/usr/bin/env python3
"""Is the VN head's largest equivariance error a defect or float32 rounding?

Re-runs the ``bin/eval --equivariance`` measurement of a trained run in float32 over
the whole validation split, then repeats it for the worst objects with the same
parameters, points and rotations cast to float64. It also counts, for each of those
objects, the kNN neighbours of the rotated part that differ between the rotated and the
unrotated input in float32 (near-ties in the three dynamic graphs)::

    python scripts/paper_architecture/equivariance_precision.py runs/zrot_vnhead \
        --out docs/results/archive/paper_250/equivariance_precision.json
"""
import argparse
import json
import os
import sys

os.environ.setdefault("JAX_ENABLE_X64", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jax_assembly.geometry import random_rotation  # noqa: E402
from jax_assembly.model.encoder import vn_edge_backbone  # noqa: E402
from jax_assembly.model.core import model_config  # noqa: E402
from jax_assembly.train import load_checkpoint  # noqa: E402
from jax_assembly.train.data import eval_batches, open_split  # noqa: E402
from jax_assembly.train.evaluate import equivariance_errors  # noqa: E402


def cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else jnp.asarray(a), tree)


def knn_sets(encoder_params, pts_Nx3, cfg):
    """The sorted neighbour indices of the encoder's three dynamic graphs."""
    _, idxs = vn_edge_backbone(encoder_params, pts_Nx3, cfg)
    return [np.sort(np.asarray(i), axis=1) for i in idxs]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workdir")
    ap.add_argument("--worst", type=int, default=8)
    ap.add_argument("--out")
    args = ap.parse_args()
    params, config = load_checkpoint(args.workdir)
    cfg = model_config(config)
    ds = open_split(config.data, "val", seed=12345, rotation="so3")
    key = jax.random.PRNGKey(0)   # the key bin/eval --equivariance uses
    p32, p64 = cast(params, jnp.float32), cast(params, jnp.float64)
    batches, rows = [], []
    for i, b in enumerate(eval_batches(ds, config.data.eval_batch_size)()):
        arrays = {k: np.asarray(b[k]) for k in ("points", "mask", "rot", "trans")}
        Q = np.asarray(random_rotation(jax.random.fold_in(key, i), (arrays["points"].shape[0],)), np.float32)
        own, _ = equivariance_errors(p32, cast(arrays, jnp.float32), jnp.asarray(Q), config)
        batches.append((arrays, Q))
        rows += [(float(own[j]), i, j) for j in range(len(own)) if arrays["mask"][j].any()]
    rows.sort(reverse=True)
    encoder32 = cast(params["gen"]["encoder"], jnp.float32)
    worst = []
    for e32, i, j in rows[: args.worst]:
        arrays, Q = batches[i]
        one = {k: v[j: j + 1] for k, v in arrays.items()}
        e64, _ = equivariance_errors(p64, cast(one, jnp.float64), jnp.asarray(Q[j: j + 1], jnp.float64), config)
        # the encoder's inputs exactly as the measurement builds them: rotate about the
        # centroid, then the forward pass centres each part
        pts = jnp.asarray(arrays["points"][j, 0], jnp.float32)
        c = jnp.mean(pts, axis=0)
        rotated = jnp.einsum("ij,nj->ni", jnp.asarray(Q[j]), pts - c) + c
        flips = [int(np.sum(a != b)) for a, b in zip(knn_sets(encoder32, pts - jnp.mean(pts, axis=0), cfg),
                                                     knn_sets(encoder32, rotated - jnp.mean(rotated, axis=0), cfg))]
        worst.append({"batch": i, "index": j, "own_float32": e32, "own_float64": float(e64[0]), "knn_flips_per_graph": flips})
        print(f"batch {i:2d} object {j:2d}: float32 {e32:.2e}  float64 {float(e64[0]):.2e}  kNN flips {flips}")
    own = np.array([r[0] for r in rows])
    doc = {"workdir": args.workdir, "num_objects": len(rows), "own_mean_float32": float(own.mean()),
           "own_median_float32": float(np.median(own)), "objects_above_1e-3": int((own > 1e-3).sum()), "worst": worst}
    print(json.dumps({k: v for k, v in doc.items() if k != "worst"}))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(doc, f, indent=2)


if __name__ == "__main__":
    main()
