"""Models: 3D scene encoder, Q-Former, T5 encoder-decoder, diffusion models, projector, LoRA."""
