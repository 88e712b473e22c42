"""Realistic synthetic traffic scenes written in the Argoverse 2 raw format.

:func:`write_synthetic_av2_split` writes ``<root>/<split>/<scenario_id>/`` folders exactly like the
real dataset: ``scenario_<id>.parquet`` (the 16 official columns and dtypes; 110 steps at 10 Hz,
only the 50 observed ones in the ``test`` split) and ``log_map_archive_<id>.json`` (drivable areas,
lane segments with boundaries, marks, neighbours, predecessors and successors, pedestrian
crossings) that ``av2.map.map_api.ArgoverseStaticMap.from_json`` loads. Only numpy, pandas and
pyarrow are needed. Everything is deterministic from the seed.

The scene (built in a local frame, then rotated and moved to a random place of a city):

* **Road network** (:func:`make_road_network`): a signalised 4-way intersection whose arms leave at
  roughly right angles; each arm is a two-way road of one or two lanes per direction made of a
  straight piece, often a curve (an arc), and another straight piece, cut into lane segments of at
  most 30 m. Intersection lanes (``is_intersection``) join every inbound lane to the outbound lanes
  it can reach: straight on (lane to lane), left turn (inner lane), right turn (outer lane), as
  cubic Bezier curves tangent to both lanes.
* **Vehicles and cyclists** (:func:`simulate_scene`) follow lane routes through the network with
  the intelligent driver model: car following, speed limited by the curvature ahead (slower in
  turns and curves), braking to a stop at red lights (one green phase per arm), accelerating
  away on green, and lane changes along smooth lateral S-curves. Acceleration changes with a
  bounded jerk, speeds stay within 0-15 m/s. Vehicles entering the map appear later; those that
  leave it disappear. ``traffic`` scales the numbers of agents.
* **Pedestrians** walk along the sidewalks or wait and cross at the crosswalks; vehicles stop for
  a pedestrian on (or about to be on) their path.
* Not modelled: yielding between crossing movements (the one-arm-at-a-time signal phases keep
  them apart, except for vehicles still clearing the intersection), bike / bus lanes (every lane
  is ``VEHICLE``), other junction shapes (T-junctions, roundabouts).
* **Measurements**: positions get a slowly varying tracking error plus white noise
  (:data:`POSITION_NOISE`), headings and velocities small white noise (:data:`HEADING_NOISE`,
  :data:`VELOCITY_NOISE`), like a tracker's output.

Tracks: the ``"AV"`` (unscored vehicle), the focal track (category 3) and a few scored tracks
(category 2), chosen among the vehicles observed at step 49 and at every future step (the focal
track preferably one whose future is far from a constant-velocity extrapolation: a turn, a stop,
a lane change), unscored tracks (category 1) and track fragments (category 0, visible for fewer
than 60 steps).
"""

from __future__ import annotations

import json
import uuid
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

NUM_HISTORICAL_STEPS = 50
NUM_FUTURE_STEPS = 60
NUM_STEPS = NUM_HISTORICAL_STEPS + NUM_FUTURE_STEPS
DT = 0.1  # seconds per step
LANE_WIDTH = 3.5  # metres
MAX_SEGMENT_LENGTH = 30.0  # metres per lane segment along an arm
MAX_SPEED = 15.0  # m/s, the highest desired vehicle speed
MAX_ACCELERATION = 2.2  # m/s^2, the highest IDM acceleration of a driver
MAX_DECELERATION = 6.0  # m/s^2, emergency braking
POSITION_NOISE = 0.01  # metres: standard deviation of the white position noise
TRACKING_DRIFT = 0.05  # metres: standard deviation of the slowly varying tracking error
HEADING_NOISE = 0.015  # radians
VELOCITY_NOISE = 0.05  # m/s per component
CITIES = ("austin", "dearborn", "miami", "pittsburgh", "palo-alto", "washington-dc")

SCHEMA = pa.schema(
    [
        ("observed", pa.bool_()),
        ("track_id", pa.string()),
        ("object_type", pa.string()),
        ("object_category", pa.int64()),
        ("timestep", pa.int64()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("scenario_id", pa.string()),
        ("start_timestamp", pa.float64()),
        ("end_timestamp", pa.float64()),
        ("num_timestamps", pa.int64()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
    ]
)
"""The columns and types of the official scenario parquet files."""

_STEP = 0.5  # metres between the samples of dense lane and route polylines
_WARMUP_STEPS = 30  # simulated before step 0 so that the first observed states are settled
_INTERSECTION_RADIUS = 13.0  # metres from the centre to where each arm's lanes start
_VEHICLE_LENGTH = 4.6
_CYCLIST_LENGTH = 1.8


# ------------------------------------------------------------------------------------------
# road network


@dataclass
class Lane:
    """One lane segment; polylines are dense (every ~0.5 m) and in driving direction."""

    id: int
    centerline: np.ndarray  # [P, 2]
    left: np.ndarray  # [P, 2] left boundary
    right: np.ndarray  # [P, 2] right boundary
    is_intersection: bool
    left_mark: str
    right_mark: str
    left_neighbor: int | None = None
    right_neighbor: int | None = None
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    arm: int = -1  # the arm of an arm lane (-1: intersection lane)
    inbound: bool = False  # an arm lane driving towards the intersection
    stop_line: bool = False  # an inbound lane ending at the intersection (a stop line at its end)
    turn: str = "none"  # intersection lanes: "straight" | "left" | "right"


@dataclass
class RoadNetwork:
    """Lanes, crosswalks and drivable areas in the local frame (intersection centre at 0)."""

    lanes: dict[int, Lane]
    crossings: list[tuple[np.ndarray, np.ndarray]]  # (edge1 [2, 2], edge2 [2, 2])
    drivable_areas: list[np.ndarray]  # [V, 2] polygons
    arm_heading: np.ndarray  # [A] outbound direction of each arm
    arm_lanes: np.ndarray  # [A] lanes per direction of each arm
    arm_reference: list[np.ndarray]  # [P, 2] per arm: the road's centre line, outwards

    def entry_lanes(self) -> list[int]:
        """Lanes where traffic enters the map: the outermost inbound segments."""
        return sorted(i for i, lane in self.lanes.items() if lane.inbound and not lane.predecessors)


def _arc_length(points: np.ndarray) -> np.ndarray:
    """``[P]`` cumulative distance along a polyline ``[P, 2]``."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _tangent(points: np.ndarray) -> np.ndarray:
    """``[P]`` direction of a polyline at each point (central differences)."""
    delta = np.gradient(points, axis=0)  # [P, 2]
    return np.arctan2(delta[:, 1], delta[:, 0])


def _left_normal(heading: np.ndarray) -> np.ndarray:
    return np.stack([-np.sin(heading), np.cos(heading)], axis=-1)  # [P, 2]


def _piece(start: np.ndarray, heading: float, length: float, curvature: float) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[P, 2]`` and headings ``[P]`` of a straight piece or an arc, every ~``_STEP`` m."""
    u = np.linspace(0.0, length, max(2, int(np.ceil(length / _STEP)) + 1))  # [P]
    theta = heading + curvature * u  # [P]
    if abs(curvature) < 1e-9:
        points = start + u[:, None] * np.array([np.cos(heading), np.sin(heading)])
    else:
        points = (
            start + np.stack([np.sin(theta) - np.sin(heading), np.cos(heading) - np.cos(theta)], axis=-1) / curvature
        )
    return points, theta


def _arm_sections(rng: np.random.Generator, heading: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The reference line of one arm, outwards from the intersection, as sections ``(points, headings)``."""
    pieces = [(rng.uniform(22.0, 38.0), 0.0)]
    if rng.random() < 0.7:
        angle = rng.uniform(np.radians(20), np.radians(60)) * rng.choice([-1.0, 1.0])
        radius = rng.uniform(40.0, 80.0)
        pieces.append((abs(angle) * radius, np.sign(angle) / radius))
    pieces.append((rng.uniform(20.0, 40.0), 0.0))
    sections = []
    start, theta = _INTERSECTION_RADIUS * np.array([np.cos(heading), np.sin(heading)]), heading
    for length, curvature in pieces:
        count = int(np.ceil(length / MAX_SEGMENT_LENGTH))
        for _ in range(count):
            points, headings = _piece(start, theta, length / count, curvature)
            sections.append((points, headings))
            start, theta = points[-1], headings[-1]
    return sections


def _bezier(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float) -> np.ndarray:
    """A cubic Bezier ``[P, 2]`` from ``p0`` (heading ``h0``) to ``p1`` (heading ``h1``), near-circular."""
    turn = abs(np.arctan2(np.sin(h1 - h0), np.cos(h1 - h0)))
    chord = float(np.linalg.norm(p1 - p0))
    handle = chord / 3 if turn < 1e-3 else chord * (4 / 3) * np.tan(turn / 4) / (2 * np.sin(turn / 2))
    c0 = p0 + handle * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - handle * np.array([np.cos(h1), np.sin(h1)])
    t = np.linspace(0.0, 1.0, max(8, int(np.ceil(chord * 1.3 / _STEP))))[:, None]  # [P, 1]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def _marks(index: int, count: int) -> tuple[str, str]:
    """Left and right mark of lane ``index`` (0 = next to the centre line) of ``count`` lanes."""
    return (
        "DOUBLE_SOLID_YELLOW" if index == 0 else "DASHED_WHITE",
        "SOLID_WHITE" if index == count - 1 else "DASHED_WHITE",
    )


_Ends = dict[tuple[int, str, int], tuple[int, float]]
"""(arm, "in" / "out", lane index) -> (lane id, driving heading) of the lanes at the intersection."""


def _add_arm(lanes: dict[int, Lane], ends: _Ends, arm: int, sections: list, count: int, next_id: int) -> int:
    """Add the lane segments of one arm (``count`` lanes per direction); returns the next free id.

    Outbound lanes (away from the intersection) lie right of the reference line, inbound lanes
    left of it, driving against it; lane 0 of each direction is next to the centre line.
    """
    ids = np.arange(next_id, next_id + 2 * count * len(sections)).reshape(len(sections), 2, count)
    for q, (points, headings) in enumerate(sections):
        normal = _left_normal(headings)  # [P, 2]
        for d, (direction, sign) in enumerate((("out", 1), ("in", -1))):
            chain = ids[:, d]  # [Q, count]
            for j in range(count):
                offset = -sign * (j + 0.5) * LANE_WIDTH
                centre, left, right = (
                    points + (offset + shift) * normal for shift in (0.0, 0.5 * LANE_WIDTH, -0.5 * LANE_WIDTH)
                )
                if direction == "in":  # driving against the reference: reversed, left <-> right
                    centre, left, right = centre[::-1], right[::-1], left[::-1]
                left_mark, right_mark = _marks(j, count)
                lane_id = int(chain[q, j])
                lanes[lane_id] = Lane(
                    id=lane_id,
                    centerline=centre,
                    left=left,
                    right=right,
                    is_intersection=False,
                    left_mark=left_mark,
                    right_mark=right_mark,
                    left_neighbor=int(chain[q, j - 1]) if j > 0 else None,
                    right_neighbor=int(chain[q, j + 1]) if j < count - 1 else None,
                    predecessors=[int(chain[q - sign, j])] if 0 <= q - sign < len(sections) else [],
                    successors=[int(chain[q + sign, j])] if 0 <= q + sign < len(sections) else [],
                    arm=arm,
                    inbound=direction == "in",
                    stop_line=direction == "in" and q == 0,
                )
                if q == 0:
                    ends[(arm, direction, j)] = (lane_id, float(headings[0]) + (np.pi if direction == "in" else 0.0))
    return next_id + ids.size


def _add_connectors(
    lanes: dict[int, Lane], ends: _Ends, arm_heading: np.ndarray, arm_lanes: np.ndarray, next_id: int
) -> None:
    """Intersection lanes from every inbound lane to the outbound lanes it may turn into."""
    for a in range(len(arm_heading)):
        for b in range(len(arm_heading)):
            if a == b:
                continue
            change = np.arctan2(
                np.sin(arm_heading[b] - arm_heading[a] - np.pi), np.cos(arm_heading[b] - arm_heading[a] - np.pi)
            )
            if abs(change) < np.pi / 4:
                pairs = [(j, j, "straight") for j in range(min(arm_lanes[a], arm_lanes[b]))]
            elif change > 0:
                pairs = [(0, 0, "left")]
            else:
                pairs = [(int(arm_lanes[a]) - 1, int(arm_lanes[b]) - 1, "right")]
            for ja, jb, turn in pairs:
                (source_id, h0), (target_id, h1) = ends[(a, "in", ja)], ends[(b, "out", jb)]
                source, target = lanes[source_id], lanes[target_id]
                lanes[next_id] = Lane(
                    id=next_id,
                    centerline=_bezier(source.centerline[-1], h0, target.centerline[0], h1),
                    left=_bezier(source.left[-1], h0, target.left[0], h1),
                    right=_bezier(source.right[-1], h0, target.right[0], h1),
                    is_intersection=True,
                    left_mark="NONE",
                    right_mark="NONE",
                    predecessors=[source.id],
                    successors=[target.id],
                    turn=turn,
                )
                source.successors.append(next_id)
                target.predecessors.append(next_id)
                next_id += 1


def _road_edges(reference: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The right and left road edges ``[P, 2]`` of an arm with ``count`` lanes per direction."""
    normal = _left_normal(_tangent(reference))  # [P, 2]
    half = count * LANE_WIDTH
    return reference - half * normal, reference + half * normal


def make_road_network(rng: np.random.Generator) -> RoadNetwork:
    """A random signalised 4-way intersection with curved arms (see the module docstring)."""
    lanes: dict[int, Lane] = {}
    ends: _Ends = {}
    next_id = int(rng.integers(100_000_000, 400_000_000))
    arm_heading = np.arange(4) * (np.pi / 2) + rng.uniform(-0.15, 0.15, size=4)
    arm_lanes = rng.choice([1, 2], size=4, p=[0.35, 0.65])
    references, crossings, areas, corners = [], [], [], []
    for arm in range(4):
        sections = _arm_sections(rng, float(arm_heading[arm]))
        next_id = _add_arm(lanes, ends, arm, sections, int(arm_lanes[arm]), next_id)
        reference = np.concatenate([points[:-1] for points, _ in sections] + [sections[-1][0][-1:]])
        references.append(reference)
        right, left = _road_edges(reference, int(arm_lanes[arm]))
        areas.append(np.concatenate([right, left[::-1]]))
        corners.extend([right[0], left[0]])
        back = -np.array([np.cos(arm_heading[arm]), np.sin(arm_heading[arm])])  # towards the centre
        edge = np.stack([right[0], left[0]]) + 1.0 * back  # a 3 m wide crosswalk 1 m inside the intersection
        crossings.append((edge, edge + 3.0 * back))
    areas.append(np.array(corners))
    _add_connectors(lanes, ends, arm_heading, arm_lanes, next_id)
    return RoadNetwork(lanes, crossings, areas, arm_heading, arm_lanes, references)


def _simplify(points: np.ndarray, tolerance: float = 0.02) -> np.ndarray:
    """Fewer points for a polyline ``[P, 2]`` of one curvature sign (every lane here is one).

    A polyline within ``tolerance`` metres of its chord becomes its two end points (like the real
    archives' straight boundaries); a curved one keeps a point every ~2 m and its end point.
    """
    start, end = points[0], points[-1]
    direction = end - start
    norm = float(np.linalg.norm(direction))
    offset = points - start  # [P, 2]
    distance = np.abs(direction[0] * offset[:, 1] - direction[1] * offset[:, 0]) / max(norm, 1e-9)  # [P]
    if len(points) <= 2 or distance.max() <= tolerance:
        return np.stack([start, end])
    keep = np.unique(np.concatenate([np.arange(0, len(points), 4), [len(points) - 1]]))
    return points[keep]


# ------------------------------------------------------------------------------------------
# routes


@dataclass
class Route:
    """A path through the network, resampled every ``_STEP`` metres."""

    points: np.ndarray  # [P, 2]
    heading: np.ndarray  # [P] unwrapped
    curvature: np.ndarray  # [P]
    stop_s: float  # arc length of the stop line on the route (inf: none)
    stop_arm: int  # the arm whose signal controls that stop line (-1: none)

    @property
    def length(self) -> float:
        return (len(self.points) - 1) * _STEP


def _resample(points: np.ndarray) -> np.ndarray:
    s = _arc_length(points)
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    points, s = points[keep], s[keep]
    grid = np.arange(0.0, s[-1] + 1e-9, _STEP)
    return np.stack([np.interp(grid, s, points[:, 0]), np.interp(grid, s, points[:, 1])], axis=-1)


def _route(points: np.ndarray, stop_point: np.ndarray | None, stop_arm: int) -> Route:
    points = _resample(points)
    heading = np.unwrap(_tangent(points))  # [P]
    kernel = np.ones(7) / 7
    curvature = np.convolve(np.gradient(heading) / _STEP, kernel, mode="same")  # [P]
    stop_s = np.inf
    if stop_point is not None:
        stop_s = float(np.argmin(np.linalg.norm(points - stop_point, axis=1))) * _STEP
    return Route(points, heading, curvature, stop_s, stop_arm)


def _chain(network: RoadNetwork, start: int, rng: np.random.Generator) -> list[int]:
    """Lane ids from ``start`` following random successors to the end of the map."""
    chain = [start]
    while network.lanes[chain[-1]].successors:
        chain.append(int(rng.choice(network.lanes[chain[-1]].successors)))
    return chain


def _concat(network: RoadNetwork, chain: list[int]) -> np.ndarray:
    return np.concatenate([network.lanes[i].centerline[(1 if k else 0) :] for k, i in enumerate(chain)])


def _stop(network: RoadNetwork, chain: list[int]) -> tuple[np.ndarray | None, int]:
    for lane_id in chain:
        lane = network.lanes[lane_id]
        if lane.stop_line:
            return lane.centerline[-1], lane.arm
    return None, -1


def make_route(network: RoadNetwork, start: int, rng: np.random.Generator, lane_change: bool) -> Route:
    """A random route from lane ``start``, with a lane change on the way where asked and possible."""
    chain = _chain(network, start, rng)
    if lane_change:
        candidates = []
        for k, lane_id in enumerate(chain):
            lane = network.lanes[lane_id]
            if lane.arm < 0:
                break
            for side, neighbour in ((1.0, lane.left_neighbor), (-1.0, lane.right_neighbor)):
                if neighbour is not None:
                    candidates.append((k, side, neighbour))
        rng.shuffle(candidates)
        for k, side, neighbour in candidates:
            run = [i for i in chain[k:] if network.lanes[i].arm >= 0]
            run = run[
                : next((n for n, i in enumerate(run) if network.lanes[i].arm != network.lanes[chain[k]].arm), len(run))
            ]
            a_points = _resample(_concat(network, chain[: k + len(run)]))
            begin = float(
                _arc_length(_concat(network, chain[: k + 1]))[-1] - _arc_length(network.lanes[chain[k]].centerline)[-1]
            )
            begin += rng.uniform(0.0, 10.0)
            duration = rng.uniform(25.0, 40.0)
            if begin + duration > (len(a_points) - 1) * _STEP - 5.0:
                continue
            other = [neighbour] + _chain(network, neighbour, rng)[1:]
            b_points = _concat(network, other)
            first, last = int(begin / _STEP), int((begin + duration) / _STEP)
            u = (np.arange(first, last + 1) - first) / (last - first)
            blend = u**3 * (10 - 15 * u + 6 * u**2)  # smoothstep of order 5: zero lateral speed at both ends
            normal = _left_normal(_tangent(a_points))
            moved = a_points[first : last + 1] + (side * LANE_WIDTH * blend)[:, None] * normal[first : last + 1]
            join = int(np.argmin(np.linalg.norm(b_points - moved[-1], axis=1)))
            points = np.concatenate([a_points[:first], moved, b_points[join + 1 :]])
            return _route(points, *_stop(network, other))
    return _route(_concat(network, chain), *_stop(network, chain))


# ------------------------------------------------------------------------------------------
# simulation


@dataclass
class Track:
    """One simulated agent over the ``NUM_STEPS`` steps (world or local frame)."""

    object_type: str
    position: np.ndarray  # [T, 2]
    heading: np.ndarray  # [T]
    velocity: np.ndarray  # [T, 2]
    visible: np.ndarray  # [T] bool
    category: int = 1
    track_id: str = ""


@dataclass
class _Driver:
    route: Route
    object_type: str
    length: float
    speed: float  # desired speed
    max_accel: float
    comfort_decel: float
    headway: float
    lateral_accel: float
    spawn_step: int  # simulation step (0 = first warm-up step) when it enters
    s: float
    v: float


def _signal_green(
    step: np.ndarray, arm: np.ndarray, order: np.ndarray, green: float, clearance: float, offset: float
) -> np.ndarray:
    """Whether the signal of ``arm`` is green at simulation ``step`` (one phase per arm, in ``order``)."""
    period = green + clearance
    tau = (step * DT + offset) % (len(order) * period)
    phase = (tau // period).astype(np.int64)
    return (order[phase] == arm) & (tau % period < green)


def _idm_accel(
    v: np.ndarray, desired: np.ndarray, gap: np.ndarray, closing: np.ndarray, drivers: list[_Driver]
) -> np.ndarray:
    """Intelligent driver model acceleration ``[N]``."""
    a = np.array([d.max_accel for d in drivers])
    b = np.array([d.comfort_decel for d in drivers])
    headway = np.array([d.headway for d in drivers])
    wanted = 2.0 + np.maximum(0.0, v * headway + v * closing / (2 * np.sqrt(a * b)))  # [N]
    return a * (1 - (v / np.maximum(desired, 0.1)) ** 4 - (wanted / np.maximum(gap, 0.1)) ** 2)


def _simulate_drivers(
    drivers: list[_Driver], walkers: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the drivers, yielding to the pedestrians ``walkers`` [P, S, 2] on their path.

    Returns arc length ``s``, speed ``v`` and activity, each ``[N, NUM_STEPS]`` (warm-up dropped).
    """
    n, steps = len(drivers), _WARMUP_STEPS + NUM_STEPS
    lookahead = 140  # samples: 70 m
    longest = max(len(d.route.points) for d in drivers) + lookahead + 1
    points = np.full((n, longest, 2), 1e6)
    heading = np.zeros((n, longest))
    curve_speed = np.full((n, longest), MAX_SPEED)
    for i, d in enumerate(drivers):
        count = len(d.route.points)
        points[i, :count], heading[i, :count] = d.route.points, d.route.heading
        curve_speed[i, :count] = np.sqrt(d.lateral_accel / np.maximum(np.abs(d.route.curvature), 1e-4))
    lengths = np.array([d.length for d in drivers])
    route_end = np.array([d.route.length for d in drivers])
    stop_s = np.array([d.route.stop_s for d in drivers])
    stop_arm = np.array([d.route.stop_arm for d in drivers])
    spawn = np.array([d.spawn_step for d in drivers])
    cruise = np.array([d.speed for d in drivers]) * (1 + 0.04 * np.sin(rng.uniform(0, 2 * np.pi, n)))
    s = np.array([d.s for d in drivers])
    v = np.array([d.v for d in drivers])
    accel = np.zeros(n)
    comfort = np.array([d.comfort_decel for d in drivers])
    order, green, clearance = rng.permutation(4), rng.uniform(6.0, 9.0), 2.0
    offset = rng.uniform(0.0, 4 * (green + clearance))
    going = np.zeros(n, dtype=bool)  # committed to cross on amber / red
    out_s, out_v, out_active = np.zeros((n, steps)), np.zeros((n, steps)), np.zeros((n, steps), dtype=bool)
    active = np.zeros(n, dtype=bool)
    window = np.arange(lookahead)
    rows = np.arange(n)
    for step in range(steps):
        index = np.clip(np.round(s / _STEP).astype(np.int64), 0, longest - lookahead - 1)
        position = points[rows, index]  # [N, 2]
        direction = heading[rows, index]  # [N]
        entering = (~active) & (spawn == step) & (s < route_end)
        for i in np.flatnonzero(entering):  # enter only where nobody stands
            others = active & (rows != i)
            if others.any() and np.min(np.linalg.norm(position[others] - position[i], axis=1)) < max(12.0, 3.0 * v[i]):
                spawn[i] += 5
            else:
                active[i] = True
        ahead = index[:, None] + window  # [N, W]
        path = points[rows[:, None], ahead[:, ::2]]  # [N, W / 2, 2]: every metre
        dx = path[:, :, None, 0] - position[None, None, :, 0]  # [N, W / 2, N]
        dy = path[:, :, None, 1] - position[None, None, :, 1]  # [N, W / 2, N]
        squared = dx * dx + dy * dy  # [N, W / 2, N]
        nearest = np.argmin(squared, axis=1)  # [N, N]: path sample closest to each other agent
        closest = squared[rows[:, None], nearest, rows[None, :]]  # [N, N]
        path_heading = heading[rows[:, None], index[:, None] + 2 * nearest]  # [N, N]
        aligned = np.cos(direction[None, :] - path_heading) > 0.5  # [N, N]
        blocking = (
            active[None, :] & active[:, None] & (closest < 2.2**2) & aligned & (nearest > 0) & ~np.eye(n, dtype=bool)
        )
        gap = np.where(blocking, nearest * 2 * _STEP - (lengths[:, None] + lengths[None, :]) / 2, np.inf)  # [N, N]
        leader = np.argmin(gap, axis=1)
        free_gap = gap[rows, leader]
        closing = np.where(np.isfinite(free_gap), v - v[leader], 0.0)
        if len(walkers):  # a pedestrian within 2 m of the path ahead, now or in 1.5 s, is a standing obstacle
            soon = walkers[:, [step, min(step + 15, walkers.shape[1] - 1)]].reshape(-1, 2)  # [2 P, 2]
            dx, dy = path[:, :, None, 0] - soon[:, 0], path[:, :, None, 1] - soon[:, 1]  # [N, W / 2, 2 P]
            squared = dx * dx + dy * dy  # [N, W / 2, 2 P]
            near = squared.min(axis=2) < 2.0**2  # [N, W / 2]
            first = np.argmax(near, axis=1)  # [N]
            walker_gap = np.where(near.any(axis=1), first * 2 * _STEP - lengths / 2 - 1.0, np.inf)
            closing = np.where(walker_gap < free_gap, v, closing)
            free_gap = np.minimum(free_gap, walker_gap)
        wanted = _idm_accel(v, cruise, free_gap, closing, drivers)  # [N]
        # red light: brake at the constant deceleration that stops the front 1 m before the line,
        # once it exceeds half the comfortable deceleration; cross when that would be too hard
        red = ~_signal_green(np.full(n, step), stop_arm, order, green, clearance, offset) & (stop_arm >= 0)
        to_line = stop_s - s - lengths / 2 - 1.0
        stop_decel = v**2 / (2 * np.maximum(to_line + 0.3, 0.05))  # [N]
        going = np.where(red, going | (stop_decel > 3.5) | (to_line < -0.5), False)
        braking = red & ~going & (stop_decel > 0.5 * comfort)
        wanted = np.where(braking, np.minimum(wanted, -stop_decel), wanted)
        limit = curve_speed[rows[:, None], ahead]  # [N, W]
        needed = (limit**2 - v[:, None] ** 2) / (2 * (window * _STEP + 3.0))  # [N, W]
        wanted = np.minimum(wanted, np.min(needed, axis=1) * 1.5)
        wanted = np.clip(wanted, -MAX_DECELERATION, None)
        accel = accel + np.clip(wanted - accel, -0.8, 0.5)  # bounded jerk
        accel = np.where(active, accel, 0.0)
        v_next = np.clip(v + accel * DT, 0.0, MAX_SPEED)
        accel = np.where(active, (v_next - v) / DT, 0.0)
        s = np.where(active, s + (v + v_next) / 2 * DT, s)
        v = np.where(active, v_next, v)
        active &= s < route_end - 0.5
        out_s[:, step], out_v[:, step], out_active[:, step] = s, v, active
    return out_s[:, _WARMUP_STEPS:], out_v[:, _WARMUP_STEPS:], out_active[:, _WARMUP_STEPS:]


def _along(route: Route, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``[..., 2]`` and headings ``[...]`` at arc lengths ``s`` of a route (linear interpolation)."""
    u = np.clip(s / _STEP, 0.0, len(route.points) - 1.0)
    i = np.minimum(np.floor(u).astype(np.int64), len(route.points) - 2)
    w = (u - i)[..., None]
    position = (1 - w) * route.points[i] + w * route.points[i + 1]
    heading = (1 - w[..., 0]) * route.heading[i] + w[..., 0] * route.heading[i + 1]
    return position, heading


def _driver(
    network: RoadNetwork,
    rng: np.random.Generator,
    lane_id: int,
    *,
    kind: str,
    spawn_step: int,
    start: float | None = None,
) -> _Driver:
    cyclist = kind == "cyclist"
    route = make_route(network, lane_id, rng, lane_change=not cyclist and rng.random() < 0.35)
    speed = rng.uniform(3.0, 6.5) if cyclist else rng.uniform(8.0, MAX_SPEED - 0.5)
    lane_length = float(_arc_length(network.lanes[lane_id].centerline)[-1])
    return _Driver(
        route=route,
        object_type=kind,
        length=_CYCLIST_LENGTH if cyclist else _VEHICLE_LENGTH,
        speed=speed,
        max_accel=rng.uniform(0.8, 1.5) if cyclist else rng.uniform(1.0, MAX_ACCELERATION),
        comfort_decel=rng.uniform(1.5, 3.0),
        headway=rng.uniform(1.0, 1.8),
        lateral_accel=rng.uniform(1.5, 2.5),
        spawn_step=spawn_step,
        s=rng.uniform(0.0, lane_length) if start is None else start,
        v=speed * rng.uniform(0.3, 1.0),
    )


def _count(rng: np.random.Generator, low: int, high: int, traffic: float) -> int:
    """A random count in ``[low, high)`` scaled by ``traffic`` (at least ``low`` scaled, rounded)."""
    return round(int(rng.integers(low, high)) * traffic)


def _drivers(network: RoadNetwork, rng: np.random.Generator, traffic: float) -> list[_Driver]:
    """The AV first, then vehicles on the roads, vehicles entering later, and cyclists."""
    entries = network.entry_lanes()
    arm_lanes = sorted(i for i, lane in network.lanes.items() if lane.arm >= 0)
    outer = [i for i in arm_lanes if network.lanes[i].right_neighbor is None]
    av = _driver(network, rng, int(rng.choice(entries)), kind="vehicle", spawn_step=0, start=rng.uniform(0.0, 8.0))
    av.speed = rng.uniform(7.0, 10.0)
    drivers, starts = [av], [av.route.points[0]]
    for _ in range(max(1, _count(rng, 9, 17, traffic))):
        lane_id = int(
            rng.choice([i for i in arm_lanes if network.lanes[i].inbound] if rng.random() < 0.7 else arm_lanes)
        )
        driver = _driver(network, rng, lane_id, kind="vehicle", spawn_step=0)
        position, _ = _along(driver.route, np.array(driver.s))
        if min(np.linalg.norm(position - other) for other in starts) < 12.0:
            continue
        drivers.append(driver)
        starts.append(position)
    for _ in range(_count(rng, 2, 6, traffic)):
        spawn = int(rng.integers(1, _WARMUP_STEPS + NUM_STEPS - 20))
        drivers.append(_driver(network, rng, int(rng.choice(entries)), kind="vehicle", spawn_step=spawn, start=0.0))
    for _ in range(_count(rng, 0, 3, traffic)):
        drivers.append(_driver(network, rng, int(rng.choice(outer)), kind="cyclist", spawn_step=0))
    return drivers


def _pedestrian(network: RoadNetwork, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pedestrian's positions ``[S, 2]``, headings ``[S]`` and velocities ``[S, 2]`` (noise-free)
    over the ``S`` simulated steps (warm-up included)."""
    arm = int(rng.integers(0, 4))
    half = int(network.arm_lanes[arm]) * LANE_WIDTH + 2.5
    reference = network.arm_reference[arm]
    side = rng.choice([-1.0, 1.0])
    sidewalk = reference + side * half * _left_normal(_tangent(reference))  # [P, 2] outwards
    if rng.random() < 0.5:  # cross the arm at its crosswalk, then walk on along the sidewalk
        edge1, edge2 = network.crossings[arm]
        middle = (edge1 + edge2) / 2  # [2, 2]: the crosswalk's centre line, across the road
        across = middle if side < 0 else middle[::-1]
        path = np.concatenate([across, sidewalk[::-1][-int(rng.integers(10, 40)) :][::-1]])
    else:
        path = sidewalk[int(rng.integers(0, len(sidewalk) // 2)) :]
        path = path if rng.random() < 0.5 else path[::-1]
    path = _resample(path)
    heading = np.unwrap(_tangent(path))
    times = (np.arange(_WARMUP_STEPS + NUM_STEPS) - _WARMUP_STEPS) * DT
    walking = rng.uniform(0.9, 1.6) if rng.random() < 0.85 else 0.0
    start = rng.uniform(-3.0, 8.0)
    ramp = np.clip((times - start) / 1.5, 0.0, 1.0)  # [T]
    speed = walking * ramp * (1 + 0.08 * np.sin(2 * np.pi * times / rng.uniform(3.0, 6.0) + rng.uniform(0, 2 * np.pi)))
    s = np.minimum(np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * DT)]), (len(path) - 1) * _STEP)
    route = Route(path, heading, np.zeros(len(path)), np.inf, -1)
    position, direction = _along(route, s)
    speed = np.gradient(s, DT)
    if walking == 0.0:
        direction = np.full(len(times), rng.uniform(-np.pi, np.pi))
    velocity = speed[:, None] * np.stack([np.cos(direction), np.sin(direction)], axis=-1)
    return position, direction, velocity


def _measure(
    rng: np.random.Generator, position: np.ndarray, heading: np.ndarray, velocity: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Add tracking error and noise to true states ``[T, 2]``, ``[T]``, ``[T, 2]``."""
    rho = 0.95
    drift = np.zeros_like(position)
    drift[0] = rng.normal(0.0, TRACKING_DRIFT, 2)
    shocks = rng.normal(0.0, TRACKING_DRIFT * np.sqrt(1 - rho**2), position.shape)
    for t in range(1, len(position)):
        drift[t] = rho * drift[t - 1] + shocks[t]
    position = position + drift + rng.normal(0.0, POSITION_NOISE, position.shape)
    heading = np.arctan2(np.sin(heading), np.cos(heading)) + rng.normal(0.0, HEADING_NOISE, heading.shape)
    velocity = velocity + rng.normal(0.0, VELOCITY_NOISE, velocity.shape)
    return position, np.arctan2(np.sin(heading), np.cos(heading)), velocity


@dataclass
class Scene:
    """A generated scenario in the local frame (see :func:`generate_scene`)."""

    network: RoadNetwork
    tracks: list[Track]  # the AV first; tracks with no visible step are left out
    focal_index: int
    true_tracks: list[Track]  # the same agents without measurement noise


def _focal_weight(track: Track) -> float:
    """How far the future leaves a constant-velocity extrapolation from the current step (noise-free)."""
    current = NUM_HISTORICAL_STEPS - 1
    horizon = (NUM_STEPS - 1 - current) * DT
    extrapolated = track.position[current] + horizon * track.velocity[current]
    return float(np.linalg.norm(track.position[-1] - extrapolated))


def simulate_scene(network: RoadNetwork, rng: np.random.Generator, traffic: float = 1.0) -> Scene | None:
    """Simulate agents on ``network``; ``None`` when no vehicle qualifies as the focal track.

    ``traffic`` scales the numbers of vehicles, cyclists and pedestrians (1: about 10-25 agents).
    """
    drivers = _drivers(network, rng, traffic)
    walkers = [_pedestrian(network, rng) for _ in range(_count(rng, 2, 6, traffic))]
    s, v, active = _simulate_drivers(
        drivers, np.array([w[0] for w in walkers]).reshape(-1, _WARMUP_STEPS + NUM_STEPS, 2), rng
    )
    true_tracks = []
    for i, driver in enumerate(drivers):
        position, heading = _along(driver.route, s[i])
        velocity = v[i][:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        true_tracks.append(Track(driver.object_type, position, heading, velocity, active[i].copy()))
    for position, heading, velocity in walkers:
        observed = slice(_WARMUP_STEPS, None)
        true_tracks.append(
            Track(
                "pedestrian", position[observed], heading[observed], velocity[observed], np.ones(NUM_STEPS, dtype=bool)
            )
        )
    true_tracks = [track for track in true_tracks if track.visible.any()]
    if not true_tracks[0].visible.all():
        return None
    eligible = [i for i, t in enumerate(true_tracks) if i > 0 and t.object_type == "vehicle" and t.visible.all()]
    if not eligible:
        return None
    weights = np.array([1.0 + _focal_weight(true_tracks[i]) for i in eligible])
    focal = int(rng.choice(eligible, p=weights / weights.sum()))
    others = [i for i in eligible if i != focal]
    scored = (
        set(rng.choice(others, size=min(len(others), int(rng.integers(1, 5))), replace=False).tolist())
        if others
        else set()
    )
    first_id = int(rng.integers(10_000, 900_000))
    tracks = []
    for i, true in enumerate(true_tracks):
        if i == 0:
            category, track_id = 1, "AV"
        else:
            category = 3 if i == focal else 2 if i in scored else 1 if true.visible.sum() >= 60 else 0
            track_id = str(first_id + 7 * i)
        true.category, true.track_id = category, track_id
        position, heading, velocity = _measure(rng, true.position, true.heading, true.velocity)
        tracks.append(Track(true.object_type, position, heading, velocity, true.visible, category, track_id))
    return Scene(network, tracks, focal, true_tracks)


def generate_scene(seed: int | np.random.SeedSequence, traffic: float = 1.0) -> Scene:
    """A scene (road network + agents) in the local frame, deterministic from ``seed``."""
    rng = np.random.default_rng(seed)
    for _ in range(100):
        scene = simulate_scene(make_road_network(rng), rng, traffic)
        if scene is not None:
            return scene
    raise RuntimeError(f"no scene with a focal vehicle after 100 attempts (seed {seed})")


# ------------------------------------------------------------------------------------------
# Argoverse 2 files


@dataclass(frozen=True)
class WorldFrame:
    """Local -> world: rotate by ``rotation`` radians, then move by ``translation``."""

    rotation: float
    translation: np.ndarray  # [2]

    def points(self, xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        return xy @ np.array([[c, s], [-s, c]]) + self.translation

    def vectors(self, xy: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        return xy @ np.array([[c, s], [-s, c]])

    def headings(self, heading: np.ndarray) -> np.ndarray:
        turned = heading + self.rotation
        return np.arctan2(np.sin(turned), np.cos(turned))


def _json_points(xy: np.ndarray, z: float) -> list[dict[str, float]]:
    return [{"x": round(float(x), 3), "y": round(float(y), 3), "z": z} for x, y in xy]


def map_archive(network: RoadNetwork, frame: WorldFrame, elevation: float = 0.0) -> dict:
    """The ``log_map_archive`` json content of ``network`` in the world ``frame``.

    Polylines are simplified (:func:`_simplify`): straight boundaries keep their two end points, as
    in the real archives; centerlines are written with ``z = 0`` like the real ones.
    """
    lanes = {}
    for lane in network.lanes.values():
        lanes[str(lane.id)] = {
            "centerline": _json_points(frame.points(_simplify(lane.centerline)), 0.0),
            "id": lane.id,
            "is_intersection": lane.is_intersection,
            "lane_type": "VEHICLE",
            "left_lane_boundary": _json_points(frame.points(_simplify(lane.left)), elevation),
            "left_lane_mark_type": lane.left_mark,
            "left_neighbor_id": lane.left_neighbor,
            "predecessors": list(lane.predecessors),
            "right_lane_boundary": _json_points(frame.points(_simplify(lane.right)), elevation),
            "right_lane_mark_type": lane.right_mark,
            "right_neighbor_id": lane.right_neighbor,
            "successors": list(lane.successors),
        }
    first_id = min(network.lanes) - 10_000
    areas = {
        str(first_id + k): {"area_boundary": _json_points(frame.points(area[::4]), elevation), "id": first_id + k}
        for k, area in enumerate(network.drivable_areas)
    }
    crossings = {
        str(first_id + 100 + k): {
            "edge1": _json_points(frame.points(edge1), elevation),
            "edge2": _json_points(frame.points(edge2), elevation),
            "id": first_id + 100 + k,
        }
        for k, (edge1, edge2) in enumerate(network.crossings)
    }
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}


def scenario_table(
    scene: Scene, frame: WorldFrame, scenario_id: str, city: str, start_ns: int, *, test: bool = False
) -> pa.Table:
    """The scenario parquet table (official columns and types) of ``scene`` in the world ``frame``.

    With ``test``, only the ``NUM_HISTORICAL_STEPS`` observed steps are written (like the official
    test split; ``num_timestamps`` and ``end_timestamp`` still describe the whole scenario).
    """
    last = NUM_HISTORICAL_STEPS if test else NUM_STEPS
    columns: dict[str, list[np.ndarray]] = {name: [] for name in SCHEMA.names[:10]}
    for track in sorted(scene.tracks, key=lambda t: t.track_id):
        steps = np.flatnonzero(track.visible[:last])
        position, velocity = frame.points(track.position[steps]), frame.vectors(track.velocity[steps])
        columns["observed"].append(steps < NUM_HISTORICAL_STEPS)
        columns["track_id"].append(np.full(len(steps), track.track_id, dtype=object))
        columns["object_type"].append(np.full(len(steps), track.object_type, dtype=object))
        columns["object_category"].append(np.full(len(steps), track.category, dtype=np.int64))
        columns["timestep"].append(steps.astype(np.int64))
        columns["position_x"].append(position[:, 0])
        columns["position_y"].append(position[:, 1])
        columns["heading"].append(frame.headings(track.heading[steps]))
        columns["velocity_x"].append(velocity[:, 0])
        columns["velocity_y"].append(velocity[:, 1])
    table = pd.DataFrame({name: np.concatenate(parts) for name, parts in columns.items()})
    table["scenario_id"] = scenario_id
    table["start_timestamp"] = float(start_ns)
    table["end_timestamp"] = float(start_ns + int((NUM_STEPS - 1) * DT * 1e9))
    table["num_timestamps"] = np.int64(NUM_STEPS)
    table["focal_track_id"] = scene.tracks[scene.focal_index].track_id
    table["city"] = city
    return pa.Table.from_pandas(table, schema=SCHEMA, preserve_index=False)


def write_synthetic_av2_scenario(
    directory: str | Path,
    seed: int | np.random.SeedSequence,
    *,
    test: bool = False,
    scenario_id: str | None = None,
    traffic: float = 1.0,
) -> Path:
    """Generate one scene from ``seed`` and write its scenario folder under ``directory``.

    Returns:
        ``directory / scenario_id`` holding ``scenario_<id>.parquet`` and
        ``log_map_archive_<id>.json``. Files are written under temporary names and renamed, so an
        interrupted run never leaves a half-written file.
    """
    sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    layout_rng, scene_seed = np.random.default_rng(sequence.spawn(1)[0]), sequence.spawn(1)[0]
    generated_id = uuid.UUID(bytes=layout_rng.bytes(16), version=4)
    if traffic != 1.0:  # other agents, so another id (caches are keyed by scenario id)
        generated_id = uuid.uuid5(generated_id, f"traffic={traffic!r}")
    scenario_id = scenario_id or str(generated_id)
    frame = WorldFrame(float(layout_rng.uniform(-np.pi, np.pi)), layout_rng.uniform(-3000.0, 5000.0, size=2))
    city = str(layout_rng.choice(CITIES))
    start_ns = int(315_964_000_000_000_000 + layout_rng.integers(0, 10**15))
    elevation = round(float(layout_rng.uniform(0.0, 250.0)), 2)
    scene = generate_scene(scene_seed, traffic)
    folder = Path(directory) / scenario_id
    folder.mkdir(parents=True, exist_ok=True)
    parquet = folder / f"scenario_{scenario_id}.parquet"
    archive = folder / f"log_map_archive_{scenario_id}.json"
    pq.write_table(scenario_table(scene, frame, scenario_id, city, start_ns, test=test), parquet.with_suffix(".tmp"))
    archive.with_suffix(".tmp").write_text(json.dumps(map_archive(scene.network, frame, elevation)))
    parquet.with_suffix(".tmp").replace(parquet)
    archive.with_suffix(".tmp").replace(archive)
    return folder


def scenario_seed(seed: int, split: str, index: int) -> np.random.SeedSequence:
    """The seed of scenario ``index`` of ``split``: splits with different names never share a scene."""
    return np.random.SeedSequence([int(seed), zlib.crc32(split.encode()), int(index)])


def write_synthetic_av2_split(
    root: str | Path, split: str, num_scenarios: int, seed: int = 0, *, traffic: float = 1.0
) -> list[Path]:
    """Write ``num_scenarios`` scenario folders to ``<root>/<split>/``, like the real dataset layout.

    The ``test`` split holds only the observed steps. The same ``(seed, split, index, traffic)``
    always gives the same scenario, so a partially written split is completed by running again.
    ``traffic`` scales the numbers of agents (1: about 10-25 per scene; the demo uses fewer to train faster).

    Returns:
        The scenario folders, in generation order.
    """
    if num_scenarios < 0:
        raise ValueError(f"num_scenarios must be >= 0, got {num_scenarios}")
    split_dir = Path(root) / split
    split_dir.mkdir(parents=True, exist_ok=True)
    return [
        write_synthetic_av2_scenario(
            split_dir, scenario_seed(seed, split, index), test=split == "test", traffic=traffic
        )
        for index in range(num_scenarios)
    ]
