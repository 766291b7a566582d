"""Map geometry of the embedded dataset: a grid road network with lanes, junctions and curves.

Pure geometry (numpy + shapely): `build_network` turns a `MapSpec` into simulation lanes (the
graph cars drive on) and polygons per nuScenes map layer. `dataroot.py` writes them in the
map-expansion v1.3 schema.

Layout: nodes on a grid; an edge between grid neighbours is a two-way road with
`lanes_per_direction` lanes each way. Most roads bend: the middle of the edge swings sideways by
a smooth bump (`bends`), as city streets do, so the road ahead is something only the map shows;
their ends stay straight for the stop lines and crossings. A node with 3 or 4 arms is a junction (a square box with
lane connectors going straight / turning near-side / far-side); a grid corner is a curve of its
own radius, so the map holds curves of several radii. Lane k (0 = next to the centre line) keeps
its index through a junction, which makes every turn a quarter circle tangent to both lanes.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon, box
from shapely.ops import unary_union


@dataclass(frozen=True)
class MapSpec:
    name: str
    xs: tuple[float, ...]  # grid node x coordinates (m)
    ys: tuple[float, ...]
    corner_radii: tuple[float, float, float, float]  # SW, SE, NE, NW curve radii (road centre)
    drive_on_left: bool = False
    lanes_per_direction: int = 2
    lane_width: float = 3.5
    junction_half: float = 12.0
    walkway_width: float = 3.0
    margin: float = 80.0
    carpark_blocks: tuple[int, ...] = (0,)
    # Lateral swing (m, signed) of each road's middle, cycled over the edges in build order; the
    # bend keeps `bend_margin` m straight at both ends. 0 is a straight road.
    bends: tuple[float, ...] = (0.0,)
    bend_margin: float = 25.0


@dataclass
class SimLane:
    """One drivable path of the lane graph: a centre line with arc length, and what follows it."""

    id: int
    kind: str  # "straight" | "curve" | "connector"
    points: np.ndarray  # (M, 2) centre line
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    turn: str = "straight"  # for connectors: "straight" | "near" | "far"
    neighbours: tuple[int | None, int | None] = (None, None)  # (inner, outer) same-direction lanes
    stop_s: float | None = None  # station of a stop line before the junction this lane enters
    arc: dict | None = None  # arc geometry: {"center", "radius", "start_angle", "sweep"}

    def __post_init__(self) -> None:
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.cum[-1])

    def pose_at(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) at station(s) s along the centre line."""
        if np.ndim(s) == 0:
            return self._pose_at_scalar(float(s))
        s = np.clip(s, 0.0, self.length)
        x = np.interp(s, self.cum, self.points[:, 0])
        y = np.interp(s, self.cum, self.points[:, 1])
        i = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.points) - 2)
        d = self.points[i + 1] - self.points[i]
        return x, y, np.arctan2(d[..., 1], d[..., 0])

    def _pose_at_scalar(self, s: float) -> tuple[float, float, float]:
        """pose_at for one station, in plain floats: the simulation asks ~6k times a scene, where numpy's
        per-call overhead was most of the synth's time. The same arithmetic as np.interp (slope times
        offset plus start), so the same bits."""
        if not hasattr(self, "_lists"):
            self._lists = (self.cum.tolist(), self.points[:, 0].tolist(), self.points[:, 1].tolist())
        cum, xs, ys = self._lists
        s = min(max(s, 0.0), self.length)
        i = min(max(bisect.bisect_right(cum, s) - 1, 0), len(cum) - 2)
        if s >= cum[-1]:
            x, y = xs[-1], ys[-1]
        else:
            w = cum[i + 1] - cum[i]
            x = (xs[i + 1] - xs[i]) / w * (s - cum[i]) + xs[i]
            y = (ys[i + 1] - ys[i]) / w * (s - cum[i]) + ys[i]
        return x, y, math.atan2(ys[i + 1] - ys[i], xs[i + 1] - xs[i])

    def curve_speeds(self, a_lat: float) -> tuple[np.ndarray, np.ndarray]:
        """(stations, safe speeds) where the centre line curves: v = sqrt(a_lat / curvature).

        Curvature from the polyline itself, so arcs, connectors and bent roads share one rule.
        """
        if not hasattr(self, "_curve"):
            k = polyline_curvature(self.points)
            sel = k > 1e-3
            self._curve = (self.cum[sel], np.sqrt(a_lat / k[sel]))
        return self._curve


@dataclass
class RoadNetwork:
    spec: MapSpec
    lanes: list[SimLane]
    # layer name -> list of (polygon, attributes); attributes link records (e.g. is_intersection)
    layers: dict[str, list[tuple[Polygon, dict]]]
    drivable: Polygon | MultiPolygon
    blocks: list[Polygon]  # block interiors (off the road, inside the grid)
    carparks: list[Polygon]
    canvas: tuple[float, float]
    edges: list[dict]  # straight roads: endpoints, direction and their sim lanes


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _left(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


def quarter_arc(p0: np.ndarray, h0: np.ndarray, p1: np.ndarray, step: float = 0.5) -> tuple[np.ndarray, dict]:
    """Circular arc from p0 (heading h0) to p1, tangent at both ends: a turn of 90 degrees.

    The tangent lengths from the corner to p0 and p1 are equal by construction of the lanes, so
    the radius is that tangent length.
    """
    d = p1 - p0
    cross = h0[0] * d[1] - h0[1] * d[0]
    side = 1.0 if cross > 0 else -1.0  # +1 turns left
    n = _left(h0) * side
    radius = float(abs(np.dot(d, n)))
    center = p0 + n * radius
    a0 = math.atan2(p0[1] - center[1], p0[0] - center[0])
    sweep = side * math.pi / 2
    k = max(8, int(math.ceil(radius * abs(sweep) / step)))
    ang = a0 + np.linspace(0.0, sweep, k + 1)
    pts = np.stack([center[0] + radius * np.cos(ang), center[1] + radius * np.sin(ang)], axis=1)
    pts[0], pts[-1] = p0, p1
    return pts, {"center": center, "radius": radius, "start_angle": a0, "sweep": sweep}


def polyline_curvature(points: np.ndarray) -> np.ndarray:
    """|curvature| (1/m) at every vertex: heading change over the mean length of its two segments."""
    d = np.diff(points, axis=0)
    if len(d) < 2:
        return np.zeros(len(points))
    seg = np.linalg.norm(d, axis=1)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    k = np.abs(np.diff(h)) / (0.5 * (seg[:-1] + seg[1:]))
    return np.concatenate([[0.0], k, [0.0]])


def left_normals(points: np.ndarray) -> np.ndarray:
    """Unit left normals of a polyline at its vertices (central differences)."""
    t = np.gradient(points, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def bent_road(p0: np.ndarray, p1: np.ndarray, swing: float, margin: float, step: float = 1.0,
              min_radius: float = 40.0) -> np.ndarray:
    """Centre line from p0 to p1 whose middle swings sideways by `swing` m (left positive).

    The offset is swing * sin^2(pi u) over the middle part: zero with zero slope where it joins the
    straight ends, so heading is continuous and the curvature peaks at 2 pi^2 |swing| / L_bend^2.
    The swing is capped so that the centre line's radius stays above `min_radius` (a city street's).
    """
    length = float(np.linalg.norm(p1 - p0))
    u = _unit(p1 - p0)
    if swing == 0.0:
        return np.stack([p0, p1])
    m = min(margin, length / 4)
    cap = (length - 2 * m) ** 2 / (2 * np.pi ** 2 * min_radius)
    swing = float(np.clip(swing, -cap, cap))
    s = np.unique(np.concatenate([[0.0, length], np.arange(m, length - m + 1e-9, step)]))
    x = np.clip((s - m) / (length - 2 * m), 0.0, 1.0)
    off = swing * np.sin(np.pi * x) ** 2
    return p0 + s[:, None] * u + off[:, None] * _left(u)


def lane_polygon(points: np.ndarray, width: float) -> Polygon:
    """A strip of `width` around a centre line, cut square at both ends."""
    poly = LineString(points).buffer(width / 2.0, cap_style="flat", join_style="round", quad_segs=8)
    return shapely.make_valid(poly) if not poly.is_valid else poly


@dataclass(frozen=True)
class _Grid:
    """What every step of `build_network` derives from the spec: the grid, lane sizes and which nodes are curves."""

    spec: MapSpec

    @property
    def nx(self) -> int:
        return len(self.spec.xs)

    @property
    def ny(self) -> int:
        return len(self.spec.ys)

    @property
    def half_road(self) -> float:
        return self.spec.lane_width * self.spec.lanes_per_direction

    @property
    def side(self) -> float:
        return 1.0 if self.spec.drive_on_left else -1.0  # lanes lie on this side of the left normal

    @cached_property
    def corners(self) -> dict[tuple[int, int], float]:
        nx, ny, r = self.nx, self.ny, self.spec.corner_radii
        return {(0, 0): r[0], (nx - 1, 0): r[1], (nx - 1, ny - 1): r[2], (0, ny - 1): r[3]}

    def pos(self, i: int, j: int) -> np.ndarray:
        return np.array([self.spec.xs[i], self.spec.ys[j]], dtype=float)

    def arms(self, i: int, j: int) -> list[tuple[int, int]]:
        out = [(i + di, j + dj) for di, dj in ((1, 0), (0, 1), (-1, 0), (0, -1))]
        return [(a, b) for a, b in out if 0 <= a < self.nx and 0 <= b < self.ny]

    def setback(self, node: tuple[int, int]) -> float:
        return self.corners.get(node, self.spec.junction_half)


# node -> neighbour -> the sim lanes (k = 0 next to the centre line) between them, arriving or leaving
LaneEnds = dict[tuple, dict[tuple, list[int]]]
Layers = dict[str, list[tuple[Polygon, dict]]]


def build_network(spec: MapSpec) -> RoadNetwork:
    g = _Grid(spec)
    lanes: list[SimLane] = []
    layers: Layers = {k: [] for k in (
        "road_segment", "road_block", "lane", "lane_connector", "ped_crossing", "walkway",
        "stop_line", "carpark_area")}
    in_lanes, out_lanes, edges = _straight_roads(g, lanes, layers)
    # Nodes: curves at grid corners, junction boxes elsewhere.
    for i in range(g.nx):
        for j in range(g.ny):
            if (i, j) in g.corners:
                _corner_curve(g, (i, j), lanes, layers, in_lanes, out_lanes)
            else:
                _junction(g, (i, j), lanes, layers, in_lanes, out_lanes)
    for lane in lanes:
        layer = "lane_connector" if lane.kind == "connector" else "lane"
        layers[layer].append((lane_polygon(lane.points, spec.lane_width), {"sim_lane": lane.id}))
    drivable, blocks, carparks = _surfaces(spec, layers)
    canvas = (max(spec.xs) + spec.margin, max(spec.ys) + spec.margin)
    return RoadNetwork(spec=spec, lanes=lanes, layers=layers, drivable=drivable, blocks=blocks,
                       carparks=carparks, canvas=canvas, edges=edges)


def _straight_roads(g: _Grid, lanes: list[SimLane], layers: Layers) -> tuple[LaneEnds, LaneEnds, list[dict]]:
    """A two-way road between every pair of grid neighbours: its segment, a block and lanes per
    direction, and a crossing and stop line where it enters a junction."""
    spec, half_road, n_l, w = g.spec, g.half_road, g.spec.lanes_per_direction, g.spec.lane_width
    in_lanes: LaneEnds = {}
    out_lanes: LaneEnds = {}
    edges: list[dict] = []
    for i in range(g.nx):
        for j in range(g.ny):
            for nb in ((i + 1, j), (i, j + 1)):
                if nb[0] >= g.nx or nb[1] >= g.ny:
                    continue
                a, b = (i, j), nb
                pa, pb = g.pos(*a), g.pos(*b)
                u = _unit(pb - pa)
                start, end = pa + u * g.setback(a), pb - u * g.setback(b)
                centre = bent_road(start, end, spec.bends[len(edges) % len(spec.bends)], spec.bend_margin)
                seg_poly = lane_polygon(centre, 2 * half_road)
                layers["road_segment"].append((seg_poly, {"is_intersection": False, "edge": (a, b)}))
                edge = {"a": a, "b": b, "start": start, "end": end, "u": u, "centre": centre, "lanes": {}}
                for direction, (src, dst, line) in enumerate(((a, b, centre), (b, a, centre[::-1]))):
                    p1 = line[-1]
                    ud = _unit(line[-1] - line[-2])
                    nrm = _left(ud) * g.side
                    normals = left_normals(line) * g.side
                    layers["road_block"].append((lane_polygon(line + normals * half_road / 2, half_road),
                                                 {"edge": (a, b), "direction": direction}))
                    ids = []
                    for k in range(n_l):
                        lane = SimLane(id=len(lanes), kind="straight", points=line + normals * (k + 0.5) * w)
                        lanes.append(lane)
                        ids.append(lane.id)
                    for k, lid in enumerate(ids):
                        lanes[lid].neighbours = (ids[k - 1] if k > 0 else None, ids[k + 1] if k + 1 < n_l else None)
                    in_lanes.setdefault(dst, {})[src] = ids
                    out_lanes.setdefault(src, {})[dst] = ids
                    edge["lanes"][direction] = ids
                    # Junction approach: pedestrian crossing, then a stop line before it.
                    if dst not in g.corners:
                        cross = lane_polygon(np.stack([p1 - ud * 4.0, p1]), 2 * half_road)
                        layers["ped_crossing"].append((cross, {"edge": (a, b), "node": dst}))
                        stop = lane_polygon(np.stack([p1 - ud * 5.0, p1 - ud * 4.4]), half_road)
                        stop = shapely.affinity.translate(stop, *(nrm * half_road / 2))
                        layers["stop_line"].append((stop, {"edge": (a, b), "direction": direction}))
                        for lid in ids:
                            lanes[lid].stop_s = lanes[lid].length - 5.0
                edges.append(edge)
    return in_lanes, out_lanes, edges


def _corner_curve(g: _Grid, node: tuple[int, int], lanes: list[SimLane], layers: Layers,
                  in_lanes: LaneEnds, out_lanes: LaneEnds) -> None:
    """A grid corner: each lane turns through a quarter circle into the same lane of the other arm."""
    n_l, r, pn = g.spec.lanes_per_direction, g.corners[node], g.pos(*node)
    (n1, n2) = g.arms(*node)
    for src, dst in ((n1, n2), (n2, n1)):
        for k, lid_in in enumerate(in_lanes[node][src]):
            lid_out = out_lanes[node][dst][k]
            p0, p1 = lanes[lid_in].points[-1], lanes[lid_out].points[0]
            h0 = _unit(lanes[lid_in].points[-1] - lanes[lid_in].points[-2])
            pts, arc = quarter_arc(p0, h0, p1)
            lane = SimLane(id=len(lanes), kind="curve", points=pts, arc=arc)
            lanes.append(lane)
            _link(lanes, lid_in, lane.id)
            _link(lanes, lane.id, lid_out)
    u1, u2 = _unit(g.pos(*n1) - pn), _unit(g.pos(*n2) - pn)
    centre_pts, _ = quarter_arc(pn + u1 * r, -u1, pn + u2 * r)
    layers["road_segment"].append((lane_polygon(centre_pts, 2 * g.half_road),
                                   {"is_intersection": False, "node": node}))
    for lid in range(len(lanes) - 2 * n_l, len(lanes)):
        lanes[lid].neighbours = _curve_neighbours(lanes, lid, n_l)


def _junction(g: _Grid, node: tuple[int, int], lanes: list[SimLane], layers: Layers,
              in_lanes: LaneEnds, out_lanes: LaneEnds) -> None:
    """A junction box with lane connectors from every arm to every other: straight on in every
    lane, near-side turns from the outer lane, far-side turns from the inner one."""
    n_l, jb, pn = g.spec.lanes_per_direction, g.spec.junction_half, g.pos(*node)
    layers["road_segment"].append((box(pn[0] - jb, pn[1] - jb, pn[0] + jb, pn[1] + jb),
                                   {"is_intersection": True, "node": node}))
    for src, ids_in in in_lanes[node].items():
        h_in = _unit(pn - g.pos(*src))
        for dst, ids_out in out_lanes[node].items():
            if dst == src:
                continue  # no U-turns
            h_out = _unit(g.pos(*dst) - pn)
            cross = h_in[0] * h_out[1] - h_in[1] * h_out[0]
            if abs(cross) < 1e-9:
                turn, ks = "straight", range(n_l)
            else:
                # near-side turns (right when driving on the right) use the outer lane
                near = (cross < 0) != g.spec.drive_on_left
                turn, ks = ("near", [n_l - 1]) if near else ("far", [0])
            for k in ks:
                p0, p1 = lanes[ids_in[k]].points[-1], lanes[ids_out[k]].points[0]
                if turn == "straight":
                    pts, arc = np.stack([p0, p1]), None
                else:
                    pts, arc = quarter_arc(p0, h_in, p1)
                lane = SimLane(id=len(lanes), kind="connector", points=pts, turn=turn, arc=arc)
                lanes.append(lane)
                _link(lanes, ids_in[k], lane.id)
                _link(lanes, lane.id, ids_out[k])


def _surfaces(spec: MapSpec, layers: Layers) -> tuple[Polygon | MultiPolygon, list[Polygon], list[Polygon]]:
    """(drivable area, block interiors, car parks): the roads plus a car park beside the road in some
    blocks, with a walkway around it all."""
    road_union = unary_union([p for p, _ in layers["road_segment"]])
    blocks_raw = _holes(road_union)
    carparks = []
    for bi in spec.carpark_blocks:
        if bi < len(blocks_raw):
            bx0, by0, bx1, by1 = blocks_raw[bi].bounds
            cp = box(bx0 + 20.0, by0, min(bx0 + 60.0, bx1 - 10.0), by0 + 25.0)
            carparks.append(cp)
            layers["carpark_area"].append((cp, {"block": bi}))
    drivable = unary_union([road_union, *carparks])
    walk = drivable.buffer(spec.walkway_width, join_style="mitre").difference(drivable)
    for wp in getattr(walk, "geoms", [walk]):
        if wp.area > 1.0:
            layers["walkway"].append((wp, {}))
    blocks = [b.buffer(-spec.walkway_width, join_style="mitre") for b in _holes(drivable)]
    return drivable, blocks, carparks


def _link(lanes: list[SimLane], a: int, b: int) -> None:
    lanes[a].successors.append(b)
    lanes[b].predecessors.append(a)


def _curve_neighbours(lanes: list[SimLane], lid: int, n_l: int) -> tuple[int | None, int | None]:
    """Curve lanes of one direction were appended consecutively, inner (k=0) first."""
    base = lid - ((lid - (len(lanes) - 2 * n_l)) % n_l)
    k = lid - base
    return (base + k - 1 if k > 0 else None, base + k + 1 if k + 1 < n_l else None)


def _holes(geom: Polygon | MultiPolygon) -> list[Polygon]:
    polys = getattr(geom, "geoms", [geom])
    holes = [Polygon(ring) for p in polys for ring in p.interiors]
    return sorted(holes, key=lambda h: (round(h.centroid.y, 3), round(h.centroid.x, 3)))


def city_spec(name: str, junctions: int, corner_radii: tuple[float, float, float, float], drive_on_left: bool,
              carpark_blocks: tuple[int, ...], bends: tuple[float, ...]) -> MapSpec:
    """A city-sized grid: `junctions` x `junctions` nodes 110 m apart (thousands of lane records, and a
    map-expansion file of 40-85 MB, like the real nuScenes maps)."""
    xs = tuple(100.0 + 110.0 * i for i in range(junctions))
    return MapSpec(name, xs, xs, corner_radii, drive_on_left=drive_on_left, carpark_blocks=carpark_blocks,
                   bends=bends)


def default_specs(city: bool = False, four_cities: bool = False) -> list[MapSpec]:
    """The locations the embedded scenes drive on: two (the other two maps: `map_only_specs`), or with
    `four_cities` all four, city-sized, as in v1.0-trainval."""
    boston_city = city_spec("boston-seaport", 16, (15.0, 25.0, 40.0, 60.0), False, (0, 7, 40),
                            (0.0, 6.0, -4.0, 0.0, 5.0, -7.0, 3.0))
    if four_cities:
        return [boston_city,
                city_spec("singapore-onenorth", 14, (20.0, 50.0, 30.0, 35.0), True, (1, 20),
                          (-8.0, 0.0, 12.0, -11.0, 6.0, 0.0, 9.0, -13.0)),
                city_spec("singapore-queenstown", 13, (25.0, 20.0, 30.0, 40.0), True, (1, 30),
                          (0.0, 8.0, -6.0, 4.0, 0.0, -9.0)),
                city_spec("singapore-hollandvillage", 12, (20.0, 30.0, 25.0, 35.0), True, (2,),
                          (6.0, -5.0, 0.0, 7.0, -3.0))]
    boston = boston_city if city else MapSpec(
        "boston-seaport", (100.0, 280.0, 500.0), (100.0, 300.0, 480.0), (15.0, 25.0, 40.0, 60.0),
        carpark_blocks=(0, 3), bends=(10.0, -14.0, 0.0, 7.0, -9.0, 12.0, -6.0))
    onenorth = MapSpec("singapore-onenorth", (100.0, 250.0, 450.0), (100.0, 270.0, 430.0, 640.0),
                       (20.0, 50.0, 30.0, 35.0), drive_on_left=True, carpark_blocks=(1,),
                       bends=(-8.0, 0.0, 12.0, -11.0, 6.0, 0.0, 9.0, -13.0))
    return [boston, onenorth]


def map_only_specs() -> list[MapSpec]:
    """The two nuScenes maps no embedded scene drives on: small but whole networks (lanes, connectors,
    walkways), so that every map file is a usable map to any tool that loads all four."""
    return [MapSpec("singapore-hollandvillage", (100.0, 230.0, 360.0), (100.0, 240.0), (20.0, 30.0, 25.0, 35.0),
                    drive_on_left=True, bends=(6.0, -5.0, 0.0)),
            MapSpec("singapore-queenstown", (100.0, 240.0, 400.0), (100.0, 230.0), (25.0, 20.0, 30.0, 40.0),
                    drive_on_left=True, carpark_blocks=(1,), bends=(0.0, 8.0, -6.0))]
