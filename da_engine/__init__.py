"""Drive Anywhere Lab engine: patch-aligned multimodal features, latent simulation, DriveWorld."""
