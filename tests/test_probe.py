"""The overfit probe, tiny: the model must learn the rotations of a few fixed parts that it
sees with fresh surface samples and fresh SO(3) rotations at every step."""
import dataclasses
import math


from jax_assembly import presets
from jax_assembly.train import evaluate, summarize, train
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


def _probe_gd(tmp_path, **model):
    cfg = _tiny_probe(tmp_path / "data", **model)
    ensure_benchmark(cfg.data, log=lambda *_: None, progress=False)
    source = DatasetBatchSource(open_split(cfg.data, "train", seed=0), cfg.data.batch_size)
    state = train(cfg, str(tmp_path / "run"), source, None, progress=False, log=lambda *_: None)
    fresh = open_split(cfg.data, "train", seed=777)  # other points, other rotations
    s = summarize(evaluate(state.params, cfg, eval_batches(fresh, 2, epochs=4)()))
    return s["overall"]["gd"]


def test_probe_learns_rotations_under_resampling(tmp_path):
    """4 parts (2 cuts of one Bracket), 128 fresh points each per step, 500 steps: the mean
    geodesic error on fresh samples and rotations must fall below half of chance (1.1 rad).

    Measured on a 2-core machine: this recipe ends at 0.94 rad (0.85 with the part correlation
    on and the squared translation loss only). The model this project had before
    (``_probe_gd(tmp_path, encoder="vn", rot_head="vn", head_trans="invariant", corr=True)``,
    the VN-DGCNN encoder with the VN head, the same budget and widths) ends at 1.93 rad, so
    the test fails on it; at 250 steps and 96 points the recipe itself only reached 1.23.
    """
    gd = _probe_gd(tmp_path)
    assert gd < 0.5 * CHANCE_GD, gd
