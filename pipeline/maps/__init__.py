"""Maps: the polygon index, our rasteriser, the per-map raster cache, the broken-map check."""
