"""CALVIN's own model: the image phi (an autoencoder on rendered frames, ``image_phi``)."""
