"""Inference functions as policies, and the exported (jax.export) artifact."""
