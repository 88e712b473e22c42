"""The package's one graph layout: :class:`ScenarioData`, built from any :class:`RawScenario`.

Every dataset reader returns a :class:`~datamodules.scenario.RawScenario` (world coordinates,
numpy); :func:`build_graph` turns it into a :class:`ScenarioData`, a PyG ``HeteroData`` with the
layout below. This docstring is the layout's reference documentation; the model codes against it.

Coordinates
-----------
All positions are ``float32`` **relative to** ``origin`` (``float64`` world coordinates of the
scene origin), so ``world = relative + origin``. The origin is, in this order of preference:

1. the focal agent's position at the current step, when the focal agent is visible then;
2. the mean position of the agents visible at the current step;
3. the mean of all visible historical agent positions;
4. the mean of the lane centerline points;
5. ``(0, 0)``.

No rotation is applied: the model is query-centric and invariant to it. Headings are radians in the
world frame, velocities m/s. The current step is ``num_historical_steps - 1``;
``T = num_historical_steps + num_future_steps``.

Graph-level attributes
----------------------
=========================== ====================================================================
``dataset``                 str: ``"av2"``, ``"argoverse1"`` or ``"interaction"``
``split``                   str: ``"train"``, ``"val"``, ``"test"`` or a user-defined split
``scenario_id``             str
``city``                    str: city (Argoverse) or location name (INTERACTION)
``case_id``                 int: INTERACTION case id, ``-1`` elsewhere
``origin``                  ``[1, 2]`` float64 world coordinates of the origin
``num_historical_steps``    int ``H``
``num_future_steps``        int ``F``
``timestamps``              ``[1, T]`` float32 seconds relative to the current step; steps without
                            a timestamp (e.g. the future of a test scenario) get nominal 0.1 s
                            spacing, so the tensor is nan-free
=========================== ====================================================================

``agent`` nodes (``N`` agents: those visible at one historical step at least)
-----------------------------------------------------------------------------
=================== ============================ ==================================================
``num_nodes``       int                          ``N``
``id``              ``[N]`` int64                numeric ids (the reader documents the mapping)
``track_id``        list[str] of length ``N``    raw track ids, as written in the files
``position``        ``[N, T, 2]`` float32        0 where invisible
``heading``         ``[N, T]`` float32           0 where ``heading_mask`` is False
``velocity``        ``[N, T, 2]`` float32        0 where ``velocity_mask`` is False
``visible_mask``    ``[N, T]`` bool              the agent is observed at that step
``heading_mask``    ``[N, T]`` bool              visible and the heading is known
``velocity_mask``   ``[N, T]`` bool              visible and the velocity is known
``type``            ``[N]`` int64                index into ``scenario.AGENT_TYPES``
``category``        ``[N]`` int64                index into ``scenario.AGENT_CATEGORIES``
``length``          ``[N]`` float32              metres, 0 where unknown
``width``           ``[N]`` float32              metres, 0 where unknown
``size_mask``       ``[N]`` bool                 length and width are both known
``focal_mask``      ``[N]`` bool                 the focal agent (at most one per scenario)
``scored_mask``     ``[N]`` bool                 agents the benchmark scores
``av_mask``         ``[N]`` bool                 the autonomous / ego vehicle
=================== ============================ ==================================================

Added by :class:`datamodules.transforms.TargetBuilder` (never cached): ``target``
``[N, H, F, 2]`` float32, for each historical step ``t`` the positions at ``t+1 .. t+F`` relative
to ``origin`` (0 where not visible); ``target_mask`` ``[N, H, F]`` bool; ``predict_mask``
``[N, H]`` bool, True where the agent is visible at each of the last ``num_visible_steps`` steps
ending at ``t``.

``lane`` nodes (``M`` lanes)
----------------------------
======================= ================= ==========================================================
``num_nodes``           int               ``M``
``id``                  ``[M]`` int64     raw lane ids
``position``            ``[M, 2]`` f32    centerline point ``c = (K - 1) // 2`` of its ``K`` points
``heading``             ``[M]`` f32       direction of centerline segment ``c`` (towards ``c + 1``)
``length``              ``[M]`` f32       centerline length
``type``                ``[M]`` int64     index into ``scenario.LANE_TYPES``, -1 unknown
``is_intersection``     ``[M]`` int64     1 / 0, -1 unknown
``turn_direction``      ``[M]`` int64     index into ``scenario.TURN_DIRECTIONS``, -1 unknown
``traffic_control``     ``[M]`` int64     1 / 0, -1 unknown
``visible_mask``        ``[M]`` bool      all True; :class:`~datamodules.transforms.LaneOcclusion`
                                          clears it for occluded lanes
======================= ================= ==========================================================

Every lane centerline must have two points at least (:func:`build_graph` raises otherwise).

``lane_piece`` nodes (``S`` pieces: the segments of every lane polyline)
------------------------------------------------------------------------
A reader attaches polylines (boundaries and/or centerlines) to lanes; each segment between two
consecutive points of a polyline is one piece. Polylines with fewer than two points give no piece.

=============== ================= =======================================================
``num_nodes``   int               ``S``
``position``    ``[S, 2]`` f32    segment midpoint
``heading``     ``[S]`` f32       segment direction
``length``      ``[S]`` f32       segment length
``side``        ``[S]`` int64     index into ``scenario.POLYLINE_SIDES`` (left / center / right)
=============== ================= =======================================================

Edges (every ``edge_index`` is ``[2, E]`` int64; row 0 source, row 1 target)
-----------------------------------------------------------------------------
=================================== ==============================================================
``('lane_piece', 'to', 'lane')``    each piece -> the lane it belongs to
``('lane', 'left', 'lane')``        the source lane is the left neighbour of the target lane
``('lane', 'right', 'lane')``       the source lane is the right neighbour of the target lane
``('lane', 'predecessor', 'lane')`` the source lane is a predecessor of the target lane
``('lane', 'successor', 'lane')``   the source lane is a successor of the target lane
=================================== ==============================================================

All five edge types are always present (possibly empty). They are 1-hop relations exactly as the
reader gave them; multi-hop expansion is the model's job.

Batching
--------
:class:`ScenarioData` increments each edge store's ``edge_index`` by the number of source and
target nodes already in the batch and increments nothing else: the layout has no node-level
attribute that points at nodes (the focal / scored / AV agents are boolean masks). Strings become
lists (``batch.scenario_id``), ``track_id`` a list of lists, integers (``case_id``,
``num_historical_steps``, ``num_future_steps``) ``[B]`` tensors, ``origin`` ``[B, 2]`` and
``timestamps`` ``[B, T]``; ``batch[node_type].batch`` / ``.ptr`` give each node's scenario.

Caching
-------
:func:`graph_to_dict` / :func:`graph_from_dict` convert to and from a plain dict that loads with
``torch.load(weights_only=True)``. :data:`LAYOUT_VERSION` changes whenever this layout does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch_geometric.data import HeteroData
from torch_geometric.data.storage import EdgeStorage, NodeStorage

from datamodules.scenario import RawScenario

LAYOUT_VERSION = 2
"""Bumped whenever the layout above, or what a reader writes into it, changes, so that caches built
before are rebuilt (2: INTERACTION recording windows' ``scenario_id`` names the recording)."""

NOMINAL_STEP_SECONDS = 0.1
"""Spacing given to steps that have no timestamp."""

AGENT = "agent"
LANE = "lane"
LANE_PIECE = "lane_piece"
PIECE_TO_LANE: tuple[str, str, str] = (LANE_PIECE, "to", LANE)
LANE_RELATIONS: tuple[str, ...] = ("left", "right", "predecessor", "successor")
"""The lane -> lane edge types ``(LANE, relation, LANE)``; the order matches ``RawScenario``."""
EDGE_TYPES: tuple[tuple[str, str, str], ...] = (PIECE_TO_LANE,) + tuple(
    (LANE, relation, LANE) for relation in LANE_RELATIONS
)


class ScenarioData(HeteroData):
    """A scenario in the package's ``HeteroData`` layout (see the module docstring).

    Only ``edge_index`` attributes of edge stores point at nodes; :meth:`__inc__` offsets them by
    ``(num_source_nodes, num_target_nodes)`` and leaves every other attribute as it is (PyG's
    default would also offset any edge attribute whose name merely contains ``"index"``).
    """

    def __inc__(
        self, key: str, value: Any, store: NodeStorage | EdgeStorage | None = None, *args: Any, **kwargs: Any
    ) -> Any:
        if isinstance(store, EdgeStorage) and key == "edge_index":
            return torch.tensor(store.size()).view(2, 1)
        return 0


def node_scenes(store: NodeStorage) -> torch.Tensor:
    """``[num_nodes]`` long: the scene of every node of ``store``, its ``batch`` vector in a PyG
    :class:`~torch_geometric.data.Batch`, zeros in a single scenario (which has none)."""
    if "batch" in store:
        return store.batch
    return torch.zeros(store.num_nodes, dtype=torch.long, device=store.position.device)


def _segments(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start point index and polyline index of every segment of flat polylines.

    Args:
        offsets: ``[P + 1]`` polyline ``i`` is ``points[offsets[i]:offsets[i + 1]]``.

    Returns:
        ``(start, polyline)``, each ``[S]`` int64: segment ``s`` goes from point ``start[s]`` to
        ``start[s] + 1`` and belongs to polyline ``polyline[s]``.
    """
    counts = np.maximum(np.diff(offsets) - 1, 0)  # [P]
    polyline = np.repeat(np.arange(len(counts), dtype=np.int64), counts)  # [S]
    first_segment = np.cumsum(counts) - counts  # [P]
    local = np.arange(int(counts.sum()), dtype=np.int64) - first_segment[polyline]  # [S]
    return offsets[:-1][polyline] + local, polyline


def _origin(raw: RawScenario) -> np.ndarray:
    """The scene origin ``[2]`` float64 (see the module docstring for the order of preference)."""
    current = raw.num_historical_steps - 1
    visible_now = raw.agent_visible[:, current]  # [N]
    if raw.focal_index >= 0 and visible_now[raw.focal_index]:
        return raw.agent_position[raw.focal_index, current].astype(np.float64)
    if visible_now.any():
        return raw.agent_position[visible_now, current].mean(axis=0)
    history = raw.agent_visible[:, : raw.num_historical_steps]  # [N, H]
    if history.any():
        return raw.agent_position[:, : raw.num_historical_steps][history].mean(axis=0)
    if len(raw.lane_centerline_points):
        return raw.lane_centerline_points.mean(axis=0)
    return np.zeros(2, dtype=np.float64)


def _relative_timestamps(raw: RawScenario) -> np.ndarray:
    """``[T]`` seconds relative to the current step, nominal spacing where a timestamp is missing."""
    steps = np.arange(raw.num_steps, dtype=np.float64) - (raw.num_historical_steps - 1)  # [T]
    nominal = steps * NOMINAL_STEP_SECONDS  # [T]
    timestamps = np.asarray(raw.timestamps, dtype=np.float64)  # [T]
    current = timestamps[raw.num_historical_steps - 1]
    if not np.isfinite(current):
        return nominal
    relative = timestamps - current  # [T]
    return np.where(np.isfinite(relative), relative, nominal)


def _masked(values: np.ndarray, mask: np.ndarray) -> torch.Tensor:
    """float32 tensor of ``values`` with 0 wherever ``mask`` is False (broadcast over trailing dims)."""
    while mask.ndim < values.ndim:
        mask = mask[..., None]
    return torch.from_numpy(np.where(mask, values, 0.0).astype(np.float32))


def _edges(edge_index: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.asarray(edge_index, dtype=np.int64).reshape(2, -1).copy())  # [2, E]


def _add_agents(data: ScenarioData, raw: RawScenario, origin: np.ndarray) -> None:
    keep = np.flatnonzero(raw.agent_visible[:, : raw.num_historical_steps].any(axis=1))  # [N]
    visible = raw.agent_visible[keep]  # [N, T]
    position = raw.agent_position[keep] - origin  # [N, T, 2]
    heading = raw.agent_heading[keep]  # [N, T]
    velocity = raw.agent_velocity[keep]  # [N, T, 2]
    heading_mask = visible & np.isfinite(heading)  # [N, T]
    velocity_mask = visible & np.isfinite(velocity).all(axis=-1)  # [N, T]
    length, width = raw.agent_length[keep], raw.agent_width[keep]  # [N], [N]
    store = data[AGENT]
    store.num_nodes = len(keep)
    store.id = torch.from_numpy(np.asarray(raw.agent_ids, dtype=np.int64)[keep].copy())
    store.track_id = [raw.agent_track_ids[i] for i in keep]
    store.position = _masked(position, visible)
    store.heading = _masked(heading, heading_mask)
    store.velocity = _masked(velocity, velocity_mask)
    store.visible_mask = torch.from_numpy(visible.copy())
    store.heading_mask = torch.from_numpy(heading_mask)
    store.velocity_mask = torch.from_numpy(velocity_mask)
    store.type = torch.from_numpy(np.asarray(raw.agent_type, dtype=np.int64)[keep].copy())
    store.category = torch.from_numpy(np.asarray(raw.agent_category, dtype=np.int64)[keep].copy())
    store.length = _masked(length, np.isfinite(length))
    store.width = _masked(width, np.isfinite(width))
    store.size_mask = torch.from_numpy(np.isfinite(length) & np.isfinite(width))
    store.focal_mask = torch.from_numpy(keep == raw.focal_index)
    store.scored_mask = torch.from_numpy(np.asarray(raw.agent_scored, dtype=bool)[keep].copy())
    store.av_mask = torch.from_numpy(keep == raw.av_index)


def _where(raw: RawScenario) -> str:
    return f"{raw.dataset} scenario {raw.scenario_id!r} ({', '.join(raw.source_files) or 'no file'})"


def _add_lanes(data: ScenarioData, raw: RawScenario, origin: np.ndarray) -> None:
    offsets = np.asarray(raw.lane_centerline_offsets, dtype=np.int64)  # [M + 1]
    num_points = np.diff(offsets)  # [M]
    short = np.flatnonzero(num_points < 2)
    if len(short):
        raise ValueError(
            f"{_where(raw)}: lane id {int(raw.lane_ids[short[0]])} has a centerline of "
            f"{int(num_points[short[0]])} point(s); every lane needs two at least"
        )
    points = raw.lane_centerline_points - origin  # [K, 2]
    start, lane_of_segment = _segments(offsets)  # [Sc], [Sc]
    segment_length = np.linalg.norm(points[start + 1] - points[start], axis=-1)  # [Sc]
    middle = offsets[:-1] + (num_points - 1) // 2  # [M]
    direction = points[middle + 1] - points[middle]  # [M, 2]
    store = data[LANE]
    store.num_nodes = raw.num_lanes
    store.id = torch.from_numpy(np.asarray(raw.lane_ids, dtype=np.int64).copy())
    store.position = torch.from_numpy(points[middle].astype(np.float32).reshape(-1, 2))
    store.heading = torch.from_numpy(np.arctan2(direction[:, 1], direction[:, 0]).astype(np.float32))
    store.length = torch.from_numpy(
        np.bincount(lane_of_segment, weights=segment_length, minlength=raw.num_lanes).astype(np.float32)
    )
    for name in ("type", "is_intersection", "turn_direction", "traffic_control"):
        store[name] = torch.from_numpy(np.asarray(getattr(raw, f"lane_{name}"), dtype=np.int64).copy())
    store.visible_mask = torch.ones(raw.num_lanes, dtype=torch.bool)
    for relation in LANE_RELATIONS:
        data[LANE, relation, LANE].edge_index = _edges(getattr(raw, f"lane_{relation}"))


def _add_lane_pieces(data: ScenarioData, raw: RawScenario, origin: np.ndarray) -> None:
    points = raw.polyline_points - origin  # [K, 2]
    start, polyline = _segments(np.asarray(raw.polyline_offsets, dtype=np.int64))  # [S], [S]
    begin, end = points[start].reshape(-1, 2), points[start + 1].reshape(-1, 2)  # [S, 2], [S, 2]
    delta = end - begin  # [S, 2]
    store = data[LANE_PIECE]
    store.num_nodes = len(start)
    store.position = torch.from_numpy(((begin + end) / 2).astype(np.float32))
    store.heading = torch.from_numpy(np.arctan2(delta[:, 1], delta[:, 0]).astype(np.float32))
    store.length = torch.from_numpy(np.linalg.norm(delta, axis=-1).astype(np.float32))
    store.side = torch.from_numpy(np.asarray(raw.polyline_side, dtype=np.int64)[polyline])
    lane = np.asarray(raw.polyline_lane, dtype=np.int64)[polyline]  # [S]
    data[PIECE_TO_LANE].edge_index = _edges(np.stack([np.arange(len(start), dtype=np.int64), lane]))


def build_graph(raw: RawScenario) -> ScenarioData:
    """Turn a :class:`RawScenario` into the package's :class:`ScenarioData` layout.

    Deterministic: the same record always gives the same graph (agents and lanes keep the reader's
    order; agents never visible in the history are dropped).

    Raises:
        ValueError: the record is inconsistent (:meth:`RawScenario.validate`) or a lane centerline
            has fewer than two points; the message names the scenario and its files.
    """
    raw.validate()
    origin = _origin(raw)  # [2]
    data = ScenarioData()
    data.dataset = raw.dataset
    data.split = raw.split
    data.scenario_id = raw.scenario_id
    data.city = raw.city
    data.case_id = int(raw.case_id)
    data.origin = torch.from_numpy(origin.astype(np.float64).reshape(1, 2))
    data.num_historical_steps = int(raw.num_historical_steps)
    data.num_future_steps = int(raw.num_future_steps)
    data.timestamps = torch.from_numpy(_relative_timestamps(raw).astype(np.float32).reshape(1, -1))
    _add_agents(data, raw, origin)
    _add_lanes(data, raw, origin)
    _add_lane_pieces(data, raw, origin)
    return data


_PLAIN = (torch.Tensor, int, float, str, bool)


def _check_plain(where: str, value: Any) -> None:
    if isinstance(value, list):
        for item in value:
            _check_plain(where, item)
    elif not isinstance(value, _PLAIN):
        raise TypeError(
            f"{where} is a {type(value).__name__}; a cached graph holds only tensors, numbers, strings and lists"
        )


def graph_to_dict(data: HeteroData) -> dict[Any, Any]:
    """A plain dict of the graph, loadable with ``torch.load(weights_only=True)``.

    Graph-level attributes are top-level keys; each node type is a ``str`` key and each edge type a
    ``tuple[str, str, str]`` key, holding a dict of that store's attributes (tensors, ints, strings,
    lists of strings). :func:`graph_from_dict` inverts it.

    Raises:
        TypeError: an attribute is of a type that ``weights_only`` loading would refuse.
    """
    out: dict[Any, Any] = dict(data._global_store.to_dict())
    for key, store in list(data._node_store_dict.items()) + list(data._edge_store_dict.items()):
        out[key] = dict(store.to_dict())
    for key, value in out.items():
        for name, item in value.items() if isinstance(value, dict) else [(None, value)]:
            _check_plain(f"attribute {key!r}" + (f"[{name!r}]" if name else ""), item)
    return out


def graph_from_dict(mapping: dict[Any, Any]) -> ScenarioData:
    """Rebuild a :class:`ScenarioData` from :func:`graph_to_dict`'s output."""
    data = ScenarioData()
    for key, value in mapping.items():
        if isinstance(value, dict):
            data[key].update(value)
        else:
            data[key] = value
    return data
