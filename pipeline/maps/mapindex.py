"""Map polygons loaded once per map (through the devkit) and indexed with a shapely STRtree.

The devkit's `get_map_mask` scans every record of a layer for every chunk, so its cost grows
with the map; a query here touches only the polygons whose bounds meet the chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon, box

from capsprep.pipeline import layers
from capsprep.pipeline.errors import CapsprepError
from capsprep.pipeline.geometry import MAX_MAP_M, inside_canvas


@dataclass
class LayerIndex:
    tree: shapely.STRtree
    rings: list[list[np.ndarray]]  # per polygon: [exterior, *holes] as (K, 2) arrays


@dataclass
class MapIndex:
    name: str
    layers: dict[str, LayerIndex]
    canvas: tuple[float, float]  # map extent (width, height) in metres, from canvas_edge
    dropped: dict | None = None  # layer -> [count, area m^2] of the invalid polygons left out

    def query(self, layer: str, centre: tuple[float, float], half: float) -> list[list[np.ndarray]]:
        li = self.layers[layer]
        idx = li.tree.query(box(centre[0] - half, centre[1] - half, centre[0] + half, centre[1] + half))
        return [li.rings[i] for i in np.sort(idx)]

    def inside_extent(self, xy: np.ndarray) -> np.ndarray:
        return inside_canvas(xy, self.canvas)


def polygon_rings(poly: Polygon) -> list[np.ndarray]:
    return [np.asarray(poly.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1] for r in poly.interiors]


def layer_polygons(nmap, layer: str, dropped: dict | None = None, line_width_m: float = layers.LINE_WIDTH_M
                   ) -> list[Polygon]:
    """Every valid polygon of a layer, as the devkit builds them (drivable areas have several); a line layer's
    lines buffered `line_width_m` wide (`pipeline/layers.py`). An invalid polygon is left out, as the devkit's
    mask code does, and counted in `dropped[layer]` ([count, area m^2]); one that reaches beyond any real city
    (MAX_MAP_M) is a damaged map file: refused in one line."""
    if layer != layers.CENTERLINE and not hasattr(nmap, layer):  # the centre lines are the lanes' arcline paths
        raise CapsprepError(f"map {nmap.map_name} has no layer {layer!r}")
    if layers.is_line(layer):
        return _line_polygons(nmap, layer, line_width_m)
    records = getattr(nmap, layer)
    tokens = [t for r in records for t in (r["polygon_tokens"] if layer == "drivable_area" else [r["polygon_token"]])]
    out = []
    for t in tokens:
        p = nmap.extract_polygon(t)
        _check_far(nmap, f"{layer} polygon {t}", p)
        if not p.is_valid or p.is_empty:
            if dropped is not None:
                n, area = dropped.get(layer, [0, 0.0])
                dropped[layer] = [n + 1, area + abs(float(p.area))]
            continue
        out.extend(p.geoms if isinstance(p, MultiPolygon) else [p])
    return out


def _check_far(nmap, what: str, geom) -> None:
    far = np.abs(shapely.get_coordinates(geom)).max(initial=0.0)  # holes too: the bounds are the exterior's
    if not far <= MAX_MAP_M:
        raise CapsprepError(f"map {nmap.map_name}: {what} has a node {far:.3g} m out, beyond any "
                            f"real city ({MAX_MAP_M / 1000:g} km): the map expansion file is damaged")


def _line_polygons(nmap, layer: str, width: float) -> list[Polygon]:
    """A line layer as polygons: each line (a divider's, or a lane's centre line from its arcline path) buffered
    width / 2 to each side, its ends cut square."""
    if layer == layers.CENTERLINE:
        if not hasattr(nmap, "arcline_path_3"):
            raise CapsprepError(f"map {nmap.map_name} has no arcline paths (arcline_path_3): no lane centre lines")
        tokens = [r["token"] for r in (*nmap.lane, *getattr(nmap, "lane_connector", []))]
        paths = nmap.discretize_lanes(tokens, layers.CENTERLINE_STEP_M)
        lines = [(t, LineString(np.asarray(paths[t], float)[:, :2])) for t in tokens if len(paths.get(t, [])) >= 2]
    else:
        lines = [(r["token"], nmap.extract_line(r["line_token"])) for r in getattr(nmap, layer)]
    out = []
    for token, line in lines:
        _check_far(nmap, f"{layer} line {token}", line)
        if line.is_empty or line.length == 0:
            continue
        poly = line.buffer(width / 2, cap_style="flat")
        out.extend(poly.geoms if isinstance(poly, MultiPolygon) else [poly])
    return out


def map_canvas(nmap) -> tuple[float, float]:
    """The map's (width, height) in metres, refused in one line when it is not the size of a city."""
    try:
        w, h = (float(v) for v in nmap.canvas_edge)
    except (TypeError, ValueError):
        raise CapsprepError(f"map {nmap.map_name}: canvas_edge {nmap.canvas_edge!r} is not two numbers") from None
    if not (0 < w <= MAX_MAP_M and 0 < h <= MAX_MAP_M):
        raise CapsprepError(f"map {nmap.map_name}: canvas_edge {w:g} x {h:g} m is no city's (at most "
                            f"{MAX_MAP_M / 1000:g} km a side): the map expansion file is damaged")
    return w, h


def index_polygons(name: str, polygons: dict[str, list[Polygon]], canvas: tuple[float, float],
                   dropped: dict | None = None) -> MapIndex:
    layers = {layer: LayerIndex(shapely.STRtree(polys), [polygon_rings(p) for p in polys])
              for layer, polys in polygons.items()}
    return MapIndex(name, layers, canvas, dropped or {})


def build_map_index(nmap, names: tuple[str, ...], line_width_m: float = layers.LINE_WIDTH_M) -> MapIndex:
    canvas = map_canvas(nmap)
    polygons, dropped = {}, {}
    for layer in names:
        polygons[layer] = layer_polygons(nmap, layer, dropped, line_width_m)
    return index_polygons(nmap.map_name, polygons, canvas, dropped)
