"""Flax NNX networks: MobileNet v1 backbone and the latent goal model."""
