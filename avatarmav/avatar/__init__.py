"""Make an avatar: the model, the renderer, the run folder and training, and the synthetic dataset that the
same renderer draws."""
