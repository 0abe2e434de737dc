"""Ray Train stages: the codebooks (VQ-VAEs), tokens, and the VQ-Diffusion model."""
