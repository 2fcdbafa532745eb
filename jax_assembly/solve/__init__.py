"""The geometric stages of assembly (no learning), one module per stage; the network
(:mod:`jax_assembly.model`) calls them, they never import it::

    rigid        weighted Kabsch, the fixed start rotations, the soft-match scales
    icp          the contact refinement: soft ICP, the search over starts    (model.refine_*)
    greedy       the greedy pairwise assembly                                (model.refine_greedy)
    matches      point-to-point matches between pieces (true, corrupted, spurious)
    pairwise     pairwise consensus: RANSAC over the matches, weighted Kabsch hypotheses
    register     pairwise motions without matches: seeded trimmed ICP between contact points
    synchronize  the global solve: cycle support, spanning tree, IRLS rotation averaging
    pipeline     matches -> pairwise -> synchronize for one sample, and batched; contact
                 weights -> register -> synchronize
"""
from .greedy import greedy_assembly  # noqa: F401
from .icp import refine_poses  # noqa: F401
from .matches import EPS, Matches, contact_points, corrupt_matches, spurious_matches, true_matches, valid_pairs  # noqa: F401
from .pairwise import TOL, Hypotheses, pair_hypotheses, ransac_pose, symmetric_hypotheses  # noqa: F401
from .pipeline import assemble, assemble_batch, assemble_contacts  # noqa: F401
from .register import FINE, contact_hypotheses  # noqa: F401
from .rigid import rigid_fit, start_rotations  # noqa: F401
from .synchronize import (CYCLE_TOL, MIN_SCORE, SIGMA_START, Assembly, cycle_support, global_solve, moments,  # noqa: F401
                          pose_discrepancy, relative_from_global)
