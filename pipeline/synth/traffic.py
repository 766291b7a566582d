"""Agents of the embedded dataset: cars that follow lanes, pedestrians on walkways, parked cars.

Cars follow the lane graph of `roads.py` with an intelligent-driver-model (IDM) speed law: they
keep a desired speed (0-15 m/s), slow for curves (lateral acceleration bound), follow the car
ahead, brake smoothly to stop at stop lines and wait there, choose straight / turn at junctions
by their lane, and now and then change lane on straights. "Ghost" cars drive on unmapped ground
(inside a block, or off the map's extent) so that the broken-map filter has real work.

Everything is simulated at 10 Hz from a seeded `numpy.random.Generator`; `sample_track`
interpolates a track at the scene's (jittered) 2 Hz sample timestamps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Point

from capsprep.pipeline.synth.roads import RoadNetwork, SimLane

DT = 0.1
A_MAX, B_COMF, A_LAT = 1.6, 2.2, 2.2  # m/s^2: IDM acceleration, comfortable braking, lateral bound
GAP_MIN, HEADWAY = 2.5, 1.4  # m, s
LANE_CHANGE_S = 4.0
TURN_WEIGHT = 0.35  # a turning successor's weight at a junction, against 0.6 for going straight (`--no-junctions`)
# junction scenes (the default): cars start this near the scene's junction, and a turn weighs this against 0.6
JUNCTION_RADIUS, JUNCTION_TURN_WEIGHT = 100.0, 0.9

VEHICLE_TYPES = (  # category, probability, (width, length, height) mean, spread
    ("vehicle.car", 0.84, (1.9, 4.6, 1.7), 0.1),
    ("vehicle.truck", 0.1, (2.5, 7.2, 3.0), 0.15),
    ("vehicle.bus.rigid", 0.06, (2.9, 11.0, 3.4), 0.05),
)


@dataclass
class Track:
    kind: str  # "vehicle" | "ghost" | "parked" | "pedestrian" | "ego"
    category: str
    size: tuple[float, float, float]  # nuScenes order: width, length, height
    t: np.ndarray  # (N,) seconds from the scene start
    xy: np.ndarray  # (N, 2) global metres
    yaw: np.ndarray  # (N,) radians, continuous (unwrapped)
    attribute: str = ""


@dataclass
class _Car:
    lane: int
    s: float
    v: float
    v_des: float
    length: float
    route: list[int]
    stops: bool  # whether it stops at the next stop line
    turn_weight: float = TURN_WEIGHT
    wait_until: float | None = None
    stopped_at: set = field(default_factory=set)
    lc: tuple | None = None  # (target lane, t0): a lane change in progress
    log_xy: list = field(default_factory=list)
    log_yaw: list = field(default_factory=list)


def _vehicle_type(rng: np.random.Generator) -> tuple[str, tuple[float, float, float]]:
    probs = np.array([p for _, p, _, _ in VEHICLE_TYPES])
    cat, _, mean, spread = VEHICLE_TYPES[int(rng.choice(len(VEHICLE_TYPES), p=probs / probs.sum()))]
    scale = 1.0 + spread * rng.uniform(-1, 1)
    return cat, (round(mean[0] * (1 + 0.3 * (scale - 1)), 3), round(mean[1] * scale, 3), round(mean[2], 3))


def _choose_successor(net: RoadNetwork, lane: SimLane, rng: np.random.Generator,
                      turn_weight: float = TURN_WEIGHT) -> int:
    succ = lane.successors
    weights = np.array([0.6 if net.lanes[s].turn == "straight" else turn_weight for s in succ])
    return int(succ[int(rng.choice(len(succ), p=weights / weights.sum()))])


def _extend_route(net: RoadNetwork, car: _Car, rng: np.random.Generator, ahead_m: float = 120.0) -> None:
    dist = net.lanes[car.route[0]].length - car.s
    for lid in car.route[1:]:
        dist += net.lanes[lid].length
    while dist < ahead_m:
        nxt = _choose_successor(net, net.lanes[car.route[-1]], rng, car.turn_weight)
        car.route.append(nxt)
        dist += net.lanes[nxt].length


def _speed_limit_ahead(net: RoadNetwork, car: _Car) -> float:
    """Highest speed from which the car can still brake comfortably to every curve's safe speed."""
    limit = math.inf
    dist = -car.s
    for lid in car.route:
        lane = net.lanes[lid]
        st, v_c = lane.curve_speeds(A_LAT)
        if len(st):
            d = np.maximum(dist + st, 0.0)
            limit = min(limit, float(np.min(np.sqrt(v_c * v_c + 2 * B_COMF * d))))
        dist += lane.length
        if dist > 80:
            break
    return limit


def _gap_ahead(net: RoadNetwork, car: _Car, cars: list[_Car], t: float) -> tuple[float, float]:
    """Bumper gap and speed of the nearest obstacle on the route: a car, or a stop line to stop at."""
    best_gap, best_v = math.inf, 0.0
    offset = -car.s
    for depth, lid in enumerate(car.route[:4]):
        lane = net.lanes[lid]
        for other in cars:
            if other is car or other.lane != lid:
                continue
            gap = offset + other.s - (car.length + other.length) / 2
            if gap > -1.0 and (depth > 0 or other.s > car.s) and gap < best_gap:
                best_gap, best_v = max(gap, 0.1), other.v
        if lane.stop_s is not None and car.stops and lid not in car.stopped_at:
            gap = offset + lane.stop_s - car.length / 2
            if -1.0 < gap < best_gap:
                best_gap, best_v = max(gap, 0.1), 0.0
        offset += lane.length
        if offset > 100:
            break
    return best_gap, best_v


def _idm(v: float, v0: float, gap: float, v_lead: float) -> float:
    s_star = GAP_MIN + v * HEADWAY + v * (v - v_lead) / (2 * math.sqrt(A_MAX * B_COMF))
    free = 1 - (v / max(v0, 0.1)) ** 4
    return A_MAX * (free - (max(s_star, 0.0) / gap) ** 2 if math.isfinite(gap) else free)


def _smoothstep(x: float) -> tuple[float, float]:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3 - 2 * x), 6 * x * (1 - x)


def _spawn_cars(net: RoadNetwork, rng: np.random.Generator, n: int, centre: np.ndarray,
                junction: bool = False) -> list[_Car]:
    """`n` cars on the straights around `centre`: whole straights whose middle is within 110 m (the default), or,
    around a junction, the stretches of straights within JUNCTION_RADIUS of it (a straight's middle may lie a
    block away from the junctions at its ends)."""
    if junction:
        near, spans = [], []
        for ln in net.lanes:
            if ln.kind == "straight" and (span := _span_within(ln, centre, JUNCTION_RADIUS)) is not None:
                near.append(ln)
                spans.append(span)
    else:
        near = [ln for ln in net.lanes if ln.kind == "straight"
                and np.linalg.norm(ln.points.mean(axis=0) - centre) < 110.0 and ln.length > 30]
        spans = [(5.0, ln.length - 5.0) for ln in near]
    turn_weight = JUNCTION_TURN_WEIGHT if junction else TURN_WEIGHT
    cars: list[_Car] = []
    tries = 0
    while len(cars) < n and tries < 50 * n:
        tries += 1
        k = int(rng.integers(len(near)))
        lane = near[k]
        s = float(rng.uniform(*spans[k]))
        if any(c.lane == lane.id and abs(c.s - s) < 14.0 for c in cars):
            continue
        v_des = float(rng.uniform(6.0, 14.5))
        cars.append(_Car(lane=lane.id, s=s, v=v_des * float(rng.uniform(0.3, 1.0)), v_des=v_des,
                         length=0.0, route=[lane.id], stops=bool(rng.random() < 0.7), turn_weight=turn_weight))
    return cars


def _span_within(lane: SimLane, centre: np.ndarray, radius: float) -> tuple[float, float] | None:
    """(first, last) arc length of the lane within `radius` of `centre`, 5 m from either end; None if under 10 m."""
    s = np.arange(5.0, lane.length - 5.0, 1.0)
    if len(s) < 2:
        return None
    x, y, _ = lane.pose_at(s)
    inside = s[np.hypot(np.asarray(x) - centre[0], np.asarray(y) - centre[1]) < radius]
    return (float(inside.min()), float(inside.max())) if len(inside) and inside.max() - inside.min() >= 10.0 else None


def simulate_vehicles(net: RoadNetwork, rng: np.random.Generator, n: int, duration: float,
                      *, junctions: bool, warmup: float = 6.0) -> tuple[list[Track], np.ndarray]:
    """Simulate `n` lane-following cars; the first is the ego car. Returns tracks and the fine time grid.

    junctions: the scene is centred on a junction, its cars start on the straights within JUNCTION_RADIUS of it,
    and a turn weighs JUNCTION_TURN_WEIGHT against going straight's 0.6 (60 % of a lane's junctions turned, 37 %
    off): futures that turn as often as real traffic's (`python -m bench.traffic`). Off, the scene is centred on a
    straight, as the embedded data was until 2026-12-24."""
    kind = "connector" if junctions else "straight"
    around = [ln for ln in net.lanes if ln.kind == kind and (junctions or ln.length > 30)]
    centre = around[int(rng.integers(len(around)))].points.mean(axis=0)
    cars = _spawn_cars(net, rng, n, centre, junctions)
    types = [_vehicle_type(rng) for _ in cars]
    types[0] = ("vehicle.car", (1.73, 4.08, 1.56))  # the ego car (a Renault Zoe, as in nuScenes)
    for car, (_, size) in zip(cars, types):
        car.length = size[1]
    steps = int(round((duration + warmup) / DT)) + 1
    for step in range(steps):
        t = step * DT - warmup
        for car in cars:
            _extend_route(net, car, rng)
        accels = []
        for car in cars:
            gap, v_lead = _gap_ahead(net, car, cars, t)
            v0 = min(car.v_des, _speed_limit_ahead(net, car))
            accels.append(max(-6.0, min(A_MAX, _idm(car.v, v0, gap, v_lead))))
        for car, a in zip(cars, accels):
            _advance(net, car, a, t, rng)
            _log_pose(net, car, t)
    t_grid = np.arange(steps) * DT - warmup
    keep = t_grid >= -1e-9
    tracks = []
    for i, (car, (cat, size)) in enumerate(zip(cars, types)):
        xy = np.array(car.log_xy)[keep]
        yaw = np.unwrap(np.array(car.log_yaw)[keep])
        attr = "vehicle.moving"
        tracks.append(Track("ego" if i == 0 else "vehicle", cat, size, t_grid[keep], xy, yaw, attr))
    return tracks, t_grid[keep]


def _advance(net: RoadNetwork, car: _Car, a: float, t: float, rng: np.random.Generator) -> None:
    lane = net.lanes[car.lane]
    # Waiting at a stop line: hold still until the wait is over, then go.
    if lane.stop_s is not None and car.stops and car.lane not in car.stopped_at:
        if car.v < 0.15 and abs(car.s + car.length / 2 - lane.stop_s) < 4.0:
            if car.wait_until is None:
                car.wait_until = t + float(rng.uniform(1.0, 3.5))
            if t >= car.wait_until:
                car.stopped_at.add(car.lane)
                car.wait_until = None
            car.v = 0.0
            return
    car.v = max(0.0, car.v + a * DT)
    car.s += car.v * DT
    if car.lc is None and lane.kind == "straight" and car.v > 4.0 and rng.random() < 0.03 * DT:
        target = [nb for nb in lane.neighbours if nb is not None]
        if target and lane.length - car.s > car.v * LANE_CHANGE_S + 15.0:
            tgt = target[int(rng.integers(len(target)))]
            car.lc = (tgt, t)
    if car.lc is not None and t - car.lc[1] >= LANE_CHANGE_S:
        car.s *= net.lanes[car.lc[0]].length / lane.length  # same place on the (bent) neighbour
        car.lane, car.route, car.lc = car.lc[0], [car.lc[0]], None
        car.stops = bool(rng.random() < 0.7)
        _extend_route(net, car, rng)
    while car.s > net.lanes[car.lane].length:
        car.s -= net.lanes[car.lane].length
        car.route.pop(0)
        car.lane = car.route[0]
        if net.lanes[car.lane].kind != "connector":
            car.stops = bool(rng.random() < 0.7) if net.lanes[car.lane].stop_s is not None else car.stops


def _log_pose(net: RoadNetwork, car: _Car, t: float) -> None:
    lane = net.lanes[car.lane]
    x, y, h = lane.pose_at(car.s)
    xy = np.array([float(x), float(y)])
    yaw = float(h)
    if car.lc is not None:
        frac, dfrac = _smoothstep((t - car.lc[1]) / LANE_CHANGE_S)
        target = net.lanes[car.lc[0]]
        tx, ty, _ = target.pose_at(car.s * target.length / lane.length)
        off = np.array([float(tx), float(ty)]) - xy  # across to the neighbour, which may bend
        xy = xy + off * frac
        lateral_rate = np.linalg.norm(off) * dfrac / LANE_CHANGE_S
        side = math.copysign(1.0, math.cos(h) * off[1] - math.sin(h) * off[0])
        yaw += side * math.atan2(lateral_rate, max(car.v, 0.5))
    car.log_xy.append(xy)
    car.log_yaw.append(yaw)


def simulate_pedestrians(net: RoadNetwork, rng: np.random.Generator, n: int, t: np.ndarray,
                         centre: np.ndarray) -> list[Track]:
    blocks = sorted(net.blocks, key=lambda b: b.distance(Point(centre)))[:2]
    tracks = []
    for i in range(n):
        path = blocks[i % len(blocks)].buffer(1.5, join_style="mitre").exterior
        speed = float(rng.uniform(1.0, 1.6)) * (1 if rng.random() < 0.5 else -1)
        s0 = float(rng.uniform(0, path.length))
        s = (s0 + speed * t) % path.length
        pts = shapely.get_coordinates(shapely.line_interpolate_point(path, s))
        d = np.gradient(pts, axis=0) * np.sign(speed)
        yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        tracks.append(Track("pedestrian", "human.pedestrian.adult", (0.68, 0.72, 1.76), t, pts, yaw,
                            "pedestrian.moving"))
    return tracks


def parked_cars(net: RoadNetwork, rng: np.random.Generator, n: int, t: np.ndarray) -> list[Track]:
    tracks = []
    if not net.carparks:
        return tracks
    for i in range(n):
        cp = net.carparks[i % len(net.carparks)]
        x0, y0, x1, y1 = cp.bounds
        slot = i // len(net.carparks)
        x = x0 + 3.0 + 2.8 * (slot % 12)
        y = y0 + (6.0 if (slot // 12) % 2 == 0 else 19.0)
        yaw = math.pi / 2 + (0.0 if rng.random() < 0.5 else math.pi) + float(rng.normal(0, 0.03))
        _, size = _vehicle_type(rng)
        xy = np.repeat([[x, y]], len(t), axis=0)
        tracks.append(Track("parked", "vehicle.car", size, t, xy, np.full(len(t), yaw), "vehicle.parked"))
    return tracks


def ghost_cars(net: RoadNetwork, rng: np.random.Generator, t: np.ndarray, centre: np.ndarray) -> list[Track]:
    """Cars on ground the map does not cover: one crossing a block interior, one off the map's extent."""
    tracks = []
    block = min(net.blocks, key=lambda b: b.distance(Point(centre)))
    inner = block.buffer(-6.0)
    x0, y0, x1, y1 = inner.bounds
    horizontal = (x1 - x0) >= (y1 - y0)
    u = np.array([1.0, 0.0]) if horizontal else np.array([0.0, 1.0])
    # Across the block's middle, clipped to the block: bent roads bulge into some blocks.
    mid = LineString([(x0, (y0 + y1) / 2), (x1, (y0 + y1) / 2)] if horizontal
                     else [((x0 + x1) / 2, y0), ((x0 + x1) / 2, y1)]).intersection(inner)
    piece = max(getattr(mid, "geoms", [mid]), key=lambda g: g.length)
    start = np.array(min(piece.coords, key=lambda c: c[0] if horizontal else c[1]))
    speed = min(7.0, piece.length / (t[-1] + 1.0))
    off_map = np.array([net.canvas[0] + 40.0, float(rng.uniform(50, net.canvas[1] - 200))])
    for origin, dirn, v in ((start, u, speed), (off_map, np.array([0.0, 1.0]), float(rng.uniform(5, 9)))):
        cat, size = _vehicle_type(rng)
        xy = origin[None, :] + dirn[None, :] * (v * t)[:, None]
        yaw = np.full(len(t), math.atan2(dirn[1], dirn[0]))
        tracks.append(Track("ghost", cat, size, t, xy, yaw, "vehicle.moving"))
    return tracks


def sample_track(track: Track, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a track at the given times (linear interpolation of position and unwrapped yaw)."""
    x = np.interp(times, track.t, track.xy[:, 0])
    y = np.interp(times, track.t, track.xy[:, 1])
    yaw = np.interp(times, track.t, track.yaw)
    return np.stack([x, y], axis=1), yaw
