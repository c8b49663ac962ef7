"""Converters from user-supplied Hugging Face / diffusers safetensors into our parameters."""
