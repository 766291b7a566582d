"""The door to nuscenes-devkit: its tables, the annotation index, the challenge's scorer."""
