"""Layer 2: the networks (capsule, ResNet-50, states only, the devkit's MTP and CoverNet) and the
registry that says what each one reads."""
