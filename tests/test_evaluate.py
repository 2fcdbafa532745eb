"""Sampling stability: aligning a second sampling of the same parts into the first one's frames."""
import dataclasses

import jax
import numpy as np
from scipy.spatial.transform import Rotation

import jax_assembly as ja
from jax_assembly import presets
from jax_assembly.train.evaluate import align_resampled, sampling_stability

from conftest import bar_samples


def _resampled(a, seed, noise=0.0):
    """The objects of batch ``a`` again: every part under a new uniformly random input rotation,
    the parts in reversed order, optionally with its points jittered (another 'sampling')."""
    rng = np.random.default_rng(seed)
    b = {k: np.array(v, copy=True) for k, v in a.items()}
    for i in range(a["mask"].shape[0]):
        k = int(a["mask"][i].sum())
        for p in range(k):
            q = k - 1 - p
            canon = a["points"][i, p] @ a["rot"][i, p].T + noise * rng.normal(size=a["points"][i, p].shape)
            Q = Rotation.random(random_state=rng).as_matrix()
            b["points"][i, q] = canon @ Q.T
            b["rot"][i, q], b["trans"][i, q] = Q.T, a["trans"][i, p]
    return b


def test_align_resampled_recovers_the_first_sampling():
    a = bar_samples(5, P=3, N=32, seed=3)
    b = _resampled(a, seed=4)
    assert np.abs(b["points"] - a["points"])[a["mask"]].max() > 0.05  # other rotations, other order
    np.testing.assert_allclose(align_resampled(a, b)[a["mask"]], a["points"][a["mask"]], atol=1e-5)


class _Batches:
    def __init__(self, batch):
        self.b = batch

    def __len__(self):
        return len(self.b["mask"])

    def batch(self, idx):
        return {k: v[np.asarray(idx)] for k, v in self.b.items()}


def test_sampling_stability_is_zero_for_the_same_points_and_positive_for_others():
    model = dataclasses.replace(presets.RECIPE_MODEL, k=6, feat_dim=8, fa_channels=8, fa_width=16,
                                vn_head_channels=(8, 4))
    config = ja.Config(model=model, data=ja.DataConfig(num_points=32, max_parts=3))
    params = ja.init_params(jax.random.PRNGKey(0), config)
    a = bar_samples(4, P=3, N=32, seed=5)
    same = sampling_stability(params, config, _Batches(a), _Batches(_resampled(a, seed=6)), batch_size=4)
    assert same["num_parts"] == int(a["mask"].sum()) and same["p90"] < 2e-2, same
    other = sampling_stability(params, config, _Batches(a), _Batches(_resampled(a, seed=6, noise=0.01)), batch_size=4)
    assert other["median"] > 10 * max(same["median"], 1e-4), (same, other)
