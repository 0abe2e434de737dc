"""Networks: the VQ-VAE levels, the quantizer and the VQ-Diffusion generator."""
