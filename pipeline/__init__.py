"""capsprep: the offline side. Reads nuScenes through the devkit and writes our stores."""

__version__ = "0.1.0"
