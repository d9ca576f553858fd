"""The training loop: `train` (the command), `loss`, `evaluate` (validation on held-out meshes)
and `preview` (a contact sheet of the training samples)."""
