"""recon_jax: RECON (Shah et al., CoRL 2021) in JAX/Flax.

Subpackages:
  models/    MobileNet, latent goal model (encoder p_phi, decoder q_theta), prior
  data/      RECON-layout HDF5 reader, relabelling, grain pipeline, rosbag import
  sim/       procedural MJX worlds, robot, batched env with camera, random-walk collection
  robot/     on-robot inference shim (numpy + onnxruntime only; never imports JAX)
"""

__version__ = "0.1.0"
