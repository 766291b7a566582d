"""Layer 3: training and inference: one epoch, predictions, checkpoints, the map path's health, DDP,
and `fit`, which runs them in order."""
