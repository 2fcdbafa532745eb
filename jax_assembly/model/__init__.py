"""The SE(3)-equivariant assembly network: one pipeline of stages (encoder with its contact head,
pose head, geometric solve, object stage; see :mod:`jax_assembly.model.core`)."""
from .core import (assemble, assemble_placement, register_parts, centre_parts, count_params, decode, discriminate, encode, encode_parts,  # noqa: F401
                   encode_whole, forward, init_params, model_config, object_pose, object_stage_config, pose, solve,
                   solve_settings, moves_network_poses)
from .correlation import correlate, dense_G  # noqa: F401
