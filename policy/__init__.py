"""The diffusion policy, the motion-prior regularizers, and training."""
