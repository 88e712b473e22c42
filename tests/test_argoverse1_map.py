"""The in-package Argoverse 1 map reader: official XML files written here, derived npz files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from datamodules.errors import ScenarioReadError
from datamodules.readers.argoverse1_map import (
    ENDPOINT_TOLERANCE,
    HALLUC_LANE_WIDTH,
    ArgoverseMap,
    find_map_files,
    halluc_bboxes,
    load_argoverse_map,
)
from datamodules.scenario import TURN_DIRECTIONS, UNKNOWN
from tests.synthetic_argoverse1 import SyntheticLane, demo_lanes, write_derived_map, write_official_map


def reference_halluc_bbox(centerline: np.ndarray, width: float = HALLUC_LANE_WIDTH) -> np.ndarray:
    """The official construction, per lane: unique points in order, gradient, normal via slopes."""
    _, first = np.unique(centerline, axis=0, return_index=True)
    centerline = centerline[np.sort(first)]
    if len(centerline) == 1:
        return np.concatenate([centerline[0], centerline[0]])
    dx, dy = np.gradient(centerline[:, 0]), np.gradient(centerline[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        theta = np.arctan(-1.0 / (dy / dx))
    displacement = np.stack([np.cos(theta), np.sin(theta)], axis=1) * width / 2.0
    polygon = np.concatenate([centerline + displacement, centerline - displacement])
    return np.concatenate([polygon.min(axis=0), polygon.max(axis=0)])


def naive_successors(
    lane_ids: np.ndarray, offsets: np.ndarray, points: np.ndarray, tolerance: float
) -> dict[int, set[int]]:
    """Successors by a hash grid of cell size ``tolerance`` (a different algorithm from the reader's):
    every start point in the 3 x 3 cells around an end point, kept if within ``tolerance``."""
    starts, ends = points[offsets[:-1]], points[offsets[1:] - 1]
    grid: dict[tuple[int, int], list[int]] = {}
    for index, (x, y) in enumerate(starts):
        grid.setdefault((int(np.floor(x / tolerance)), int(np.floor(y / tolerance))), []).append(index)
    result: dict[int, set[int]] = {}
    for index, (x, y) in enumerate(ends):
        cx, cy = int(np.floor(x / tolerance)), int(np.floor(y / tolerance))
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for other in grid.get((cx + dx, cy + dy), []):
                    if other != index and np.hypot(x - starts[other][0], y - starts[other][1]) <= tolerance:
                        result.setdefault(int(lane_ids[index]), set()).add(int(lane_ids[other]))
    return result


def naive_box_query(boxes: np.ndarray, lane_ids: np.ndarray, box: tuple[float, float, float, float]) -> list[int]:
    xmin, ymin, xmax, ymax = box
    found = []
    for lane_id, (lxmin, lymin, lxmax, lymax) in zip(lane_ids, boxes):
        if not (lxmax < xmin or lxmin > xmax or lymax < ymin or lymin > ymax):
            found.append(int(lane_id))
    return found


@pytest.fixture
def official_dir(tmp_path: Path) -> Path:
    write_official_map(tmp_path / "map_files", "PIT", demo_lanes())
    return tmp_path / "map_files"


# --- official XML source ------------------------------------------------------------------------------


def test_official_map_values_lane_by_lane(official_dir: Path) -> None:
    argoverse_map = load_argoverse_map(official_dir, "PIT")
    lanes = demo_lanes()
    assert argoverse_map.source == "official" and argoverse_map.city == "PIT" and argoverse_map.neighbors_known
    assert argoverse_map.lane_ids.tolist() == [lane.lane_id for lane in lanes]
    for lane in lanes:
        np.testing.assert_array_equal(argoverse_map.centerline(lane.lane_id), lane.points)
        assert argoverse_map.is_intersection(lane.lane_id) == int(lane.is_intersection)
        assert argoverse_map.traffic_control(lane.lane_id) == int(lane.traffic_control)
        assert TURN_DIRECTIONS[argoverse_map.turn_direction(lane.lane_id)] == lane.turn_direction.lower()
        assert argoverse_map.adjacent_ids(lane.lane_id) == (lane.left, lane.right)
        assert argoverse_map.predecessors(lane.lane_id) == lane.predecessors
        assert argoverse_map.successors(lane.lane_id) == lane.successors
    np.testing.assert_array_equal(
        argoverse_map.halluc_bboxes,
        [lane.bbox or (*(lane.points.min(axis=0) - 1.9), *(lane.points.max(axis=0) + 1.9)) for lane in lanes],
    )
    with pytest.raises(KeyError, match="lane 777"):
        argoverse_map.centerline(777)


def test_official_map_with_height_attribute(tmp_path: Path) -> None:
    write_official_map(tmp_path, "MIA", demo_lanes(), with_height=True)
    argoverse_map = load_argoverse_map(tmp_path, "MIA")
    np.testing.assert_array_equal(argoverse_map.centerline(300), demo_lanes()[6].points)


def test_bbox_query_touching_counts_and_matches_naive_overlap(official_dir: Path) -> None:
    argoverse_map = load_argoverse_map(official_dir, "PIT")
    xmin, ymin, xmax, ymax = 998.0, 998.0, 1032.0, 1002.0  # lane 500's box (exact binary numbers)
    for box in (
        (xmax, ymin, xmax + 5, ymax),
        (xmin - 5, ymin, xmin, ymax),
        (xmin, ymax, xmax, ymax + 5),
        (xmin, ymin - 5, xmax, ymin),
    ):
        assert argoverse_map.lane_ids_in_box(*box).tolist() == [500]  # touching one side counts
    for box in (
        (xmax + 0.25, ymin, xmax + 5, ymax),
        (xmin - 5, ymin, xmin - 0.25, ymax),
        (xmin, ymax + 0.25, xmax, ymax + 5),
        (xmin, ymin - 5, xmax, ymin - 0.25),
    ):
        assert argoverse_map.lane_ids_in_box(*box).tolist() == []
    assert argoverse_map.lane_ids_in_xy_bbox(xmax + 4.0, 1000.0, 4.0).tolist() == [500]
    assert argoverse_map.lane_ids_in_xy_bbox(xmax + 4.25, 1000.0, 4.0).tolist() == []
    rng = np.random.default_rng(0)
    for x, y, half in zip(rng.uniform(-20, 120, 40), rng.uniform(-20, 30, 40), rng.uniform(0.0, 30.0, 40)):
        box = (x - half, y - half, x + half, y + half)
        expected = naive_box_query(argoverse_map.halluc_bboxes, argoverse_map.lane_ids, box)
        assert argoverse_map.lane_ids_in_xy_bbox(x, y, half).tolist() == expected


def test_relation_edges_restricted_to_the_given_lanes(official_dir: Path) -> None:
    argoverse_map = load_argoverse_map(official_dir, "PIT")
    subset = [300, 201, 100, 101, 200, 102]
    edges = argoverse_map.relation_edges(subset)
    by_id = {lane.lane_id: lane for lane in demo_lanes()}
    expected: dict[str, set[tuple[int, int]]] = {
        "left": set(),
        "right": set(),
        "predecessor": set(),
        "successor": set(),
    }
    for j, target in enumerate(subset):
        lane = by_id[target]
        sources = {
            "left": [lane.left],
            "right": [lane.right],
            "predecessor": lane.predecessors,
            "successor": lane.successors,
        }
        for name, ids in sources.items():
            expected[name] |= {(subset.index(i), j) for i in ids if i in subset}
    for name, edge_index in edges.items():
        assert edge_index.dtype == np.int64 and edge_index.shape[0] == 2
        assert {tuple(edge) for edge in edge_index.T.tolist()} == expected[name], name
    assert (subset.index(201), subset.index(101)) in expected["left"]  # 201 is the left neighbour of 101
    assert (subset.index(300), subset.index(201)) in expected["successor"]
    offsets, points = argoverse_map.centerlines(subset)
    for k, lane_id in enumerate(subset):
        np.testing.assert_array_equal(points[offsets[k] : offsets[k + 1]], by_id[lane_id].points)


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        ("no_bbox", "halluc_bbox_table.npy: missing"),
        ("no_table", "tableidx_to_laneid_map.json: missing"),
        ("bad_xml", "not well-formed XML"),
        ("bad_turn", "tag value that is not valid"),
        ("unknown_node", "refers to node 999"),
        ("missing_tag", "lacks the tag"),
        ("one_waypoint", "lane 100 has 1 <nd> waypoint"),
        ("bbox_shape", r"shape \(3, 4\), expected \(9, 4\)"),
        ("table_extra_lane", "lane ids .* are not in pruned_argoverse_PIT"),
        ("table_not_json", "not a table-index"),
    ],
)
def test_broken_official_files_name_the_file(official_dir: Path, damage: str, match: str) -> None:
    xml_path, bbox_path, table_path = find_map_files(official_dir, "PIT")
    text = xml_path.read_text()
    if damage == "no_bbox":
        bbox_path.unlink()
    elif damage == "no_table":
        table_path.unlink()
    elif damage == "bad_xml":
        xml_path.write_text(text[: len(text) // 2])
    elif damage == "bad_turn":
        xml_path.write_text(text.replace('v="LEFT"', 'v="SIDEWAYS"'))
    elif damage == "unknown_node":
        xml_path.write_text(text.replace('<nd ref="5" />', '<nd ref="999" />', 1))
    elif damage == "one_waypoint":
        xml_path.write_text(text.replace("".join(f'    <nd ref="{i}" />\n' for i in range(1, 10)), "", 1))
    elif damage == "missing_tag":
        xml_path.write_text(text.replace('<tag k="is_intersection" v="False" />', "", 1))
    elif damage == "bbox_shape":
        np.save(bbox_path, np.zeros((3, 4)))
    elif damage == "table_extra_lane":
        table = json.loads(table_path.read_text())
        table[str(len(table))] = 123456
        table_path.write_text(json.dumps(table))
        np.save(bbox_path, np.zeros((len(table), 4)))
    elif damage == "table_not_json":
        table_path.write_text("{not json")
    with pytest.raises(ScenarioReadError, match=match):
        load_argoverse_map(official_dir, "PIT")


def test_find_map_files_errors_and_preference(tmp_path: Path) -> None:
    with pytest.raises(ScenarioReadError, match="no PIT map: expected pruned_argoverse_PIT_10314_vector_map.xml"):
        find_map_files(tmp_path, "PIT")
    with pytest.raises(ScenarioReadError, match="unknown Argoverse 1 city 'NYC'"):
        find_map_files(tmp_path, "NYC")
    write_derived_map(tmp_path, "PIT", demo_lanes())
    assert [path.name for path in find_map_files(tmp_path, "PIT")] == ["PIT_lane_centerlines_derived.npz"]
    write_official_map(tmp_path, "PIT", demo_lanes())
    assert find_map_files(tmp_path, "PIT")[0].name == "pruned_argoverse_PIT_10314_vector_map.xml"
    assert load_argoverse_map(tmp_path, "PIT") is load_argoverse_map(tmp_path, "PIT")  # cached per process


# --- derived npz source -------------------------------------------------------------------------------


def test_derived_map_rebuilds_connectivity_and_marks_attributes_unknown(tmp_path: Path) -> None:
    lanes = demo_lanes()
    argoverse_map = ArgoverseMap.from_derived(write_derived_map(tmp_path, "MIA", lanes))
    assert argoverse_map.source == "derived" and argoverse_map.city == "MIA" and not argoverse_map.neighbors_known
    ids = {lane.lane_id for lane in lanes}
    for lane in lanes:
        # the demo map's official successors, minus the pruned one, all share an endpoint
        assert argoverse_map.successors(lane.lane_id) == sorted(i for i in lane.successors if i in ids)
        assert argoverse_map.predecessors(lane.lane_id) == sorted(lane.predecessors)
        assert argoverse_map.is_intersection(lane.lane_id) == UNKNOWN
        assert argoverse_map.turn_direction(lane.lane_id) == UNKNOWN
        assert argoverse_map.traffic_control(lane.lane_id) == UNKNOWN
        assert argoverse_map.adjacent_ids(lane.lane_id) == (UNKNOWN, UNKNOWN)
        np.testing.assert_allclose(
            argoverse_map.halluc_bboxes[argoverse_map.rows([lane.lane_id])[0]],
            reference_halluc_bbox(lane.points),
            atol=1e-12,
        )
    edges = argoverse_map.relation_edges([100, 101, 200, 201])
    assert edges["left"].shape == (2, 0) and edges["right"].shape == (2, 0)
    assert {tuple(e) for e in edges["successor"].T.tolist()} == {(1, 0), (3, 2)}


def test_derived_endpoint_tolerance(tmp_path: Path) -> None:
    a = SyntheticLane(1, np.array([[0.0, 0.0], [10.0, 0.0]]))
    inside = SyntheticLane(2, np.array([[10.0 + ENDPOINT_TOLERANCE / 2, 0.0], [20.0, 0.0]]))
    outside = SyntheticLane(3, np.array([[10.0, 3 * ENDPOINT_TOLERANCE], [20.0, 5.0]]))
    argoverse_map = ArgoverseMap.from_derived(write_derived_map(tmp_path, "PIT", [a, inside, outside]))
    assert argoverse_map.successors(1) == [2]
    assert argoverse_map.predecessors(2) == [1] and argoverse_map.predecessors(3) == []


def test_halluc_bboxes_match_the_official_construction_on_odd_lanes() -> None:
    rng = np.random.default_rng(1)
    lines = [
        np.array([[0.0, 0.0], [0.0, 5.0], [0.0, 9.0]]),  # vertical: dx = 0
        np.array([[0.0, 0.0], [4.0, 0.0]]),  # horizontal: dy = 0
        np.array([[1.0, 1.0], [2.0, 3.0], [2.0, 3.0], [4.0, 2.0]]),  # repeated point
        np.array([[5.0, 5.0]]),  # one point
        np.cumsum(rng.normal(size=(10, 2)), axis=0),
    ]
    offsets = np.concatenate([[0], np.cumsum([len(line) for line in lines])])
    boxes = halluc_bboxes(offsets, np.concatenate(lines))
    for line, box in zip(lines, boxes):
        np.testing.assert_allclose(box, reference_halluc_bbox(line), atol=1e-12)


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ({"lane_ids": [1], "offsets": [0, 3], "points": np.zeros((2, 2))}, "offsets"),
        ({"lane_ids": [1, 2], "offsets": [0, 1, 3], "points": np.zeros((3, 2))}, ">= 2 points per lane"),
        ({"lane_ids": [1], "offsets": [0, 2], "points": [[0.0, np.nan], [1.0, 1.0]]}, "not all finite"),
        ({"lane_ids": [1, 1], "offsets": [0, 2, 4], "points": np.arange(8.0).reshape(4, 2)}, "lane id 1 appears more"),
        ({"lane_ids": [1], "offsets": [0, 2]}, "not a derived centerline archive"),
    ],
)
def test_broken_derived_files_name_the_file(tmp_path: Path, arrays: dict[str, object], match: str) -> None:
    path = tmp_path / "PIT_lane_centerlines_derived.npz"
    np.savez(path, **arrays)
    with pytest.raises(ScenarioReadError, match=match) as error:
        ArgoverseMap.from_derived(path)
    assert error.value.path == str(path)


@pytest.mark.parametrize("city", ["MIA", "PIT"])
def test_real_derived_map(sample_data: Path, city: str) -> None:
    path = sample_data / "argoverse1" / "map_derived" / f"{city}_lane_centerlines_derived.npz"
    argoverse_map = load_argoverse_map(path.parent, city)
    with np.load(path) as archive:
        lane_ids, offsets, points = archive["lane_ids"], archive["offsets"], archive["points"]
    np.testing.assert_array_equal(argoverse_map.lane_ids, lane_ids)
    expected = naive_successors(lane_ids, offsets, points, ENDPOINT_TOLERANCE)
    predecessors: dict[int, set[int]] = {}
    for source, targets in expected.items():
        for target in targets:
            predecessors.setdefault(target, set()).add(source)
    for lane_id in lane_ids.tolist():
        assert set(argoverse_map.successors(lane_id)) == expected.get(lane_id, set())
        assert set(argoverse_map.predecessors(lane_id)) == predecessors.get(lane_id, set())
    assert len(expected) > 0.9 * len(lane_ids)  # most lanes continue somewhere
    sample = np.random.default_rng(2).choice(len(lane_ids), size=300, replace=False)
    for row in sample:
        np.testing.assert_allclose(
            argoverse_map.halluc_bboxes[row], reference_halluc_bbox(points[offsets[row] : offsets[row + 1]]), atol=1e-9
        )
    for x, y in points[sample[:20]]:
        box = (x - 40.0, y - 40.0, x + 40.0, y + 40.0)
        assert argoverse_map.lane_ids_in_xy_bbox(x, y, 40.0).tolist() == naive_box_query(
            argoverse_map.halluc_bboxes, lane_ids, box
        )


def test_real_size_official_file_agrees_with_the_derived_source(sample_data: Path, tmp_path: Path) -> None:
    """The real PIT centerlines and rebuilt connectivity, written in the official format, read back
    by the XML reader: the same lanes, centerlines, relations and query answers."""
    derived = load_argoverse_map(sample_data / "argoverse1" / "map_derived", "PIT")
    lanes = [
        SyntheticLane(
            lane_id,
            derived.centerline(lane_id),
            predecessors=derived.predecessors(lane_id),
            successors=derived.successors(lane_id),
            bbox=tuple(derived.halluc_bboxes[row]),
        )
        for row, lane_id in enumerate(derived.lane_ids.tolist())
    ]
    official = ArgoverseMap.from_official(*write_official_map(tmp_path, "PIT", lanes))
    np.testing.assert_array_equal(official.lane_ids, derived.lane_ids)
    np.testing.assert_array_equal(official.centerline_offsets, derived.centerline_offsets)
    np.testing.assert_array_equal(official.centerline_points, derived.centerline_points)
    np.testing.assert_array_equal(official.halluc_bboxes, derived.halluc_bboxes)
    for name in ("predecessor_offsets", "predecessor_ids", "successor_offsets", "successor_ids"):
        np.testing.assert_array_equal(getattr(official, name), getattr(derived, name), err_msg=name)
    x, y = derived.centerline_points[len(derived.centerline_points) // 2]
    crop = official.lane_ids_in_xy_bbox(x, y, 80.0)
    np.testing.assert_array_equal(crop, derived.lane_ids_in_xy_bbox(x, y, 80.0))
    for name in ("predecessor", "successor"):
        np.testing.assert_array_equal(official.relation_edges(crop)[name], derived.relation_edges(crop)[name])
