"""Training data: scenes with posed views (synth, COLMAP, transforms.json) and ground-truth matches."""
