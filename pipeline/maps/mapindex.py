"""Map polygons loaded once per map (through the devkit) and indexed with a shapely STRtree.

The devkit's `get_map_mask` scans every record of a layer for every chunk, so its cost grows
with the map; a query here touches only the polygons whose bounds meet the chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon, box

from pipeline.errors import CapsprepError
from pipeline.geometry import inside_canvas


@dataclass
class LayerIndex:
    tree: shapely.STRtree
    rings: list[list[np.ndarray]]  # per polygon: [exterior, *holes] as (K, 2) arrays


@dataclass
class MapIndex:
    name: str
    layers: dict[str, LayerIndex]
    canvas: tuple[float, float]  # map extent (width, height) in metres, from canvas_edge

    def query(self, layer: str, centre: tuple[float, float], half: float) -> list[list[np.ndarray]]:
        li = self.layers[layer]
        idx = li.tree.query(box(centre[0] - half, centre[1] - half, centre[0] + half, centre[1] + half))
        return [li.rings[i] for i in np.sort(idx)]

    def inside_extent(self, xy: np.ndarray) -> np.ndarray:
        return inside_canvas(xy, self.canvas)


def polygon_rings(poly: Polygon) -> list[np.ndarray]:
    return [np.asarray(poly.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1] for r in poly.interiors]


def layer_polygons(nmap, layer: str) -> list[Polygon]:
    """Every valid polygon of a layer, as the devkit builds them (drivable areas have several)."""
    records = getattr(nmap, layer)
    tokens = [t for r in records for t in (r["polygon_tokens"] if layer == "drivable_area" else [r["polygon_token"]])]
    out = []
    for t in tokens:
        p = nmap.extract_polygon(t)
        if not p.is_valid or p.is_empty:
            continue  # the devkit's mask code skips invalid polygons too
        out.extend(p.geoms if isinstance(p, MultiPolygon) else [p])
    return out


def index_polygons(name: str, polygons: dict[str, list[Polygon]], canvas: tuple[float, float]) -> MapIndex:
    layers = {layer: LayerIndex(shapely.STRtree(polys), [polygon_rings(p) for p in polys])
              for layer, polys in polygons.items()}
    return MapIndex(name, layers, canvas)


def build_map_index(nmap, layers: tuple[str, ...]) -> MapIndex:
    polygons = {}
    for layer in layers:
        if not hasattr(nmap, layer):
            raise CapsprepError(f"map {nmap.map_name} has no layer {layer!r}")
        polygons[layer] = layer_polygons(nmap, layer)
    return index_polygons(nmap.map_name, polygons, tuple(float(v) for v in nmap.canvas_edge))
