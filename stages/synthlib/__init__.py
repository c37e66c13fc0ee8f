"""Building blocks of ``stages.synth``: procedural textures, solid primitives and surface samplers,
Gaussians from surface samples, room furniture, scene layouts and handheld camera paths."""
