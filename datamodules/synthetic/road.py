"""The synthetic road network: a signalised 4-way intersection of curved two-way arms, and lane routes.

:func:`make_road_network` builds the lanes (dense polylines, neighbours, predecessors, successors),
crosswalks and drivable areas in a local frame (see :mod:`datamodules.synthetic`);
:func:`make_route` a vehicle's path through them, with an optional lane change.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LANE_WIDTH = 3.5  # metres
MAX_SEGMENT_LENGTH = 30.0  # metres per lane segment along an arm
STEP = 0.5  # metres between the samples of dense lane and route polylines
_INTERSECTION_RADIUS = 13.0  # metres from the centre to where each arm's lanes start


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


def arc_length(points: np.ndarray) -> np.ndarray:
    """``[P]`` cumulative distance along a polyline ``[P, 2]``."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def tangent(points: np.ndarray) -> np.ndarray:
    """``[P]`` direction of a polyline at each point (central differences)."""
    delta = np.gradient(points, axis=0)  # [P, 2]
    return np.arctan2(delta[:, 1], delta[:, 0])


def left_normal(heading: np.ndarray) -> np.ndarray:
    return np.stack([-np.sin(heading), np.cos(heading)], axis=-1)  # [P, 2]


def _piece(start: np.ndarray, heading: float, length: float, curvature: float) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[P, 2]`` and headings ``[P]`` of a straight piece or an arc, every ~``STEP`` m."""
    u = np.linspace(0.0, length, max(2, int(np.ceil(length / STEP)) + 1))  # [P]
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
    t = np.linspace(0.0, 1.0, max(8, int(np.ceil(chord * 1.3 / STEP))))[:, None]  # [P, 1]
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
        normal = left_normal(headings)  # [P, 2]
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
    normal = left_normal(tangent(reference))  # [P, 2]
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


def simplify(points: np.ndarray, tolerance: float = 0.02) -> np.ndarray:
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


@dataclass
class Route:
    """A path through the network, resampled every ``STEP`` metres."""

    points: np.ndarray  # [P, 2]
    heading: np.ndarray  # [P] unwrapped
    curvature: np.ndarray  # [P]
    stop_s: float  # arc length of the stop line on the route (inf: none)
    stop_arm: int  # the arm whose signal controls that stop line (-1: none)

    @property
    def length(self) -> float:
        return (len(self.points) - 1) * STEP


def resample(points: np.ndarray) -> np.ndarray:
    s = arc_length(points)
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    points, s = points[keep], s[keep]
    grid = np.arange(0.0, s[-1] + 1e-9, STEP)
    return np.stack([np.interp(grid, s, points[:, 0]), np.interp(grid, s, points[:, 1])], axis=-1)


def _route(points: np.ndarray, stop_point: np.ndarray | None, stop_arm: int) -> Route:
    points = resample(points)
    heading = np.unwrap(tangent(points))  # [P]
    kernel = np.ones(7) / 7
    curvature = np.convolve(np.gradient(heading) / STEP, kernel, mode="same")  # [P]
    stop_s = np.inf
    if stop_point is not None:
        stop_s = float(np.argmin(np.linalg.norm(points - stop_point, axis=1))) * STEP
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
            a_points = resample(_concat(network, chain[: k + len(run)]))
            begin = float(
                arc_length(_concat(network, chain[: k + 1]))[-1] - arc_length(network.lanes[chain[k]].centerline)[-1]
            )
            begin += rng.uniform(0.0, 10.0)
            duration = rng.uniform(25.0, 40.0)
            if begin + duration > (len(a_points) - 1) * STEP - 5.0:
                continue
            other = [neighbour] + _chain(network, neighbour, rng)[1:]
            b_points = _concat(network, other)
            first, last = int(begin / STEP), int((begin + duration) / STEP)
            u = (np.arange(first, last + 1) - first) / (last - first)
            blend = u**3 * (10 - 15 * u + 6 * u**2)  # smoothstep of order 5: zero lateral speed at both ends
            normal = left_normal(tangent(a_points))
            moved = a_points[first : last + 1] + (side * LANE_WIDTH * blend)[:, None] * normal[first : last + 1]
            join = int(np.argmin(np.linalg.norm(b_points - moved[-1], axis=1)))
            points = np.concatenate([a_points[:first], moved, b_points[join + 1 :]])
            return _route(points, *_stop(network, other))
    return _route(_concat(network, chain), *_stop(network, chain))
