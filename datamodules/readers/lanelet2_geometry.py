"""Projection and geometry of lanelet2 maps, as lanelet2 computes them: UTM coordinates, bound alignment, centerlines.

:func:`project_utm_origin` turns node ``lat``/``lon`` into the metric frame of the INTERACTION csv
files; :func:`align_bounds` orients a lanelet's bounds like lanelet2's ``geometry::align``;
:func:`lanelet2_centerline` is lanelet2's ``LaneletData::centerline``. The reader
(:mod:`datamodules.readers.lanelet2_osm`) applies them to every node and lanelet.

Coordinates
    Nodes carry ``lat``/``lon`` only (the INTERACTION maps have no ``local_x``/``local_y`` tags).
    They are projected as ``lanelet2.projection.UtmProjector(Origin(0, 0))`` does: a UTM forward
    projection (WGS84, scale 0.9996, false easting 500 km) in the zone of the origin, minus the
    projection of the origin itself, and no false northing (so the southern hemisphere stays
    continuous). The transverse Mercator is Krueger's series to order n^6, the series
    GeographicLib (and so lanelet2) uses; agreement is far below a millimetre. With origin
    (0, 0) the zone is 31 and the result is metric x/y in the frame of the INTERACTION csv files.
"""

from __future__ import annotations

import math

import numpy as np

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
