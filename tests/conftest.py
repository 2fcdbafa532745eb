import numpy as np
from scipy.spatial.transform import Rotation

from jax_assembly.config import Config, DataConfig, ModelConfig, TrainConfig

TINY_MODEL = ModelConfig(k=6, edge_channels=4, feat_dim=8, regressor_widths=(32, 16), head_hidden=16,
                         vn_head_channels=(8, 4), recon_points=16, recon_widths=(16,), disc_widths=(8, 16),
                         disc_points=32, dgcnn_channels=8)


def tiny_config(**train_kw):
    train = dict(steps=6, lr=1e-3, disc_lr=1e-3, log_every=2, eval_every=0, ckpt_every=3, seed=0)
    train.update(train_kw)
    return Config(name="tiny", model=TINY_MODEL, data=DataConfig(num_points=32, max_parts=3, batch_size=4),
                  train=TrainConfig(**train))


def bar_samples(n, P=3, N=32, seed=0, min_parts=2):
    """Synthetic objects in the loader's batch format: a bar along x cut into parts,
    each part centred on its point mean and rotated uniformly (GT rot = Q^T, trans = centroid)."""
    rng = np.random.default_rng(seed)
    pts = np.zeros((n, P, N, 3), np.float32)
    rot = np.tile(np.eye(3, dtype=np.float32), (n, P, 1, 1))
    trans = np.zeros((n, P, 3), np.float32)
    mask = np.zeros((n, P), bool)
    for i in range(n):
        k = rng.integers(min_parts, P + 1)
        edges = np.sort(rng.uniform(-0.5, 0.5, k - 1))
        edges = np.concatenate([[-0.5], edges, [0.5]])
        for p in range(k):
            lo, hi = edges[p], edges[p + 1]
            y = rng.uniform([lo, -0.1, -0.05], [hi, 0.1, 0.05], (N, 3))
            y[:, 1] += 0.1 * np.sin(4 * y[:, 0])  # break the bar's symmetry a little
            c = y.mean(0)
            Q = Rotation.random(random_state=rng).as_matrix()
            pts[i, p] = (y - c) @ Q.T
            rot[i, p], trans[i, p], mask[i, p] = Q.T, c, True
    return {"points": pts, "mask": mask, "rot": rot, "trans": trans,
            "num_parts": mask.sum(1).astype(np.int32),
            "category": np.array(["Bar"] * n), "sample_id": np.array([f"bar/{i}" for i in range(n)])}


def gaussian_parts(seed, B=2, P=3, N=48):
    """Anisotropic random parts ``[B, P, N, 3]`` of an object of unit size (as the data is
    normalised), each at a random offset (jax arrays)."""
    import jax
    import jax.numpy as jnp
    key = jax.random.PRNGKey(seed)
    pts = jax.random.normal(key, (B, P, N, 3)) * jnp.array([0.2, 0.12, 0.06])
    return pts + 0.3 * jax.random.normal(jax.random.fold_in(key, 1), (B, P, 1, 3))


def move_part(pts, b, p, Q, shift=None):
    """``pts`` with part ``p`` of object ``b`` turned by ``Q`` about its centroid (and shifted)."""
    c = pts[b, p].mean(0)
    return pts.at[b, p].set((pts[b, p] - c) @ Q.T + c + (0 if shift is None else shift))


def grow_part(pts, p, factor):
    """``pts`` with part ``p`` of every object scaled by ``factor`` about its centroid."""
    c = pts[:, p].mean(1, keepdims=True)
    return pts.at[:, p].set(c + factor * (pts[:, p] - c))
