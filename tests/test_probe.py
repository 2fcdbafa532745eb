"""The overfit probe, tiny: the model must learn the rotations of a few fixed parts that it
sees with fresh surface samples and fresh SO(3) rotations at every step."""
import dataclasses
import math

import jax
import numpy as np

from jax_assembly import presets
from jax_assembly.train import create_state, evaluate, summarize, train
from jax_assembly.train.data import DatasetBatchSource, ensure_benchmark, eval_batches, open_split

CHANCE_GD = math.pi / 2 + 2 / math.pi  # mean geodesic distance between two Haar-random rotations


def _tiny_probe(root, **model):
    c = presets.probe()
    return dataclasses.replace(
        c,
        model=dataclasses.replace(c.model, k=8, feat_dim=16, fa_channels=32, fa_width=64, vn_head_channels=(16, 8),
                                  **model),
        data=dataclasses.replace(c.data, root=str(root), categories=("Bracket",), num_shapes=1, cuts_per_shape=2,
                                 num_points=128, batch_size=2, eval_batch_size=2),
        train=dataclasses.replace(c.train, steps=500, warmup_steps=20, schedule="cosine", log_every=50,
                                  eval_every=0, ckpt_every=0),
    )


def _centre_rmse_t(batches):
    """RMSE(T) of the centre predictor (every part's centroid at the object's centre: the
    loader centres each part, so ``t = 0``), averaged like the metrics (parts, then objects)."""
    per_object = []
    for b in batches():
        m = np.asarray(b["mask"])
        keep = m.any(1)
        e = np.sqrt(np.mean(np.asarray(b["trans"], np.float64) ** 2, axis=-1))
        per_object.extend((np.sum(e * m, 1)[keep] / m.sum(1)[keep]).tolist())
    return float(np.mean(per_object))


def _probe(tmp_path, **model):
    """Train the tiny probe; the scores on fresh samples of its parts after training and
    before it (the initial parameters of the same seed), and the centre predictor's RMSE(T)."""
    cfg = _tiny_probe(tmp_path / "data", **model)
    ensure_benchmark(cfg.data, log=lambda *_: None, progress=False)
    source = DatasetBatchSource(open_split(cfg.data, "train", seed=0), cfg.data.batch_size)
    state = train(cfg, str(tmp_path / "run"), source, None, progress=False, log=lambda *_: None)
    fresh = eval_batches(open_split(cfg.data, "train", seed=777), 2, epochs=4)  # other points, other rotations
    after = summarize(evaluate(state.params, cfg, fresh()))["overall"]
    before = summarize(evaluate(create_state(jax.random.PRNGKey(cfg.train.seed), cfg).params, cfg, fresh()))["overall"]
    return after, before, _centre_rmse_t(fresh)


def test_probe_learns_rotations_under_resampling(tmp_path):
    """4 parts (2 cuts of one Bracket), 128 fresh points each per step, 500 steps, scored on
    fresh samples and rotations: the mean geodesic error falls below 0.65 of the untrained
    model's on the same samples and below 0.6 of chance, and the translations beat the centre
    predictor by 10 %.

    The bounds sit outside the spread of the recipe over seeds and float roundings, measured on
    2-core machines (8 runs: train seeds 0-3; seed 0 with ``XLA_FLAGS`` set to
    ``--xla_cpu_multi_thread_eigen=false``, ``--xla_force_host_platform_device_count=2`` and
    both; another host): GD 0.79-0.99 rad (at most 0.51 of the untrained model's), RMSE(T)
    at most 0.82 of the centre predictor's (12.1e-2). The model this project had before
    (``_probe(tmp_path, encoder="vn", rot_head="vn", head_trans="invariant", corr=True)``, the
    VN-DGCNN encoder with the VN head, the same budget and widths) ends at GD 2.15 rad (0.87 of
    its untrained 2.47) and RMSE(T) 1.01 of the centre predictor's, so the test fails on it. PA
    is not asserted: it was 0 in 2 of the 8 runs of the recipe (16 scored parts).
    """
    after, before, centre = _probe(tmp_path)
    assert after["gd"] < 0.65 * before["gd"], (after, before)
    assert after["gd"] < 0.6 * CHANCE_GD, after
    assert after["rmse_t"] < 0.9 * centre, (after, centre)
