"""Layer 1: our stores read for training: the split stream and loader, the public batch loader,
augmentation, and which rows train and validate a run."""
