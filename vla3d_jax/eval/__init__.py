"""Evaluation: offline text, box, action, image and point-cloud metrics; batched rollouts."""
