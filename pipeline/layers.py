"""The layers a render can draw, by name: the one table that the render, the map cache, the broken-map check,
the pictures and the trainer read. A store names its layers (`layer_names`); nothing downstream counts them.

- Polygon layers: the map expansion's polygon layers, filled (the devkit's `non_geometric_polygon_layers`).
- Line layers: its line layers, and the lanes' centre lines (their arcline paths, discretised by the devkit),
  drawn `line_width_m` wide. A line is buffered into a polygon once, when its map is loaded, so every way to
  a chunk (the map cache's tiles, the polygons near a chunk, the warp of a rotated chunk) stays the one
  polygon path, checked against `get_map_mask`.
- `agent`: the agent's own box at each observed step.
"""

from __future__ import annotations

from capsprep.pipeline.errors import CapsprepError

POLYGON = ("road_segment", "road_block", "lane", "ped_crossing", "walkway", "stop_line", "carpark_area",
           "drivable_area")
LINE = ("road_divider", "lane_divider", "lane_centerline")
CENTERLINE = "lane_centerline"  # not a table of the map file: the lanes' arcline paths, discretised
AGENT = "agent"
KNOWN = POLYGON + LINE + (AGENT,)
PAPER = ("road_segment", "drivable_area", "lane", "walkway", AGENT)  # Dulian & Murray's five, in their order
# What render stores by default: the paper's map layers, the painted dividers, then the agent. With the quick
# profile's z floor they beat the paper's five beyond the seed spread on real recordings (ADE/FDE@6s 2.26/5.78
# against 2.30/5.91, two seeds) and lost nothing on the embedded data (docs/real-data.md). The paper profile
# reads the paper's five of them (`capstrain fit --layers`).
DEFAULT = ("road_segment", "drivable_area", "lane", "walkway", "lane_divider", "road_divider", AGENT)
DRIVABLE = "drivable_area"  # what the broken-map check reads: drawn for it, and not stored, when not chosen
CENTERLINE_STEP_M = 0.5  # the devkit's discretisation of an arcline path, finer than a 3 px/m pixel
LINE_WIDTH_M = 0.5  # a line layer's width when drawn (a painted divider is 0.1-0.3 m: at 3 px/m that would vanish)

# Each layer's colour in the pictures (show, the report), RGB in [0, 1]: summed where layers overlap.
COLOURS = {
    "road_segment": (0.30, 0.30, 0.30), "road_block": (0.22, 0.22, 0.30), "lane": (0.10, 0.10, 0.50),
    "ped_crossing": (0.60, 0.35, 0.00), "walkway": (0.10, 0.50, 0.10), "stop_line": (0.70, 0.00, 0.00),
    "carpark_area": (0.35, 0.20, 0.35), "drivable_area": (0.25, 0.25, 0.25), "road_divider": (0.80, 0.80, 0.80),
    "lane_divider": (0.55, 0.55, 0.70), "lane_centerline": (0.00, 0.45, 0.65), AGENT: (0.90, 0.90, 0.00),
}


def check(names) -> tuple[str, ...]:
    """The layers as given, or one line saying which name is wrong (unknown, or twice)."""
    names = tuple(names)
    unknown = [n for n in names if n not in KNOWN]
    if unknown:
        raise CapsprepError(f"unknown layer(s) {', '.join(unknown)}: the layers are {', '.join(KNOWN)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise CapsprepError(f"layer(s) {', '.join(twice)} given twice")
    if not names:
        raise CapsprepError("no layer given: pass at least one of " + ", ".join(KNOWN))
    return names


def map_layers(names) -> tuple[str, ...]:
    """The map's layers of a layer list (all but the agent), in its order."""
    return tuple(n for n in names if n != AGENT)


def drawn(names) -> tuple[str, ...]:
    """What the render draws from the map (and its cache holds): the map layers, and drivable_area after them
    for the broken-map check when it is not one of them."""
    m = map_layers(names)
    return m if DRIVABLE in m else (*m, DRIVABLE)


def is_line(name: str) -> bool:
    return name in LINE


def composite(img, names):
    """[H, W, 3] float RGB in [0, 1] of one step's layers [L, H, W], each in its own colour by name (summed where
    they overlap): the pictures of `capsprep show` and the report."""
    import numpy as np

    out = np.zeros((*img.shape[1:], 3))
    for layer, name in zip(img, names):
        out += (layer[..., None] > 0) * np.asarray(COLOURS[name])
    return np.clip(out, 0, 1)

