"""A pure-Python reader of lanelet2 ``.osm`` maps (the INTERACTION maps), with no lanelet2 dependency.

What it reproduces of lanelet2 (checked against the official ``lanelet2`` package on all 18
INTERACTION maps by ``tests/test_lanelet2_osm.py`` when that package is installed). Measured with
lanelet2 1.2.3: node coordinates agree to 1.2e-10 m; successors, predecessors, left and right
neighbours agree for all 1034 lanelets; centerlines as described in :func:`lanelet2_centerline`.
The csv positions of the INTERACTION samples are in the same frame: 98.8-100 % of the car positions
of each training case lie inside a lanelet.

Coordinates
    Nodes carry ``lat``/``lon`` only (the INTERACTION maps have no ``local_x``/``local_y`` tags).
    They are projected as ``lanelet2.projection.UtmProjector(Origin(0, 0))`` does: a UTM forward
    projection (WGS84, scale 0.9996, false easting 500 km) in the zone of the origin, minus the
    projection of the origin itself, and no false northing (so the southern hemisphere stays
    continuous). The transverse Mercator is Krueger's series to order n^6, the series
    GeographicLib (and so lanelet2) uses; agreement is far below a millimetre. With origin
    (0, 0) the zone is 31 and the result is metric x/y in the frame of the INTERACTION csv files.

Lanelets
    A ``type=lanelet`` relation needs exactly one ``left`` and one ``right`` way member. The bounds
    are then *aligned* like lanelet2's ``geometry::align``: the left way is inverted when the middle
    point of the right way is not strictly to its right, then the right way is inverted when the
    middle point of the (aligned) left way is not strictly to its left (middle point: vertex
    ``n // 2`` of a way with more than two points, else the mean of its end points; side: the sign of
    the signed distance to the closest segment). An inverted bound is stored reversed, with its
    ``*_inverted`` flag set. A ``centerline`` member is used as a custom centerline; otherwise the
    centerline is computed with the algorithm of lanelet2's ``LaneletData::centerline``
    (:func:`lanelet2_centerline`, which also says where it can differ).

Routing relations, as lanelet2's ``RoutingGraph(map, traffic_rules.create(Germany, Vehicle))``
    * A lanelet is *passable* in its own direction when (in this order) a ``participant...`` tag
      overrides it (the tag whose key is a prefix of ``participant:vehicle``), or else its
      ``subtype`` lets vehicles pass (``road``, ``highway``, ``play_street``, ``exit``, or no subtype).
      It is passable *against* its direction only when ``one_way`` (or ``one_way:vehicle``) is a
      false boolean; then the inverted lanelet (left bound := right bound reversed, right :=
      left reversed) is also part of the graph. Regulatory elements do not change passability.
    * ``successors(a)``: passable lanelets ``b`` (either orientation) with
      ``a.left.last == b.left.first`` and ``a.right.last == b.right.first`` (node identity).
      ``predecessors`` is the same relation reversed.
    * ``left(a)``: passable lanelets ``b`` (either orientation) whose right bound is ``a``'s left
      bound (same way, same orientation) and across which a lane change to the left is allowed,
      unless ``a`` already has a successor edge to ``b``. ``right`` mirrors it. A lane change over
      a bound is given by the bound's ``lane_change`` / ``lane_change:left`` / ``lane_change:right``
      tags when present, else by its type: ``line_thin``/``line_thick`` with subtype ``dashed``:
      both ways; ``dashed_solid``: to the right; ``solid_dashed``: to the left (relative to the
      way's direction; swapped for a bound used inverted); anything else (solid, virtual,
      curbstone, ...): none. Neighbours across a bound without a lane change are kept apart as
      ``adjacent_left`` / ``adjacent_right`` (lanelet2's ``AdjacentLeft/Right``).
    * Relations are reported for each lanelet in its own direction, as HPNet queries them
      (``following``/``previous``/``left``/``right`` of the lanelet as stored in the map); targets
      that are inverted lanelets map onto their own row. Non-passable lanelets (walkways,
      crosswalks, ...) stay in the map with no relations. Where a lanelet has several lane-change
      neighbours on one side (lanelet2's ``left()`` returns one of them), all are kept.

Bad input raises :class:`~datamodules.errors.ScenarioReadError` naming the file: a missing file,
malformed xml, a node without a numeric ``lat``/``lon``, a way or lanelet that refers to a missing
element, a lanelet without exactly one left and one right bound, a bound with no point.

Maps are cached per process (:func:`load_lanelet2_map`), keyed by the resolved path, size and
modification time; the cached arrays are read-only.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from datamodules.errors import ScenarioReadError

# --- projection ----------------------------------------------------------------------------------

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
UTM_K0 = 0.9996
UTM_FALSE_EASTING = 500000.0


def _krueger_coefficients() -> tuple[float, np.ndarray]:
    """Rectifying radius ``A`` and the forward series coefficients alpha_1..alpha_6 (Krueger)."""
    n = WGS84_F / (2.0 - WGS84_F)
    rectifying_radius = WGS84_A / (1.0 + n) * (1.0 + n**2 / 4.0 + n**4 / 64.0 + n**6 / 256.0)
    alpha = np.array(
        [
            n / 2 - 2 * n**2 / 3 + 5 * n**3 / 16 + 41 * n**4 / 180 - 127 * n**5 / 288 + 7891 * n**6 / 37800,
            13 * n**2 / 48 - 3 * n**3 / 5 + 557 * n**4 / 1440 + 281 * n**5 / 630 - 1983433 * n**6 / 1935360,
            61 * n**3 / 240 - 103 * n**4 / 140 + 15061 * n**5 / 26880 + 167603 * n**6 / 181440,
            49561 * n**4 / 161280 - 179 * n**5 / 168 + 6601661 * n**6 / 7257600,
            34729 * n**5 / 80640 - 3418889 * n**6 / 1995840,
            212378941 * n**6 / 319334400,
        ]
    )
    return rectifying_radius, alpha


_RECTIFYING_RADIUS, _ALPHA = _krueger_coefficients()


def utm_zone(lat: float, lon: float) -> int:
    """The standard UTM zone of a point (with the Norway and Svalbard exceptions), as GeographicLib."""
    if not -80.0 <= lat < 84.0:
        raise ValueError(f"latitude {lat} is in the polar (UPS) area, which is not supported")
    ilon = math.floor(lon)
    ilon = (ilon + 180) % 360 - 180
    zone = (ilon + 186) // 6
    band = max(-10, min(9, (math.floor(lat) + 80) // 8 - 10))
    if band == 7 and zone == 31 and ilon >= 3:
        zone = 32
    elif band == 9 and 0 <= ilon < 42:
        zone = 2 * ((ilon + 183) // 12) + 1
    return zone


def transverse_mercator(lat: np.ndarray, lon: np.ndarray, lon0: float) -> tuple[np.ndarray, np.ndarray]:
    """Transverse Mercator (scale ``UTM_K0``) of degrees ``lat``/``lon`` about meridian ``lon0``.

    ``tau' = tau sqrt(1 + sigma^2) - sigma sqrt(1 + tau^2)`` with ``tau = tan(phi)`` and
    ``sigma = sinh(e atanh(e tau / sqrt(1 + tau^2)))`` (conformal latitude);
    ``xi' = atan2(tau', cos(lambda))``, ``eta' = asinh(sin(lambda) / sqrt(tau'^2 + cos^2(lambda)))``;
    ``xi = xi' + sum_j alpha_j sin(2 j xi') cosh(2 j eta')``, ``eta = eta' + sum_j alpha_j cos(2 j xi')
    sinh(2 j eta')``; ``x = k0 A eta``, ``y = k0 A xi``. Returns ``(x, y)`` in metres.
    """
    phi = np.radians(np.asarray(lat, dtype=np.float64))  # [Q]
    lam = np.radians(np.asarray(lon, dtype=np.float64) - lon0)  # [Q]
    eccentricity = math.sqrt(WGS84_F * (2.0 - WGS84_F))
    tau = np.tan(phi)
    sigma = np.sinh(eccentricity * np.arctanh(eccentricity * tau / np.sqrt(1.0 + tau**2)))
    tau_conformal = tau * np.sqrt(1.0 + sigma**2) - sigma * np.sqrt(1.0 + tau**2)
    xi_prime = np.arctan2(tau_conformal, np.cos(lam))
    eta_prime = np.arcsinh(np.sin(lam) / np.sqrt(tau_conformal**2 + np.cos(lam) ** 2))
    orders = 2.0 * np.arange(1, 7)  # [6]
    xi = xi_prime + np.sum(
        _ALPHA * np.sin(orders * xi_prime[..., None]) * np.cosh(orders * eta_prime[..., None]), axis=-1
    )
    eta = eta_prime + np.sum(
        _ALPHA * np.cos(orders * xi_prime[..., None]) * np.sinh(orders * eta_prime[..., None]), axis=-1
    )
    return UTM_K0 * _RECTIFYING_RADIUS * eta, UTM_K0 * _RECTIFYING_RADIUS * xi


def project_utm_origin(lat: np.ndarray, lon: np.ndarray, origin: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Local metric ``[Q, 2]`` coordinates, as lanelet2's ``UtmProjector(Origin(*origin))`` forward."""
    zone = utm_zone(*origin)
    central_meridian = 6.0 * zone - 183.0
    x, y = transverse_mercator(np.asarray(lat), np.asarray(lon), central_meridian)
    x0, y0 = transverse_mercator(np.array([origin[0]]), np.array([origin[1]]), central_meridian)
    return np.stack([x - x0[0], y - y0[0]], axis=-1)


# --- geometry helpers ----------------------------------------------------------------------------


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of ``(a - o) x (b - o)``, broadcast over leading dimensions."""
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def segments_intersect(p: np.ndarray, q: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Whether the closed segment ``p-q`` meets each closed segment ``starts[k]-ends[k]`` ([K] bool).

    Touching end points and collinear overlaps count as intersections (as ``boost::geometry``).
    """
    d1 = _cross(starts, ends, p)  # [K]
    d2 = _cross(starts, ends, q)
    d3 = _cross(p, q, starts)
    d4 = _cross(p, q, ends)
    crossing = (d1 * d2 <= 0) & (d3 * d4 <= 0)
    collinear = (d1 == 0) & (d2 == 0) & (d3 == 0) & (d4 == 0)
    lo = np.minimum(starts, ends)  # [K, 2]
    hi = np.maximum(starts, ends)
    overlap = np.all((np.maximum(p, q) >= lo) & (np.minimum(p, q) <= hi), axis=-1)
    return np.where(collinear, overlap, crossing)


def _same_point(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.all(a == b, axis=-1)


def signed_distance(polyline: np.ndarray, point: np.ndarray) -> float:
    """Distance from ``point`` to ``polyline`` [K, 2], positive when the point is left of it.

    The side is taken from the closest segment (the first one on ties).
    """
    if len(polyline) == 1:
        return float(np.linalg.norm(point - polyline[0]))
    a, b = polyline[:-1], polyline[1:]  # [K-1, 2]
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=-1), np.finfo(np.float64).tiny)
    t = np.clip(np.sum((point - a) * ab, axis=-1) / denom, 0.0, 1.0)
    distance = np.linalg.norm(a + t[:, None] * ab - point, axis=-1)
    k = int(np.argmin(distance))
    side = 1.0 if _cross(a[k], b[k], point) > 0 else -1.0
    return side * float(distance[k])


def _middle_point(points: np.ndarray) -> np.ndarray:
    return points[len(points) // 2] if len(points) > 2 else 0.5 * (points[0] + points[-1])


def align_bounds(left: np.ndarray, right: np.ndarray) -> tuple[bool, bool]:
    """Which of ``left``/``right`` [K, 2] lanelet2's ``geometry::align`` inverts: ``(left, right)``."""
    if (len(left) <= 1 and len(right) <= 1) or len(left) == 0 or len(right) == 0:
        return False, False
    invert_left = not signed_distance(left, _middle_point(right)) < 0 and len(left) > 1
    aligned_left = left[::-1] if invert_left else left
    invert_right = not signed_distance(right, _middle_point(aligned_left)) > 0 and len(right) > 1
    return invert_left, invert_right


_SIDE_TOLERANCE = 1e-9


def lanelet2_centerline(
    left: np.ndarray, right: np.ndarray, left_ids: np.ndarray | None = None, right_ids: np.ndarray | None = None
) -> np.ndarray:
    """The centerline [C, 2] of a lanelet with aligned bounds ``left`` [L, 2] and ``right`` [R, 2].

    The algorithm of lanelet2's ``LaneletData::centerline``: start at the middle of the first points;
    at each step, on each bound, look for the next point (after the current one) that is closest to
    the other bound's current point and *valid*: the centerline segment from the last center point to
    the new center point crosses neither bound (bound segments starting at the last center point
    excepted) nor the entry/exit line backwards, and the rung between the two bound points crosses
    neither bound (segments incident to its own end points excepted). Advance the bound with the
    shorter rung (left on ties), append the rung's midpoint, and stop when neither bound advances;
    the midpoint of the two last points closes the line if it was not reached. Candidates of equal
    distance are tried in point order. ``*_ids`` are node ids (to detect a closed start); by default
    points are compared by coordinates.

    One deliberate difference: when a candidate's midpoint lies exactly on the entry/exit line
    (always so for the last rung), lanelet2's side test sees only float rounding noise, so its
    choice there depends on the last bits of its own projection. Here such a point counts as *not*
    beyond the line (the exact-arithmetic answer, to a relative tolerance of 1e-9). Given lanelet2's
    own coordinates this function reproduces all 1034 centerlines of the 18 INTERACTION maps; from
    this module's projection (which differs by ~1e-10 m) 1008 are identical and the other 26 differ
    by at most 0.31 m (Hausdorff), by one point more or fewer near an end.
    """
    if len(left) == 0 or len(right) == 0:
        return np.zeros((0, 2))
    left_ids = left_ids if left_ids is not None else np.arange(len(left))
    right_ids = right_ids if right_ids is not None else np.arange(len(right)) + len(left)
    bounds = (left, right)
    entry = (right[0], left[0])
    exit_ = (left[-1], right[-1])

    def crosses_line(segment_start: np.ndarray, segment_end: np.ndarray, line: tuple[np.ndarray, np.ndarray]) -> bool:
        if not segments_intersect(segment_start, segment_end, line[0][None], line[1][None])[0]:
            return False
        # exact-arithmetic side test: a point on the line (up to rounding) is not beyond it
        scale = np.linalg.norm(line[1] - line[0]) * np.linalg.norm(segment_end - line[0])
        return bool(_cross(line[0], line[1], segment_end) > _SIDE_TOLERANCE * scale)

    def centerline_segment_is_free(start: np.ndarray, end: np.ndarray) -> bool:
        for bound in bounds:
            if len(bound) > 1:
                hit = segments_intersect(start, end, bound[:-1], bound[1:])
                if np.any(hit & ~_same_point(bound[:-1], start)):
                    return False
        return not (crosses_line(start, end, entry) or crosses_line(start, end, exit_))

    def rung_crosses(bound: np.ndarray, start: np.ndarray, end: np.ndarray) -> bool:
        """Whether segment ``start-end`` meets a segment of ``bound`` not incident to ``end``."""
        if len(bound) < 2:
            return False
        hit = segments_intersect(start, end, bound[:-1], bound[1:])
        return bool(np.any(hit & ~_same_point(bound[:-1], end) & ~_same_point(bound[1:], end)))

    def closest_valid(is_left: bool, first: int, other_point: np.ndarray, last: np.ndarray) -> tuple[int, float]:
        own, other = (left, right) if is_left else (right, left)
        if first >= len(own):
            return -1, math.inf
        distance = np.linalg.norm(own[first:] - other_point, axis=-1) / 2.0  # [L - first]
        for k in np.argsort(distance, kind="stable"):
            candidate = own[first + k]
            middle = 0.5 * (other_point + candidate)
            if (
                centerline_segment_is_free(last, middle)
                and not rung_crosses(own, other_point, candidate)
                and not rung_crosses(other, candidate, other_point)
            ):
                return first + int(k), float(distance[k])
        return -1, math.inf

    centerline = [0.5 * (left[0] + right[0])]
    li, ri = 0, 0
    if left_ids[0] == right_ids[0]:
        li = min(1, len(left) - 1)
    while True:
        lc, ld = closest_valid(True, li + 1, right[ri], centerline[-1])
        rc, rd = closest_valid(False, ri + 1, left[li], centerline[-1])
        if lc >= 0 and ld <= rd:
            li = lc
        elif rc >= 0:
            ri = rc
        else:
            break
        centerline.append(0.5 * (left[li] + right[ri]))
    if not (li == len(left) - 1 and ri == len(right) - 1):
        centerline.append(0.5 * (left[-1] + right[-1]))
    return np.stack(centerline)


# --- traffic rules (Germany, Vehicle) ------------------------------------------------------------

_VEHICLE_SUBTYPES = frozenset({"", "road", "highway", "play_street", "exit"})
_TRUE = frozenset({"yes", "true", "1"})
_FALSE = frozenset({"no", "false", "0"})
LANE_CHANGE_NONE, LANE_CHANGE_LEFT, LANE_CHANGE_RIGHT, LANE_CHANGE_BOTH = 0, 1, 2, 3


def _as_bool(value: str | None) -> bool | None:
    if value is None:
        return None
    lowered = value.strip().lower()
    return True if lowered in _TRUE else False if lowered in _FALSE else None


def _override(tags: dict[str, str], prefix: str, full_key: str) -> bool | None:
    """The value of the tag whose key starts with ``prefix`` and is a prefix of ``full_key``."""
    for key, value in tags.items():
        if len(key) >= len(prefix) and full_key.startswith(key):
            return _as_bool(value)
    return None


def passable(tags: dict[str, str], inverted: bool) -> bool:
    """Whether a vehicle may drive a lanelet with ``tags`` (against its direction if ``inverted``)."""
    if inverted:
        one_way = _as_bool(tags.get("one_way"))
        if one_way is None and any(key.startswith("one_way") for key in tags):
            one_way = _override(tags, "one_way", "one_way:vehicle")
            one_way = True if one_way is None else one_way
        if one_way is None or one_way:
            return False
    if any(key.startswith("participant") for key in tags):
        return bool(_override(tags, "participant", "participant:vehicle"))
    return tags.get("subtype", "") in _VEHICLE_SUBTYPES


def lane_change_type(tags: dict[str, str], inverted: bool) -> int:
    """Lane changes a vehicle may make over a bound way with ``tags`` (``LANE_CHANGE_*``)."""
    if "lane_change" in tags:
        change = LANE_CHANGE_BOTH if _as_bool(tags["lane_change"]) else LANE_CHANGE_NONE
    elif "lane_change:left" in tags:
        if _as_bool(tags["lane_change:left"]):
            change = LANE_CHANGE_BOTH if _as_bool(tags.get("lane_change:right")) else LANE_CHANGE_LEFT
        else:
            change = LANE_CHANGE_NONE
    elif "lane_change:right" in tags:
        change = LANE_CHANGE_RIGHT if _as_bool(tags["lane_change:right"]) else LANE_CHANGE_NONE
    else:
        line = tags.get("type", "") in ("line_thin", "line_thick")
        change = (
            {"dashed": LANE_CHANGE_BOTH, "dashed_solid": LANE_CHANGE_RIGHT, "solid_dashed": LANE_CHANGE_LEFT}.get(
                tags.get("subtype", ""), LANE_CHANGE_NONE
            )
            if line
            else LANE_CHANGE_NONE
        )
    if inverted and change in (LANE_CHANGE_LEFT, LANE_CHANGE_RIGHT):
        change = LANE_CHANGE_LEFT + LANE_CHANGE_RIGHT - change
    return change


# --- the map -------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LaneletMap:
    """A lanelet2 map: nodes, ways and lanelets with their bounds, centerlines and routing relations.

    ``M`` lanelets (in file order), ``Q`` nodes. Bounds are aligned (see the module docstring) and
    stored flat: lanelet ``i``'s left bound is ``left_points[left_offsets[i]:left_offsets[i + 1]]``.
    Relations are ``[2, E]`` int64 row pairs (row 0 source, row 1 target), meaning: ``left``: the
    source is a lane-changeable left neighbour of the target; ``right`` likewise; ``predecessor``:
    the source precedes the target; ``successor``: the source follows the target;
    ``adjacent_left``/``adjacent_right``: neighbours across a bound with no lane change.
    Maps compare and hash by identity (one cached object per file and process).
    """

    path: str
    node_ids: np.ndarray  # [Q] int64
    node_xy: np.ndarray  # [Q, 2] float64 metres
    way_tags: dict[int, dict[str, str]]
    lanelet_ids: np.ndarray  # [M] int64
    lanelet_tags: tuple[dict[str, str], ...]  # [M]
    left_way: np.ndarray  # [M] int64 way id of the left bound
    right_way: np.ndarray  # [M] int64
    left_inverted: np.ndarray  # [M] bool: the left way is used reversed
    right_inverted: np.ndarray  # [M] bool
    left_offsets: np.ndarray  # [M + 1] int64
    left_points: np.ndarray  # [sum, 2] float64
    left_node_ids: np.ndarray  # [sum] int64
    right_offsets: np.ndarray  # [M + 1]
    right_points: np.ndarray  # [sum, 2]
    right_node_ids: np.ndarray  # [sum]
    centerline_offsets: np.ndarray  # [M + 1]
    centerline_points: np.ndarray  # [sum, 2], in driving direction
    has_custom_centerline: np.ndarray  # [M] bool
    regulatory_subtypes: tuple[tuple[str, ...], ...]  # [M] subtypes of the regulatory elements a lanelet refers to
    yield_lanelet: np.ndarray  # [M] bool: the lanelet has the yield role in a right_of_way element
    passable: np.ndarray  # [M] bool: a vehicle may drive it in its own direction
    left: np.ndarray  # [2, E]
    right: np.ndarray
    predecessor: np.ndarray
    successor: np.ndarray
    adjacent_left: np.ndarray
    adjacent_right: np.ndarray

    @property
    def num_lanelets(self) -> int:
        return len(self.lanelet_ids)

    @property
    def location(self) -> str:
        return Path(self.path).stem

    def subtype(self, row: int) -> str:
        return self.lanelet_tags[row].get("subtype", "")

    def _piece(self, name: str, row: int) -> np.ndarray:
        offsets = getattr(self, f"{name}_offsets")
        return getattr(self, f"{name}_points")[offsets[row] : offsets[row + 1]]

    def left_bound(self, row: int) -> np.ndarray:
        return self._piece("left", row)

    def right_bound(self, row: int) -> np.ndarray:
        return self._piece("right", row)

    def centerline(self, row: int) -> np.ndarray:
        return self._piece("centerline", row)

    def relation_lists(self, name: str) -> dict[int, list[int]]:
        """Relation ``name`` as ``{lanelet id: sorted ids of the related lanelets}`` (the sources per target)."""
        edges = getattr(self, name)
        result: dict[int, list[int]] = {int(i): [] for i in self.lanelet_ids}
        for source, target in edges.T:
            result[int(self.lanelet_ids[target])].append(int(self.lanelet_ids[source]))
        return {key: sorted(value) for key, value in result.items()}


def _parse_xml(path: Path) -> ElementTree.Element:
    if not path.is_file():
        raise ScenarioReadError(path, "lanelet2 map file not found")
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as error:
        raise ScenarioReadError(path, f"malformed lanelet2 osm xml ({error})") from error
    if root.tag != "osm":
        raise ScenarioReadError(path, f"not an osm file: the root element is <{root.tag}>, expected <osm>")
    return root


def _tags(element: ElementTree.Element) -> dict[str, str]:
    return {tag.get("k", ""): tag.get("v", "") for tag in element.findall("tag")}


def _element_id(path: Path, element: ElementTree.Element) -> int:
    try:
        return int(element.get("id", ""))
    except ValueError as error:
        raise ScenarioReadError(
            path, f"<{element.tag}> with a missing or non-integer id {element.get('id')!r}"
        ) from error


def _flat(pieces: list[np.ndarray], width: int | None) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.zeros(len(pieces) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(piece) for piece in pieces])
    shape = (0, width) if width else (0,)
    points = np.concatenate(pieces) if pieces else np.zeros(shape)
    return offsets, points


def _edges(pairs: set[tuple[int, int]]) -> np.ndarray:
    if not pairs:
        return np.zeros((2, 0), dtype=np.int64)
    return np.asarray(sorted(pairs), dtype=np.int64).T.copy()


def _read_lanelet2_map(path: Path) -> LaneletMap:
    root = _parse_xml(path)
    node_index: dict[int, int] = {}
    node_ids: list[int] = []
    lat_lon: list[tuple[float, float]] = []
    for node in root.iter("node"):
        node_id = _element_id(path, node)
        try:
            lat, lon = float(node.get("lat", "")), float(node.get("lon", ""))
        except ValueError as error:
            raise ScenarioReadError(path, f"node {node_id} has no numeric lat/lon") from error
        if not (math.isfinite(lat) and math.isfinite(lon)):
            raise ScenarioReadError(path, f"node {node_id} has a non-finite lat/lon")
        node_index[node_id] = len(node_ids)
        node_ids.append(node_id)
        lat_lon.append((lat, lon))
    if lat_lon:
        coordinates = np.asarray(lat_lon, dtype=np.float64)  # [Q, 2]
        node_xy = project_utm_origin(coordinates[:, 0], coordinates[:, 1])  # [Q, 2]
    else:
        node_xy = np.zeros((0, 2))

    way_nodes: dict[int, np.ndarray] = {}
    way_tags: dict[int, dict[str, str]] = {}
    for way in root.iter("way"):
        way_id = _element_id(path, way)
        refs = []
        for nd in way.findall("nd"):
            ref = int(nd.get("ref", "-1"))
            if ref not in node_index:
                raise ScenarioReadError(path, f"way {way_id} refers to missing node {ref}")
            refs.append(node_index[ref])
        way_nodes[way_id] = np.asarray(refs, dtype=np.int64)
        way_tags[way_id] = _tags(way)

    relations = list(root.iter("relation"))
    regulatory: dict[int, tuple[str, dict[int, str]]] = {}
    for relation in relations:
        tags = _tags(relation)
        if tags.get("type") == "regulatory_element":
            members = {
                int(m.get("ref", "-1")): m.get("role", "")
                for m in relation.findall("member")
                if m.get("type") == "relation"
            }
            regulatory[_element_id(path, relation)] = (tags.get("subtype", ""), members)

    ids: list[int] = []
    tags_list: list[dict[str, str]] = []
    bound_way = {"left": [], "right": []}
    bound_inverted = {"left": [], "right": []}
    bound_nodes: dict[str, list[np.ndarray]] = {"left": [], "right": []}
    centerlines: list[np.ndarray] = []
    custom: list[bool] = []
    regulatory_subtypes: list[tuple[str, ...]] = []
    for relation in relations:
        tags = _tags(relation)
        if tags.get("type") != "lanelet":
            continue
        lanelet_id = _element_id(path, relation)
        members: dict[str, list[int]] = {}
        regulatory_refs: list[int] = []
        for member in relation.findall("member"):
            role, ref = member.get("role", ""), int(member.get("ref", "-1"))
            if member.get("type") == "way":
                members.setdefault(role, []).append(ref)
            elif role == "regulatory_element":
                regulatory_refs.append(ref)
        chosen: dict[str, np.ndarray] = {}
        for role in ("left", "right"):
            refs = members.get(role, [])
            if len(refs) != 1:
                raise ScenarioReadError(
                    path, f"lanelet {lanelet_id} has {len(refs)} {role} bound ways, expected exactly 1"
                )
            if refs[0] not in way_nodes:
                raise ScenarioReadError(path, f"lanelet {lanelet_id} refers to missing {role} way {refs[0]}")
            if len(way_nodes[refs[0]]) == 0:
                raise ScenarioReadError(path, f"lanelet {lanelet_id}: its {role} way {refs[0]} has no point")
            chosen[role] = way_nodes[refs[0]]
            bound_way[role].append(refs[0])
        invert = align_bounds(node_xy[chosen["left"]], node_xy[chosen["right"]])
        for role, inverted in zip(("left", "right"), invert):
            bound_inverted[role].append(inverted)
            bound_nodes[role].append(chosen[role][::-1] if inverted else chosen[role])
        left_nodes, right_nodes = bound_nodes["left"][-1], bound_nodes["right"][-1]
        if "centerline" in members:
            ref = members["centerline"][0]
            if ref not in way_nodes:
                raise ScenarioReadError(path, f"lanelet {lanelet_id} refers to missing centerline way {ref}")
            centerlines.append(node_xy[way_nodes[ref]])
            custom.append(True)
        else:
            centerlines.append(
                lanelet2_centerline(
                    node_xy[left_nodes],
                    node_xy[right_nodes],
                    np.asarray(node_ids)[left_nodes],
                    np.asarray(node_ids)[right_nodes],
                )
            )
            custom.append(False)
        missing = [ref for ref in regulatory_refs if ref not in regulatory]
        if missing:
            raise ScenarioReadError(path, f"lanelet {lanelet_id} refers to missing regulatory element {missing[0]}")
        regulatory_subtypes.append(tuple(regulatory[ref][0] for ref in regulatory_refs))
        ids.append(lanelet_id)
        tags_list.append(tags)

    id_array = np.asarray(ids, dtype=np.int64)
    row_of = {lanelet_id: row for row, lanelet_id in enumerate(ids)}
    yield_rows = np.zeros(len(ids), dtype=bool)
    for _, members in regulatory.values():
        for ref, role in members.items():
            if role == "yield" and ref in row_of:
                yield_rows[row_of[ref]] = True
    node_id_array = np.asarray(node_ids, dtype=np.int64)
    relations_out = _routing_relations(
        tags_list,
        bound_way,
        bound_inverted,
        [n for n in bound_nodes["left"]],
        [n for n in bound_nodes["right"]],
        way_tags,
    )
    left_offsets, left_idx = _flat(bound_nodes["left"], None)
    right_offsets, right_idx = _flat(bound_nodes["right"], None)
    centerline_offsets, centerline_points = _flat(centerlines, 2)
    left_idx = left_idx.astype(np.int64)
    right_idx = right_idx.astype(np.int64)
    lanelet_map = LaneletMap(
        path=str(path),
        node_ids=node_id_array,
        node_xy=node_xy,
        way_tags=way_tags,
        lanelet_ids=id_array,
        lanelet_tags=tuple(tags_list),
        left_way=np.asarray(bound_way["left"], dtype=np.int64),
        right_way=np.asarray(bound_way["right"], dtype=np.int64),
        left_inverted=np.asarray(bound_inverted["left"], dtype=bool),
        right_inverted=np.asarray(bound_inverted["right"], dtype=bool),
        left_offsets=left_offsets,
        left_points=node_xy[left_idx].reshape(-1, 2),
        left_node_ids=node_id_array[left_idx] if len(left_idx) else np.zeros(0, dtype=np.int64),
        right_offsets=right_offsets,
        right_points=node_xy[right_idx].reshape(-1, 2),
        right_node_ids=node_id_array[right_idx] if len(right_idx) else np.zeros(0, dtype=np.int64),
        centerline_offsets=centerline_offsets,
        centerline_points=centerline_points.reshape(-1, 2),
        has_custom_centerline=np.asarray(custom, dtype=bool),
        regulatory_subtypes=tuple(regulatory_subtypes),
        yield_lanelet=yield_rows,
        passable=np.asarray([passable(tags, False) for tags in tags_list], dtype=bool),
        **relations_out,
    )
    for value in vars(lanelet_map).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return lanelet_map


def _routing_relations(
    tags_list: list[dict[str, str]],
    bound_way: dict[str, list[int]],
    bound_inverted: dict[str, list[bool]],
    left_nodes: list[np.ndarray],
    right_nodes: list[np.ndarray],
    way_tags: dict[int, dict[str, str]],
) -> dict[str, np.ndarray]:
    """The routing relations of the module docstring, as ``[2, E]`` row pairs."""
    # An oriented lanelet: (row, inverted). Its bounds: (way id, used reversed), node index lists.
    oriented: list[tuple[int, bool]] = []
    for row, tags in enumerate(tags_list):
        for inverted in (False, True):
            if passable(tags, inverted):
                oriented.append((row, inverted))

    def bounds(row: int, inverted: bool) -> tuple[tuple[int, bool], tuple[int, bool], np.ndarray, np.ndarray]:
        left = (bound_way["left"][row], bound_inverted["left"][row])
        right = (bound_way["right"][row], bound_inverted["right"][row])
        if not inverted:
            return left, right, left_nodes[row], right_nodes[row]
        return (right[0], not right[1]), (left[0], not left[1]), right_nodes[row][::-1], left_nodes[row][::-1]

    info = {lanelet: bounds(*lanelet) for lanelet in oriented}
    starts: dict[tuple[int, int], list[tuple[int, bool]]] = {}
    by_right_bound: dict[tuple[int, bool], list[tuple[int, bool]]] = {}
    by_left_bound: dict[tuple[int, bool], list[tuple[int, bool]]] = {}
    for lanelet, (left, right, lnodes, rnodes) in info.items():
        starts.setdefault((int(lnodes[0]), int(rnodes[0])), []).append(lanelet)
        by_right_bound.setdefault(right, []).append(lanelet)
        by_left_bound.setdefault(left, []).append(lanelet)

    successor: set[tuple[int, int]] = set()
    predecessor: set[tuple[int, int]] = set()
    left_edges: set[tuple[int, int]] = set()
    right_edges: set[tuple[int, int]] = set()
    adjacent_left: set[tuple[int, int]] = set()
    adjacent_right: set[tuple[int, int]] = set()
    following_of: dict[tuple[int, bool], set[tuple[int, bool]]] = {}
    for lanelet, (_, _, lnodes, rnodes) in info.items():
        following_of[lanelet] = set(starts.get((int(lnodes[-1]), int(rnodes[-1])), []))
    for lanelet, (left, right, _, _) in info.items():
        row, inverted = lanelet
        for nxt in following_of[lanelet]:
            if not inverted:
                successor.add((nxt[0], row))
            if not nxt[1]:
                predecessor.add((row, nxt[0]))
        if inverted:
            continue
        for bound, candidates, changeable, adjacent, direction in (
            (left, by_right_bound.get(left, []), left_edges, adjacent_left, LANE_CHANGE_LEFT),
            (right, by_left_bound.get(right, []), right_edges, adjacent_right, LANE_CHANGE_RIGHT),
        ):
            for other in candidates:
                if other == lanelet or other in following_of[lanelet]:
                    continue
                change = lane_change_type(way_tags.get(bound[0], {}), bound[1])
                target = changeable if change in (direction, LANE_CHANGE_BOTH) else adjacent
                target.add((other[0], row))
    return {
        "left": _edges(left_edges),
        "right": _edges(right_edges),
        "predecessor": _edges(predecessor),
        "successor": _edges(successor),
        "adjacent_left": _edges(adjacent_left),
        "adjacent_right": _edges(adjacent_right),
    }


@functools.lru_cache(maxsize=64)
def _cached_map(resolved: str, size: int, mtime_ns: int) -> LaneletMap:
    return _read_lanelet2_map(Path(resolved))


def load_lanelet2_map(path: str | os.PathLike[str]) -> LaneletMap:
    """Read (or take from this process's cache) the lanelet2 map at ``path``."""
    resolved = Path(path).expanduser().resolve()
    try:
        stat = resolved.stat()
    except OSError as error:
        raise ScenarioReadError(path, f"lanelet2 map file not found ({error.strerror})") from error
    if not resolved.is_file():
        raise ScenarioReadError(path, "lanelet2 map path is not a file")
    return _cached_map(str(resolved), stat.st_size, stat.st_mtime_ns)
