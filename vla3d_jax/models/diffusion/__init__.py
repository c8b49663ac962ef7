"""Goal-generation diffusion: schedules, losses, samplers, RGB-D autoencoder, latent UNet,
point transformer."""
