"""capsprep.pipeline: the offline side. Reads nuScenes through the devkit and writes our stores."""

from capsprep import __version__  # one version for the distribution, the stores' code_version and the CLIs

__all__ = ["__version__"]
