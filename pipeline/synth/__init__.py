"""The embedded default: a small, realistic nuScenes-format dataroot that the real devkit loads."""

from capsprep.pipeline.synth.dataroot import write_dataroot

__all__ = ["write_dataroot"]
