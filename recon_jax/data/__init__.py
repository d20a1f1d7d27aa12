"""RECON-layout data: reader (recon_h5), relabelling (relabel), session split (split), grain
pipeline (pipeline), pre-decoded cache (cache), rosbag import (rosbag), synthetic files (synthetic).

Submodules are imported on use so `import recon_jax.data` stays cheap.
"""
