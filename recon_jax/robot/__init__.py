"""On-robot inference shim: numpy + onnxruntime + Pillow only (never JAX, Flax, MuJoCo, h5py).

    from recon_jax.robot import Navigator
    nav = Navigator("export_dir", mode="explore")
    nav.set_goal(goal_rgb)                 # uint8 [H, W, 3], any size
    linear, angular = nav.step(frame_rgb)  # once per camera frame (4 Hz by default)
    linear, angular = nav.command()        # from the control loop; (0, 0) if frames stop

Nothing here may import another recon_jax module except recon_jax.robot.* (tests enforce it).
"""

from recon_jax.robot.navigator import Navigator
from recon_jax.robot.runtime import ExportedModel, decode_image, prepare_image
from recon_jax.robot.topomap import TopoMap

__all__ = ["ExportedModel", "Navigator", "TopoMap", "decode_image", "prepare_image"]
