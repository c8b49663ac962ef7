"""vla3d_jax: 3D-VLA, a 3D vision-language-action generative world model, in JAX/Flax."""

__version__ = "0.1.0"
