"""The pipeline's stages, one module each: what a row is and how it is computed."""
