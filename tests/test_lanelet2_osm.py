"""The pure-Python lanelet2 reader: projection, geometry, topology, bad input, real maps, lanelet2 parity."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest

from datamodules.errors import ScenarioReadError
from datamodules.readers import lanelet2_geometry
from datamodules.readers.lanelet2_geometry import (
    align_bounds,
    lanelet2_centerline,
    project_utm_origin,
    segments_intersect,
    transverse_mercator,
    utm_zone,
)
from datamodules.readers.lanelet2_osm import (
    LANE_CHANGE_BOTH,
    LANE_CHANGE_LEFT,
    LANE_CHANGE_NONE,
    LANE_CHANGE_RIGHT,
    lane_change_type,
    load_lanelet2_map,
    passable,
)
from tests.synthetic_interaction import write_lanelet2_osm

RELATIONS = ("successor", "predecessor", "left", "right")


@pytest.fixture(scope="module")
def synthetic_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_lanelet2_osm(tmp_path_factory.mktemp("osm") / "SYN_Road.osm")


def _real_maps(sample_data: Path) -> list[Path]:
    maps = sorted((sample_data / "interaction" / "maps").glob("*.osm"))
    if not maps:
        pytest.skip(f"no INTERACTION maps under {sample_data / 'interaction' / 'maps'}")
    return maps


# --- projection ------------------------------------------------------------------------------------


def test_utm_zones() -> None:
    assert utm_zone(0.0, 0.0) == 31
    assert utm_zone(0.0, -0.001) == 30
    assert utm_zone(40.0, -122.0) == 10
    assert utm_zone(60.0, 5.0) == 32  # Norway exception
    assert utm_zone(78.0, 10.0) == 33  # Svalbard exception
    with pytest.raises(ValueError, match="polar"):
        utm_zone(85.0, 0.0)


def test_transverse_mercator_equator_and_meridian() -> None:
    # the UTM easting of the zone edge (3 degrees from the central meridian) on the equator
    x, y = transverse_mercator(np.array([0.0]), np.array([0.0]), 3.0)
    assert 500000.0 + x[0] == pytest.approx(166021.4431, abs=1e-3)
    assert y[0] == 0.0
    # on the central meridian y = k0 * meridian arc length, integrated independently (float64 Simpson)
    a, f = lanelet2_geometry.WGS84_A, lanelet2_geometry.WGS84_F
    e2 = f * (2 - f)
    for lat in (0.01, 10.0, 45.0, 70.0):
        phi = np.linspace(0.0, math.radians(lat), 20001)
        integrand = a * (1 - e2) / (1 - e2 * np.sin(phi) ** 2) ** 1.5
        h = phi[1] - phi[0]
        arc = h / 3 * (integrand[0] + integrand[-1] + 4 * integrand[1:-1:2].sum() + 2 * integrand[2:-1:2].sum())
        x, y = transverse_mercator(np.array([lat]), np.array([9.0]), 9.0)
        assert abs(x[0]) < 1e-9
        assert y[0] == pytest.approx(lanelet2_geometry.UTM_K0 * arc, abs=1e-6)


def test_projection_is_local_to_the_origin_and_conformal() -> None:
    assert np.allclose(project_utm_origin(np.array([0.0]), np.array([0.0])), 0.0)
    # a small step east and north: both scaled by the same point scale (conformal), ~k at 3 deg off
    step = 1e-6
    base = project_utm_origin(np.array([0.01]), np.array([0.01]))[0]
    east = project_utm_origin(np.array([0.01]), np.array([0.01 + step]))[0] - base
    north = project_utm_origin(np.array([0.01 + step]), np.array([0.01]))[0] - base
    a, f = lanelet2_geometry.WGS84_A, lanelet2_geometry.WGS84_F
    e2 = f * (2 - f)
    phi = math.radians(0.01)
    n_radius = a / math.sqrt(1 - e2 * math.sin(phi) ** 2)
    m_radius = a * (1 - e2) / (1 - e2 * math.sin(phi) ** 2) ** 1.5
    scale_east = np.linalg.norm(east) / (n_radius * math.cos(phi) * math.radians(step))
    scale_north = np.linalg.norm(north) / (m_radius * math.radians(step))
    assert scale_east == pytest.approx(scale_north, rel=1e-6)
    assert abs(east[1]) / np.linalg.norm(east) < 1e-3 and abs(north[0]) / np.linalg.norm(north) < 1e-3


# --- geometry --------------------------------------------------------------------------------------


def test_segments_intersect_by_hand() -> None:
    starts = np.array([[0, -1], [0, 1], [2, 0], [1.5, 0], [0, 0], [1, -1], [3, 0]], dtype=float)
    ends = np.array([[0, 1], [1, 1], [3, 0], [2.5, 0], [0, 2], [1, 0], [4, 0]], dtype=float)
    # against p-q = (-1, 0)-(2, 0): cross, parallel above, collinear touching at 2, collinear overlap,
    # touching at (0, 0) by an end point, touching at (1, 0), collinear disjoint
    hit = segments_intersect(np.array([-1.0, 0.0]), np.array([2.0, 0.0]), starts, ends)
    assert hit.tolist() == [True, False, True, True, True, True, False]


def test_align_inverts_as_lanelet2() -> None:
    left = np.array([[0, 1], [5, 1], [10, 1]], dtype=float)
    right = np.array([[0, -1], [5, -1], [10, -1]], dtype=float)
    assert align_bounds(left, right) == (False, False)
    assert align_bounds(left[::-1], right) == (True, False)
    assert align_bounds(left, right[::-1]) == (False, True)
    # both reversed: the left way's middle check then the right one -> both flipped
    assert align_bounds(left[::-1], right[::-1]) == (True, True)


def test_centerline_of_a_rectangle_and_a_closed_start() -> None:
    left = np.array([[0, 2], [10, 2]], dtype=float)
    right = np.array([[0, -2], [5, -2], [10, -2]], dtype=float)
    # the nearest next point is right (5,-2) (rung 5.39/2) -> midpoint (2.5, 0); then left (10,2) from
    # right (5,-2) (rung 6.4/2) vs right (10,-2) from left (0,2) (rung 10.8/2) -> (7.5, 0); then the end
    assert np.allclose(lanelet2_centerline(left, right), [[0, 0], [2.5, 0], [7.5, 0], [10, 0]])
    closed_left = np.array([[0, 0], [10, 2]], dtype=float)
    closed_right = np.array([[0, 0], [10, -2]], dtype=float)
    ids = np.array([7, 8]), np.array([7, 9])
    assert np.allclose(lanelet2_centerline(closed_left, closed_right, *ids), [[0, 0], [10, 0]])


def test_traffic_rules_by_hand() -> None:
    assert passable({"subtype": "road"}, inverted=False)
    assert not passable({"subtype": "road", "one_way": "yes"}, inverted=True)
    assert not passable({"subtype": "road"}, inverted=True)  # vehicles: one way by default
    assert passable({"subtype": "road", "one_way": "no"}, inverted=True)
    assert not passable({"subtype": "crosswalk"}, inverted=False)
    assert passable({"subtype": "crosswalk", "participant:vehicle": "yes"}, inverted=False)
    assert not passable({"subtype": "road", "participant:vehicle": "no"}, inverted=False)
    dashed = {"type": "line_thin", "subtype": "dashed"}
    assert lane_change_type(dashed, inverted=False) == LANE_CHANGE_BOTH
    assert lane_change_type({"type": "line_thin", "subtype": "solid"}, inverted=False) == LANE_CHANGE_NONE
    assert lane_change_type({"type": "virtual"}, inverted=False) == LANE_CHANGE_NONE
    assert lane_change_type({"type": "virtual", "lane_change": "yes"}, inverted=False) == LANE_CHANGE_BOTH
    assert lane_change_type({**dashed, "lane_change": "no"}, inverted=False) == LANE_CHANGE_NONE
    dashed_solid = {"type": "line_thick", "subtype": "dashed_solid"}
    assert lane_change_type(dashed_solid, inverted=False) == LANE_CHANGE_RIGHT
    assert lane_change_type(dashed_solid, inverted=True) == LANE_CHANGE_LEFT
    assert lane_change_type({"lane_change:left": "yes"}, inverted=False) == LANE_CHANGE_LEFT
    assert lane_change_type({"lane_change:left": "yes", "lane_change:right": "yes"}, inverted=False) == LANE_CHANGE_BOTH
    assert lane_change_type({"lane_change:right": "yes"}, inverted=True) == LANE_CHANGE_LEFT


# --- the synthetic map -----------------------------------------------------------------------------


def test_synthetic_map_topology(synthetic_map: Path) -> None:
    m = load_lanelet2_map(synthetic_map)
    assert m.lanelet_ids.tolist() == [1, 2, 3, 4, 5, 6]
    assert m.location == "SYN_Road"
    # sources per target (see the MAP_LAYOUT picture)
    assert m.relation_lists("successor") == {1: [3], 2: [4], 3: [5], 4: [], 5: [], 6: []}
    assert m.relation_lists("predecessor") == {1: [], 2: [], 3: [1], 4: [2], 5: [3], 6: []}
    assert m.relation_lists("left") == {1: [2], 2: [], 3: [4], 4: [], 5: [], 6: []}
    assert m.relation_lists("right") == {1: [], 2: [1], 3: [], 4: [], 5: [], 6: []}
    # dashed_solid stored from x=40 to x=20: lanelet 3 may change left, lanelet 4 not right
    assert m.relation_lists("adjacent_right") == {1: [], 2: [], 3: [], 4: [3], 5: [], 6: []}
    assert m.left_inverted.tolist() == [False, False, True, False, False, False]
    assert m.right_inverted.tolist() == [False, False, False, True, False, False]
    assert m.passable.tolist() == [True, True, True, True, True, False]
    assert m.has_custom_centerline.tolist() == [False, False, False, False, True, False]
    # aligned bounds run in the driving direction (+x for lanelets 1-5)
    for row in range(5):
        for bound in (m.left_bound(row), m.right_bound(row), m.centerline(row)):
            assert bound[-1, 0] > bound[0, 0]
    centerline = m.centerline(2)
    assert np.allclose(centerline[0], 0.5 * (m.left_bound(2)[0] + m.right_bound(2)[0]))
    assert np.allclose(centerline[-1], 0.5 * (m.left_bound(2)[-1] + m.right_bound(2)[-1]))


def test_cache_returns_one_read_only_map_and_reloads_a_changed_file(tmp_path: Path) -> None:
    path = write_lanelet2_osm(tmp_path / "A.osm")
    first = load_lanelet2_map(path)
    assert load_lanelet2_map(str(path)) is first
    with pytest.raises(ValueError):
        first.node_xy[0, 0] = 1.0
    text = path.read_text().replace('<relation id="6"', '<relation id="66"')
    path.write_text(text)
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))
    assert load_lanelet2_map(path).lanelet_ids.tolist()[-1] == 66


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda text: text[: len(text) // 2], "malformed"),
        (lambda text: text.replace("<osm ", "<notosm ", 1).replace("</osm>", "</notosm>"), "not an osm file"),
        (lambda text: text.replace('<nd ref="1000" />', '<nd ref="999999" />', 1), "missing node 999999"),
        (lambda text: text.replace('ref="101" role="left"', 'ref="4242" role="left"', 1), "missing left way 4242"),
        (lambda text: text.replace('ref="100" role="right"', 'ref="100" role="left"', 1), "2 left bound ways"),
        (lambda text: text.replace('lat="', 'lat="x', 1), "no numeric lat/lon"),
    ],
)
def test_bad_osm_names_the_file(tmp_path: Path, edit: Callable[[str], str], message: str) -> None:
    path = write_lanelet2_osm(tmp_path / "Bad.osm")
    path.write_text(edit(path.read_text()))
    with pytest.raises(ScenarioReadError, match=message) as info:
        load_lanelet2_map(path)
    assert info.value.path.endswith("Bad.osm")


def test_missing_osm_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioReadError, match="not found") as info:
        load_lanelet2_map(tmp_path / "Nowhere.osm")
    assert "Nowhere.osm" in str(info.value)


# --- the real maps ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_all_real_maps_load(sample_data: Path) -> None:
    for path in _real_maps(sample_data):
        m = load_lanelet2_map(path)
        root = ElementTree.parse(path).getroot()
        expected = [
            int(relation.get("id"))
            for relation in root.iter("relation")
            if any(tag.get("k") == "type" and tag.get("v") == "lanelet" for tag in relation.findall("tag"))
        ]
        assert m.lanelet_ids.tolist() == expected, path.name
        assert len(m.node_ids) == len(root.findall("node")), path.name
        for row in range(m.num_lanelets):
            left, right, center = m.left_bound(row), m.right_bound(row), m.centerline(row)
            assert len(center) >= 2 and np.all(np.isfinite(center)), (path.name, row)
            assert np.allclose(center[0], 0.5 * (left[0] + right[0])), (path.name, row)
            assert np.allclose(center[-1], 0.5 * (left[-1] + right[-1])), (path.name, row)
        for name in RELATIONS:
            edges = getattr(m, name)
            assert edges.shape[0] == 2 and (edges.size == 0 or edges.max() < m.num_lanelets)
        # successor and predecessor are the same relation read both ways
        assert sorted(map(tuple, m.successor.T.tolist())) == sorted((b, a) for a, b in m.predecessor.T.tolist())


# --- parity with the official lanelet2 package -----------------------------------------------------


def _hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    def one_way(points: np.ndarray, polyline: np.ndarray) -> float:
        starts, ends = polyline[:-1], polyline[1:]
        direction = ends - starts
        worst = 0.0
        for point in points:
            t = np.clip(np.sum((point - starts) * direction, -1) / np.maximum(np.sum(direction**2, -1), 1e-300), 0, 1)
            worst = max(worst, float(np.min(np.linalg.norm(starts + t[:, None] * direction - point, axis=-1))))
        return worst

    return max(one_way(a, b), one_way(b, a))


def _compare_with_lanelet2(path: Path) -> dict[str, list[int]]:
    lanelet2 = pytest.importorskip("lanelet2", reason="the optional lanelet2 package is not installed")
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    reference = lanelet2.io.load(str(path), UtmProjector(Origin(0.0, 0.0)))
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    graph = lanelet2.routing.RoutingGraph(reference, rules)
    ours = load_lanelet2_map(path)
    points = {p.id: (p.x, p.y) for p in reference.pointLayer}
    node_error = max(np.hypot(*(xy - points[int(i)])) for i, xy in zip(ours.node_ids, ours.node_xy))
    assert node_error < 1e-6, path.name
    lists = {name: ours.relation_lists(name) for name in RELATIONS}
    counts = {name: [0, 0] for name in (*RELATIONS, "centerline")}
    worst = 0.0
    for row, lanelet_id in enumerate(ours.lanelet_ids.tolist()):
        lanelet = reference.laneletLayer[lanelet_id]
        left, right = graph.left(lanelet), graph.right(lanelet)
        expected = {
            "successor": sorted(x.id for x in graph.following(lanelet)),
            "predecessor": sorted(x.id for x in graph.previous(lanelet)),
            "left": [left.id] if left else [],
            "right": [right.id] if right else [],
        }
        for name in RELATIONS:
            counts[name][0] += expected[name] == lists[name][lanelet_id]
            counts[name][1] += 1
        center = np.array([(p.x, p.y) for p in lanelet.centerline])
        mine = ours.centerline(row)
        same = center.shape == mine.shape and np.allclose(center, mine, atol=1e-6)
        counts["centerline"][0] += same
        counts["centerline"][1] += 1
        if not same:
            worst = max(worst, _hausdorff(center, mine))
    counts["centerline_worst_cm"] = [math.ceil(worst * 100)]
    return counts


def test_synthetic_map_matches_lanelet2(synthetic_map: Path) -> None:
    counts = _compare_with_lanelet2(synthetic_map)
    for name in (*RELATIONS, "centerline"):
        assert counts[name][0] == counts[name][1], (name, counts)


@pytest.mark.slow
def test_real_maps_match_lanelet2(sample_data: Path) -> None:
    totals = {name: [0, 0] for name in (*RELATIONS, "centerline")}
    worst_cm = 0
    for path in _real_maps(sample_data):
        counts = _compare_with_lanelet2(path)
        for name, total in totals.items():
            total[0] += counts[name][0]
            total[1] += counts[name][1]
        worst_cm = max(worst_cm, counts["centerline_worst_cm"][0])
    for name in RELATIONS:
        assert totals[name][0] == totals[name][1], (name, totals)
    # centerlines: lanelet2's choice in exactly degenerate cases (a midpoint on the exit line) depends on
    # float rounding of its own projection; see lanelet2_centerline. The rest must be identical.
    same, total = totals["centerline"]
    assert same >= 0.95 * total and worst_cm <= 50, (totals, worst_cm)
