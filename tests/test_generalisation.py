"""Training, then scoring objects never trained on: a tiny check that what is learned carries
over to unseen objects (not memorisation of the training set)."""
import dataclasses

import jax
import numpy as np
from scipy.spatial.transform import Rotation

from jax_assembly import presets
from jax_assembly.batch import BATCH_KEYS
from jax_assembly.train import create_state, evaluate, summarize, train

N, P = 64, 3


def tapered_bars(n, seed):
    """A tapered, bent bar along x (wider at +x, bent up, a step on one side: no turn or sign
    flip of its principal axes maps a piece onto itself), cut at 1..P-1 random places; each
    piece centred on its point mean and turned uniformly, as the loader does (GT rotation
    ``Q^T``, GT translation the centroid). Every object (cut positions, points, rotations) is
    a function of ``seed``."""
    rng = np.random.default_rng(seed)
    pts = np.zeros((n, P, N, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (n, P, 1, 1))
    trans = np.zeros((n, P, 3), np.float32)
    mask = np.zeros((n, P), bool)
    for i in range(n):
        k = rng.integers(2, P + 1)
        edges = np.concatenate([[-0.5], np.sort(rng.uniform(-0.4, 0.4, k - 1)), [0.5]])
        for p in range(k):
            x = rng.uniform(edges[p], edges[p + 1], N)
            w = 0.05 + 0.1 * (x + 0.5)
            y = rng.uniform(-1, 1, N) * w
            z = rng.uniform(-0.04, 0.04, N) + 0.3 * x ** 2 + 0.1 * (y > 0) * w
            y_ = np.stack([x, y, z], -1)
            c = y_.mean(0)
            Q = Rotation.random(random_state=rng).as_matrix()
            pts[i, p] = (y_ - c) @ Q.T
            rot[i, p], trans[i, p], mask[i, p] = Q.T, c, True
    return {"points": pts, "mask": mask, "rot": rot, "trans": trans, "category": np.array(["Bar"] * n),
            "sample_id": np.array([f"bar/{seed}/{i}" for i in range(n)])}


class FreshBars:
    """Training batches of new objects at every step (seeds 1000 + step): nothing to memorise."""

    def iterate(self, start_step):
        step = start_step
        while True:
            b = tapered_bars(8, 1000 + step)
            yield {k: b[k] for k in BATCH_KEYS}
            step += 1


def test_training_carries_over_to_unseen_objects(tmp_path):
    """The recipe at tiny widths, 120 steps of 8 fresh objects: on 16 objects it never saw
    the mean geodesic error falls well below the untrained model's on the same objects, and
    some pieces are placed. Measured: GD 1.09 rad against 2.20 untrained (ratio 0.50), PA
    21 % against 0; on 16 of its training objects 1.20 rad and 28 %: no memorisation gap.
    Training on each object's rotations taken from another object of its batch (a label
    mix-up) ends at 2.30 rad and fails."""
    c = presets.probe()
    cfg = dataclasses.replace(
        c,
        model=dataclasses.replace(c.model, k=8, feat_dim=16, fa_channels=16, fa_width=32, vn_head_channels=(16, 8)),
        data=dataclasses.replace(c.data, num_points=N, max_parts=P, batch_size=8, eval_batch_size=16),
        train=dataclasses.replace(c.train, steps=120, lr=3e-3, warmup_steps=10, log_every=120, eval_every=0,
                                  ckpt_every=0))
    unseen = tapered_bars(16, seed=1)   # seeds 1000.. train; no object is shared
    state = train(cfg, str(tmp_path / "run"), FreshBars(), None, progress=False, log=lambda *_: None)

    def score(params):
        return summarize(evaluate(params, cfg, [unseen]))["overall"]

    after = score(state.params)
    before = score(create_state(jax.random.PRNGKey(cfg.train.seed), cfg).params)
    assert after["gd"] < 0.7 * before["gd"], (after["gd"], before["gd"])
    assert after["pa"] > 0.05, after["pa"]
