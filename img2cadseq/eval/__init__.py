"""Evaluation metrics of the paper's three settings (image-, point-cloud-conditioned, unconditional)."""
