"""A pure-Python reader of lanelet2 ``.osm`` maps (the INTERACTION maps), with no lanelet2 dependency.

What it reproduces of lanelet2 (checked against the official ``lanelet2`` package on all 18
INTERACTION maps by ``tests/test_lanelet2_osm.py`` when that package is installed). Measured with
lanelet2 1.2.3: node coordinates agree to 1.2e-10 m; successors, predecessors, left and right
neighbours agree for all 1034 lanelets; centerlines as described in
:func:`~datamodules.readers.lanelet2_geometry.lanelet2_centerline`.
The csv positions of the INTERACTION samples are in the same frame: 98.8-100 % of the car positions
of each training case lie inside a lanelet.

Coordinates
    Nodes carry ``lat``/``lon`` only; they are projected as ``lanelet2.projection.UtmProjector(Origin(0, 0))``
    does (:func:`~datamodules.readers.lanelet2_geometry.project_utm_origin`, the details there).

Lanelets
    A ``type=lanelet`` relation needs exactly one ``left`` and one ``right`` way member. The bounds
    are then *aligned* like lanelet2's ``geometry::align``: the left way is inverted when the middle
    point of the right way is not strictly to its right, then the right way is inverted when the
    middle point of the (aligned) left way is not strictly to its left (middle point: vertex
    ``n // 2`` of a way with more than two points, else the mean of its end points; side: the sign of
    the signed distance to the closest segment). An inverted bound is stored reversed, with its
    ``*_inverted`` flag set. A ``centerline`` member is used as a custom centerline; otherwise the
    centerline is computed with the algorithm of lanelet2's ``LaneletData::centerline``
    (:func:`~datamodules.readers.lanelet2_geometry.lanelet2_centerline`, which also says where it
    can differ).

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
from datamodules.readers.lanelet2_geometry import align_bounds, lanelet2_centerline, project_utm_origin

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
