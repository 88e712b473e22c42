"""The Argoverse 1 HD map: an in-package reader with no ``argoverse-api`` dependency.

Two sources give the same :class:`ArgoverseMap` interface:

* **official** (:meth:`ArgoverseMap.from_official`): the three files per city of the Argoverse 1 map
  tarball, ``pruned_argoverse_{CITY}_{ID}_vector_map.xml`` (lane graph, read with
  ``xml.etree.ElementTree.iterparse``), ``{CITY}_{ID}_halluc_bbox_table.npy`` (``[L, 4]`` boxes
  ``xmin, ymin, xmax, ymax``) and ``{CITY}_{ID}_tableidx_to_laneid_map.json`` (row -> lane id).
  Every attribute and relation is the map's own.
* **derived** (:meth:`ArgoverseMap.from_derived`): ``{CITY}_lane_centerlines_derived.npz``
  (``lane_ids [L]``, ``offsets [L + 1]``, ``points [P, 2]``), centerlines only. What it lacks is
  rebuilt or marked unknown, never invented:

  - successors / predecessors are rebuilt from coincident endpoints: lane ``b`` is a successor of
    lane ``a`` (and ``a`` a predecessor of ``b``) when the last point of ``a`` and the first point of
    ``b`` are at most :data:`ENDPOINT_TOLERANCE` apart (1e-6 m: the shared map node, up to float
    noise; on the real cities the next-closest endpoint pairs, at 1 mm to 5 cm, are almost all
    opposite-direction lanes, so a looser tolerance would add wrong links);
  - the halluc bounding boxes are computed from the centerlines as the official API does: the
    centerline (exact duplicate points dropped) widened by :data:`HALLUC_LANE_WIDTH` / 2 on both
    sides along the normals of its ``numpy.gradient`` tangent; the box of those points;
  - intersection, turn direction and traffic control are :data:`UNKNOWN` (-1), and the left/right
    neighbours are unknown (``neighbors_known`` is False; :meth:`ArgoverseMap.adjacent_ids` returns
    ``UNKNOWN`` for both and :meth:`ArgoverseMap.relation_edges` gives no left/right edges).

:func:`load_argoverse_map` finds whichever source a map folder holds (official files first) and
caches the loaded map per process, so each worker parses a city once. Queries are vectorised over
numpy arrays (the bbox query is one comparison over all lanes of the city).

Lane ids are the map's int64 ids; an id the map does not hold raises ``KeyError``. Attribute codes
follow :mod:`datamodules.scenario`: ``is_intersection`` / ``traffic_control`` are 1 / 0 /
``UNKNOWN`` and ``turn_direction`` indexes :data:`~datamodules.scenario.TURN_DIRECTIONS`
(``none``, ``left``, ``right``) or is ``UNKNOWN``.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from datamodules.errors import ScenarioReadError
from datamodules.scenario import TURN_DIRECTIONS, UNKNOWN

CITY_IDS: dict[str, int] = {"MIA": 10316, "PIT": 10314}
"""The Argoverse 1 cities and the ids in their map file names."""

HALLUC_LANE_WIDTH = 3.8
"""Lane width (m) used to hallucinate lane polygons for the bbox table, as the official API."""

ENDPOINT_TOLERANCE = 1e-6
"""Largest distance (m) between an end point and a start point that counts as a shared node."""

NO_LANE = -1
"""Neighbour id meaning "no neighbour" in the official map (``None`` in the XML)."""

_BOOLEANS = {"True": 1, "False": 0}
_TURNS = {name.upper(): index for index, name in enumerate(TURN_DIRECTIONS)}
_EMPTY_EDGES = np.zeros((2, 0), dtype=np.int64)


@dataclass(frozen=True, eq=False)
class ArgoverseMap:
    """The lanes of one Argoverse 1 city (``L`` lanes, in the order of the source's table).

    Relations are stored as CSR: the predecessors of lane row ``i`` are
    ``predecessor_ids[predecessor_offsets[i]:predecessor_offsets[i + 1]]`` (raw lane ids; the
    official map may name lanes pruned from the file).
    """

    city: str
    source: str  # "official" | "derived"
    files: tuple[str, ...]
    lane_ids: np.ndarray  # [L] int64
    centerline_offsets: np.ndarray  # [L + 1] int64
    centerline_points: np.ndarray  # [P, 2] float64, in driving direction
    halluc_bboxes: np.ndarray  # [L, 4] float64 xmin, ymin, xmax, ymax
    is_intersection_codes: np.ndarray  # [L] int64 1 / 0 / UNKNOWN
    turn_direction_codes: np.ndarray  # [L] int64 index into TURN_DIRECTIONS or UNKNOWN
    traffic_control_codes: np.ndarray  # [L] int64 1 / 0 / UNKNOWN
    left_neighbor_ids: np.ndarray  # [L] int64 lane id or NO_LANE (meaningless when not neighbors_known)
    right_neighbor_ids: np.ndarray  # [L] int64
    neighbors_known: bool  # False for the derived source
    predecessor_offsets: np.ndarray  # [L + 1] int64
    predecessor_ids: np.ndarray  # [E_p] int64
    successor_offsets: np.ndarray  # [L + 1] int64
    successor_ids: np.ndarray  # [E_s] int64
    _order: np.ndarray = field(init=False, repr=False)  # [L] rows sorted by lane id
    _sorted_ids: np.ndarray = field(init=False, repr=False)  # [L] lane ids, ascending

    def __post_init__(self) -> None:
        order = np.argsort(self.lane_ids, kind="stable")
        sorted_ids = self.lane_ids[order]
        if np.any(sorted_ids[1:] == sorted_ids[:-1]):
            duplicate = int(sorted_ids[1:][sorted_ids[1:] == sorted_ids[:-1]][0])
            raise ScenarioReadError(self.files[-1], f"lane id {duplicate} appears more than once")
        object.__setattr__(self, "_order", order)
        object.__setattr__(self, "_sorted_ids", sorted_ids)

    def __repr__(self) -> str:
        return f"ArgoverseMap(city={self.city!r}, source={self.source!r}, lanes={self.num_lanes}, files={self.files})"

    # --- construction -------------------------------------------------------------------------

    @classmethod
    def from_official(cls, xml_path: str | Path, bbox_path: str | Path, table_path: str | Path) -> ArgoverseMap:
        """Read the official files of one city (the city is taken from the XML file name)."""
        xml_path, bbox_path, table_path = Path(xml_path), Path(bbox_path), Path(table_path)
        city = _city_of(xml_path)
        ways = _parse_vector_map(xml_path)
        table_ids = _read_table(table_path)
        bboxes = _read_bboxes(bbox_path, len(table_ids))
        missing = [lane_id for lane_id in table_ids if lane_id not in ways]
        if missing:
            raise ScenarioReadError(
                table_path, f"{len(missing)} lane ids (first {missing[0]}) are not in {xml_path.name}"
            )
        if len(ways) != len(table_ids):
            extra = sorted(set(ways) - set(table_ids))
            raise ScenarioReadError(xml_path, f"{len(extra)} lanes (first {extra[0]}) are not in {table_path.name}")
        lanes = [ways[lane_id] for lane_id in table_ids]
        points = [lane.points for lane in lanes]
        return cls(
            city=city,
            source="official",
            files=(str(xml_path), str(bbox_path), str(table_path)),
            lane_ids=np.asarray(table_ids, dtype=np.int64),
            centerline_offsets=_offsets([len(p) for p in points]),
            centerline_points=np.concatenate(points).reshape(-1, 2),
            halluc_bboxes=bboxes,
            is_intersection_codes=np.array([lane.is_intersection for lane in lanes], dtype=np.int64),
            turn_direction_codes=np.array([lane.turn_direction for lane in lanes], dtype=np.int64),
            traffic_control_codes=np.array([lane.traffic_control for lane in lanes], dtype=np.int64),
            left_neighbor_ids=np.array([lane.left for lane in lanes], dtype=np.int64),
            right_neighbor_ids=np.array([lane.right for lane in lanes], dtype=np.int64),
            neighbors_known=True,
            predecessor_offsets=_offsets([len(lane.predecessors) for lane in lanes]),
            predecessor_ids=np.array([i for lane in lanes for i in lane.predecessors], dtype=np.int64),
            successor_offsets=_offsets([len(lane.successors) for lane in lanes]),
            successor_ids=np.array([i for lane in lanes for i in lane.successors], dtype=np.int64),
        )

    @classmethod
    def from_derived(cls, npz_path: str | Path) -> ArgoverseMap:
        """Read a derived centerline file ``{CITY}_lane_centerlines_derived.npz`` (see the module)."""
        npz_path = Path(npz_path)
        city = npz_path.name.split("_")[0]
        if city not in CITY_IDS:
            raise ScenarioReadError(npz_path, f"file name does not start with a city of {sorted(CITY_IDS)}")
        try:
            with np.load(npz_path, allow_pickle=False) as archive:
                lane_ids = np.asarray(archive["lane_ids"], dtype=np.int64)
                offsets = np.asarray(archive["offsets"], dtype=np.int64)
                points = np.asarray(archive["points"], dtype=np.float64)
        except (OSError, ValueError, KeyError) as error:
            raise ScenarioReadError(npz_path, f"not a derived centerline archive ({error})") from error
        num_lanes = len(lane_ids)
        if num_lanes == 0:
            raise ScenarioReadError(npz_path, "holds no lanes")
        if (
            offsets.shape != (num_lanes + 1,)
            or offsets[0] != 0
            or offsets[-1] != len(points)
            or np.any(np.diff(offsets) < 2)
            or points.ndim != 2
            or points.shape[1] != 2
        ):
            raise ScenarioReadError(npz_path, "offsets [L + 1] do not index points [P, 2] with >= 2 points per lane")
        if not np.all(np.isfinite(points)):
            raise ScenarioReadError(npz_path, "centerline points are not all finite")
        predecessor_offsets, predecessor_ids, successor_offsets, successor_ids = _endpoint_connectivity(
            lane_ids, offsets, points, ENDPOINT_TOLERANCE
        )
        unknown = np.full(num_lanes, UNKNOWN, dtype=np.int64)
        return cls(
            city=city,
            source="derived",
            files=(str(npz_path),),
            lane_ids=lane_ids,
            centerline_offsets=offsets,
            centerline_points=points,
            halluc_bboxes=halluc_bboxes(offsets, points),
            is_intersection_codes=unknown,
            turn_direction_codes=unknown,
            traffic_control_codes=unknown,
            left_neighbor_ids=np.full(num_lanes, NO_LANE, dtype=np.int64),
            right_neighbor_ids=np.full(num_lanes, NO_LANE, dtype=np.int64),
            neighbors_known=False,
            predecessor_offsets=predecessor_offsets,
            predecessor_ids=predecessor_ids,
            successor_offsets=successor_offsets,
            successor_ids=successor_ids,
        )

    # --- vectorised access ---------------------------------------------------------------------

    @property
    def num_lanes(self) -> int:
        return len(self.lane_ids)

    def rows(self, lane_ids: np.ndarray | list[int]) -> np.ndarray:
        """Table rows of the given lane ids ``[K]`` int64; ``KeyError`` for an id not in the map."""
        lane_ids = np.asarray(lane_ids, dtype=np.int64).reshape(-1)
        position = np.searchsorted(self._sorted_ids, lane_ids)
        position = np.minimum(position, self.num_lanes - 1)
        found = self._sorted_ids[position] == lane_ids
        if not np.all(found):
            raise KeyError(f"lane {int(lane_ids[~found][0])} is not in the {self.city} map ({self.files[0]})")
        return self._order[position]

    def lane_ids_in_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
        """Ids of the lanes whose halluc bbox overlaps the box (touching counts), in table order."""
        boxes = self.halluc_bboxes  # [L, 4]
        overlap = (boxes[:, 0] <= xmax) & (boxes[:, 2] >= xmin) & (boxes[:, 1] <= ymax) & (boxes[:, 3] >= ymin)
        return self.lane_ids[overlap]

    def lane_ids_in_xy_bbox(self, x: float, y: float, half_size: float) -> np.ndarray:
        """Ids of the lanes whose halluc bbox overlaps the square ``[x ± half_size] x [y ± half_size]``."""
        return self.lane_ids_in_box(x - half_size, y - half_size, x + half_size, y + half_size)

    def centerlines(self, lane_ids: np.ndarray | list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Centerlines of several lanes as ``(offsets [K + 1], points [sum, 2])``."""
        rows = self.rows(lane_ids)
        starts, ends = self.centerline_offsets[rows], self.centerline_offsets[rows + 1]
        return _offsets(ends - starts), self.centerline_points[_ranges(starts, ends)]

    def relation_edges(self, lane_ids: np.ndarray | list[int]) -> dict[str, np.ndarray]:
        """Lane relations restricted to the given lanes, as ``[2, E]`` positions into ``lane_ids``.

        Keys ``left``, ``right``, ``predecessor``, ``successor``: an edge ``(i, j)`` says that lane
        ``lane_ids[i]`` is the left neighbour / right neighbour / a predecessor / a successor of
        lane ``lane_ids[j]``. Relations to lanes outside ``lane_ids`` are dropped; unknown
        neighbours (derived source) give no edges.
        """
        lane_ids = np.asarray(lane_ids, dtype=np.int64).reshape(-1)
        rows = self.rows(lane_ids)
        targets = np.arange(len(lane_ids), dtype=np.int64)
        edges = {}
        for name, neighbor_ids in (("left", self.left_neighbor_ids), ("right", self.right_neighbor_ids)):
            edges[name] = _restrict(neighbor_ids[rows], targets, lane_ids) if self.neighbors_known else _EMPTY_EDGES
        for name, offsets, ids in (
            ("predecessor", self.predecessor_offsets, self.predecessor_ids),
            ("successor", self.successor_offsets, self.successor_ids),
        ):
            starts, ends = offsets[rows], offsets[rows + 1]
            edges[name] = _restrict(ids[_ranges(starts, ends)], np.repeat(targets, ends - starts), lane_ids)
        return edges

    # --- per-lane queries (the official API's) ---------------------------------------------------

    def centerline(self, lane_id: int) -> np.ndarray:
        """The centerline waypoints ``[n, 2]`` of one lane, in driving direction."""
        row = int(self.rows([lane_id])[0])
        return self.centerline_points[self.centerline_offsets[row] : self.centerline_offsets[row + 1]]

    def is_intersection(self, lane_id: int) -> int:
        """1 if the lane is in an intersection, 0 if not, ``UNKNOWN`` (-1) when the source lacks it."""
        return int(self.is_intersection_codes[self.rows([lane_id])[0]])

    def turn_direction(self, lane_id: int) -> int:
        """Index into ``TURN_DIRECTIONS`` (none / left / right), or ``UNKNOWN``."""
        return int(self.turn_direction_codes[self.rows([lane_id])[0]])

    def traffic_control(self, lane_id: int) -> int:
        """1 if the lane has a traffic control measure, 0 if not, or ``UNKNOWN``."""
        return int(self.traffic_control_codes[self.rows([lane_id])[0]])

    def adjacent_ids(self, lane_id: int) -> tuple[int | None, int | None]:
        """``(left, right)`` neighbour ids; ``None`` for no neighbour, ``UNKNOWN`` for both when not known."""
        row = self.rows([lane_id])[0]
        if not self.neighbors_known:
            return UNKNOWN, UNKNOWN
        return _neighbor(self.left_neighbor_ids[row]), _neighbor(self.right_neighbor_ids[row])

    def predecessors(self, lane_id: int) -> list[int]:
        """Ids of the lanes that lead into this lane (may be empty)."""
        row = int(self.rows([lane_id])[0])
        return self.predecessor_ids[self.predecessor_offsets[row] : self.predecessor_offsets[row + 1]].tolist()

    def successors(self, lane_id: int) -> list[int]:
        """Ids of the lanes this lane leads into (may be empty)."""
        row = int(self.rows([lane_id])[0])
        return self.successor_ids[self.successor_offsets[row] : self.successor_offsets[row + 1]].tolist()


# --- finding and caching ---------------------------------------------------------------------------


def find_map_files(map_dir: str | Path, city: str) -> tuple[Path, ...]:
    """The files of ``city`` in ``map_dir``: the official triple if present, else the derived npz.

    Raises ``ScenarioReadError`` naming the folder and what was looked for when neither is there.
    """
    map_dir = Path(map_dir)
    if city not in CITY_IDS:
        raise ScenarioReadError(map_dir, f"unknown Argoverse 1 city {city!r} (expected one of {sorted(CITY_IDS)})")
    xml_files = sorted(map_dir.glob(f"pruned_argoverse_{city}_*_vector_map.xml"))
    if xml_files:
        xml_path = xml_files[0]
        city_id = xml_path.name[len(f"pruned_argoverse_{city}_") : -len("_vector_map.xml")]
        bbox_path = map_dir / f"{city}_{city_id}_halluc_bbox_table.npy"
        table_path = map_dir / f"{city}_{city_id}_tableidx_to_laneid_map.json"
        for path in (bbox_path, table_path):
            if not path.is_file():
                raise ScenarioReadError(path, f"missing: the official {city} map needs it next to {xml_path.name}")
        return xml_path, bbox_path, table_path
    derived = map_dir / f"{city}_lane_centerlines_derived.npz"
    if derived.is_file():
        return (derived,)
    raise ScenarioReadError(
        map_dir,
        f"no {city} map: expected pruned_argoverse_{city}_{CITY_IDS[city]}_vector_map.xml (+ halluc bbox table "
        f"and table-index json) or {derived.name}",
    )


def load_argoverse_map(map_dir: str | Path, city: str) -> ArgoverseMap:
    """Load the map of ``city`` from whichever source ``map_dir`` holds (cached per process)."""
    files = find_map_files(map_dir, city)
    return _load_cached(tuple(str(path.resolve()) for path in files), tuple(path.stat().st_mtime_ns for path in files))


@functools.lru_cache(maxsize=8)
def _load_cached(files: tuple[str, ...], mtimes: tuple[int, ...]) -> ArgoverseMap:
    if len(files) == 3:
        return ArgoverseMap.from_official(*files)
    return ArgoverseMap.from_derived(files[0])


# --- derived geometry ------------------------------------------------------------------------------


def halluc_bboxes(offsets: np.ndarray, points: np.ndarray, lane_width: float = HALLUC_LANE_WIDTH) -> np.ndarray:
    """Boxes ``[L, 4]`` (xmin, ymin, xmax, ymax) of the centerlines widened by ``lane_width``.

    Per lane, exact duplicate points are dropped; the tangent at each point is ``numpy.gradient``
    of the points (central differences inside, one-sided at the ends); the polygon points are the
    centerline points moved by ``± lane_width / 2`` along the unit normal. A one-point lane gives
    the box of that point.
    """
    lane_of_point = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))  # [P]
    order = np.lexsort((np.arange(len(points)), points[:, 1], points[:, 0], lane_of_point))
    repeated = np.zeros(len(points), dtype=bool)
    repeated[order[1:]] = (lane_of_point[order[1:]] == lane_of_point[order[:-1]]) & np.all(
        points[order[1:]] == points[order[:-1]], axis=1
    )
    keep = ~repeated
    offsets = _offsets(np.bincount(lane_of_point[keep], minlength=len(offsets) - 1))
    points = points[keep]  # [P', 2]
    count = np.diff(offsets)
    start, end = offsets[:-1], offsets[1:] - 1
    tangent = np.zeros_like(points)  # [P', 2]
    tangent[1:-1] = (points[2:] - points[:-2]) / 2.0
    multi = count > 1
    tangent[start[multi]] = points[start[multi] + 1] - points[start[multi]]
    tangent[end[multi]] = points[end[multi]] - points[end[multi] - 1]
    tangent[start[~multi]] = 0.0
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)  # [P', 1]
    normal = np.where(norm > 0, np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) / np.maximum(norm, 1e-300), 0.0)
    offset = normal * (lane_width / 2.0)  # [P', 2]
    low = np.minimum(points - offset, points + offset)  # [P', 2]
    high = np.maximum(points - offset, points + offset)  # [P', 2]
    return np.concatenate([np.minimum.reduceat(low, start, axis=0), np.maximum.reduceat(high, start, axis=0)], axis=1)


def _endpoint_connectivity(
    lane_ids: np.ndarray, offsets: np.ndarray, points: np.ndarray, tolerance: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CSR predecessors and successors from end point -> start point coincidence within ``tolerance``."""
    starts = points[offsets[:-1]]  # [L, 2]
    ends = points[offsets[1:] - 1]  # [L, 2]
    order = np.argsort(starts[:, 0], kind="stable")
    sorted_x = starts[order, 0]
    low = np.searchsorted(sorted_x, ends[:, 0] - tolerance, side="left")
    high = np.searchsorted(sorted_x, ends[:, 0] + tolerance, side="right")
    from_lane = np.repeat(np.arange(len(lane_ids)), high - low)  # [C]
    to_lane = order[_ranges(low, high)]  # [C]
    close = np.linalg.norm(ends[from_lane] - starts[to_lane], axis=1) <= tolerance
    close &= from_lane != to_lane
    from_lane, to_lane = from_lane[close], to_lane[close]
    successor_order = np.lexsort((to_lane, from_lane))
    predecessor_order = np.lexsort((from_lane, to_lane))
    num_lanes = len(lane_ids)
    return (
        _offsets(np.bincount(to_lane, minlength=num_lanes)),
        lane_ids[from_lane[predecessor_order]],
        _offsets(np.bincount(from_lane, minlength=num_lanes)),
        lane_ids[to_lane[successor_order]],
    )


# --- small helpers ---------------------------------------------------------------------------------


def _offsets(counts: np.ndarray | list[int]) -> np.ndarray:
    counts = np.asarray(counts, dtype=np.int64)
    return np.concatenate([np.zeros(1, dtype=np.int64), np.cumsum(counts)])


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, e)`` for each pair, vectorised."""
    counts = ends - starts
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    begin = np.repeat(starts - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    return begin + np.arange(total, dtype=np.int64)


def _restrict(source_ids: np.ndarray, targets: np.ndarray, lane_ids: np.ndarray) -> np.ndarray:
    """Edges ``[2, E]`` (position of source id in ``lane_ids``, target) for sources inside ``lane_ids``."""
    if len(lane_ids) == 0 or len(source_ids) == 0:
        return _EMPTY_EDGES
    order = np.argsort(lane_ids, kind="stable")
    position = np.minimum(np.searchsorted(lane_ids[order], source_ids), len(lane_ids) - 1)
    inside = lane_ids[order][position] == source_ids
    return np.stack([order[position[inside]], targets[inside]]).astype(np.int64)


def _neighbor(value: np.int64) -> int | None:
    return None if value == NO_LANE else int(value)


def _city_of(xml_path: Path) -> str:
    for city in CITY_IDS:
        if xml_path.name.startswith(f"pruned_argoverse_{city}_"):
            return city
    raise ScenarioReadError(xml_path, f"file name is not pruned_argoverse_{{{','.join(CITY_IDS)}}}_<id>_vector_map.xml")


@dataclass
class _Way:
    points: np.ndarray  # [n, 2]
    is_intersection: int
    turn_direction: int
    traffic_control: int
    left: int
    right: int
    predecessors: list[int]
    successors: list[int]


def _parse_vector_map(xml_path: Path) -> dict[int, _Way]:
    """All ``<way>`` lanes of the XML, by lane id (nodes resolved to their x, y)."""
    if not xml_path.is_file():
        raise ScenarioReadError(xml_path, "file not found")
    nodes: dict[str, tuple[float, float]] = {}
    ways: dict[int, _Way] = {}
    try:
        for _, element in ElementTree.iterparse(xml_path, events=("end",)):
            if element.tag == "node":
                nodes[element.attrib["id"]] = (float(element.attrib["x"]), float(element.attrib["y"]))
                element.clear()
            elif element.tag == "way":
                lane_id = int(element.attrib["lane_id"])
                if lane_id in ways:
                    raise ScenarioReadError(xml_path, f"lane {lane_id} is defined twice")
                ways[lane_id] = _parse_way(xml_path, lane_id, element, nodes)
                element.clear()
    except ScenarioReadError:
        raise
    except ElementTree.ParseError as error:
        raise ScenarioReadError(xml_path, f"not well-formed XML ({error})") from error
    except (KeyError, ValueError) as error:
        raise ScenarioReadError(xml_path, f"malformed node or way ({error!r})") from error
    if not ways:
        raise ScenarioReadError(xml_path, "holds no <way> lanes")
    return ways


def _parse_way(
    xml_path: Path, lane_id: int, element: ElementTree.Element, nodes: dict[str, tuple[float, float]]
) -> _Way:
    tags: dict[str, str] = {}
    predecessors: list[int] = []
    successors: list[int] = []
    refs: list[str] = []
    for child in element:
        if child.tag == "nd":
            refs.append(child.attrib["ref"])
        elif child.tag == "tag":
            key, value = child.attrib["k"], child.attrib["v"]
            if key == "predecessor":
                predecessors.append(int(value))
            elif key == "successor":
                successors.append(int(value))
            else:
                tags[key] = value
    where = f"lane {lane_id}"
    unknown_refs = [ref for ref in refs if ref not in nodes]
    if unknown_refs:
        raise ScenarioReadError(xml_path, f"{where} refers to node {unknown_refs[0]}, not defined before it")
    if len(refs) < 2:
        raise ScenarioReadError(xml_path, f"{where} has {len(refs)} <nd> waypoint(s); a centerline needs 2 at least")
    required = ("has_traffic_control", "turn_direction", "is_intersection", "l_neighbor_id", "r_neighbor_id")
    absent = [key for key in required if key not in tags]
    if absent:
        raise ScenarioReadError(xml_path, f"{where} lacks the tag(s) {', '.join(absent)}")
    try:
        return _Way(
            points=np.array([nodes[ref] for ref in refs], dtype=np.float64),
            is_intersection=_BOOLEANS[tags["is_intersection"]],
            turn_direction=_TURNS[tags["turn_direction"]],
            traffic_control=_BOOLEANS[tags["has_traffic_control"]],
            left=NO_LANE if tags["l_neighbor_id"] == "None" else int(tags["l_neighbor_id"]),
            right=NO_LANE if tags["r_neighbor_id"] == "None" else int(tags["r_neighbor_id"]),
            predecessors=predecessors,
            successors=successors,
        )
    except (KeyError, ValueError) as error:
        raise ScenarioReadError(xml_path, f"{where} has a tag value that is not valid ({error!r})") from error


def _read_table(table_path: Path) -> list[int]:
    if not table_path.is_file():
        raise ScenarioReadError(table_path, "file not found")
    try:
        table = json.loads(table_path.read_text())
        lane_ids = [int(table[str(index)]) for index in range(len(table))]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as error:
        raise ScenarioReadError(
            table_path, f"not a table-index -> lane-id JSON object with keys 0..n-1 ({error!r})"
        ) from error
    return lane_ids


def _read_bboxes(bbox_path: Path, num_lanes: int) -> np.ndarray:
    if not bbox_path.is_file():
        raise ScenarioReadError(bbox_path, "file not found")
    try:
        bboxes = np.load(bbox_path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise ScenarioReadError(bbox_path, f"not a numpy array file ({error})") from error
    if bboxes.shape != (num_lanes, 4):
        raise ScenarioReadError(bbox_path, f"shape {bboxes.shape}, expected ({num_lanes}, 4) for the table's lanes")
    bboxes = bboxes.astype(np.float64)
    if not np.all(np.isfinite(bboxes)) or np.any(bboxes[:, :2] > bboxes[:, 2:]):
        raise ScenarioReadError(bbox_path, "boxes must be finite (xmin, ymin, xmax, ymax) with min <= max")
    return bboxes
