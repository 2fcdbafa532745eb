"""The SE(3)-equivariant assembly network (encoder, correlation, heads, decoder, discriminator)."""
from .core import (assemble, count_params, decode, discriminate, encode_parts, encode_whole,  # noqa: F401
                   forward, init_params, model_config, object_pose, object_stage_config,
                   translation_context)
from .correlation import correlate, dense_G  # noqa: F401
