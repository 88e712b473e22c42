"""The dataset-neutral scenario record that every reader produces.

Each dataset reader (Argoverse 2, Argoverse 1, INTERACTION) turns its raw files into one
:class:`RawScenario`: plain numpy arrays in **world coordinates** (float64), nothing model-specific.
One shared builder (:mod:`datamodules.graph`) then turns any ``RawScenario`` into the package's
``HeteroData`` layout. So there is exactly one feature/edge pipeline, and a reader's only job is to
read its format faithfully.

Conventions
-----------
* ``T = num_historical_steps + num_future_steps``; step ``num_historical_steps - 1`` is the current
  (last observed) step. Test splits have no future: their future steps are simply not visible.
* Missing values are **marked, never invented**: unknown floats are ``nan``, unknown categorical
  attributes are ``-1`` (see :data:`UNKNOWN`).
* Polylines are stored flat: polyline ``i`` is ``points[offsets[i]:offsets[i + 1]]``.
* Lane connectivity is given by **row index** into the lane arrays (not by raw lane id); readers drop
  references to lanes that are not in the scenario.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

UNKNOWN = -1

AGENT_TYPES: tuple[str, ...] = (
    "vehicle",
    "pedestrian",
    "motorcyclist",
    "cyclist",
    "bus",
    "static",
    "background",
    "construction",
    "riderless_bicycle",
    "pedestrian_or_bicycle",
    "unknown",
)
"""Agent type vocabulary (the Argoverse 2 types, plus INTERACTION's ``pedestrian/bicycle``)."""

AGENT_CATEGORIES: tuple[str, ...] = ("track_fragment", "unscored", "scored", "focal")
"""Argoverse 2 track categories; the other datasets are mapped onto them (see each reader)."""

LANE_TYPES: tuple[str, ...] = ("vehicle", "bike", "bus", "pedestrian", "unknown")
TURN_DIRECTIONS: tuple[str, ...] = ("none", "left", "right")
POLYLINE_SIDES: tuple[str, ...] = ("left", "center", "right")


@dataclass
class RawScenario:
    """One scenario as read from disk, in world coordinates.

    Shapes: ``N`` agents, ``T`` steps, ``M`` lanes, ``P`` lane polylines (pieces).
    """

    dataset: str  # "av2" | "argoverse1" | "interaction"
    split: str  # "train" | "val" | "test" (or a user-defined split name)
    scenario_id: str
    city: str  # city (AV1/AV2) or location name (INTERACTION)
    num_historical_steps: int
    num_future_steps: int
    timestamps: np.ndarray  # [T] float64 seconds (nan where a step has no timestamp, e.g. test future)

    # --- agents -----------------------------------------------------------------------------
    agent_track_ids: list[str]  # [N] the raw track ids, as written in the files
    agent_ids: np.ndarray  # [N] int64 numeric id (see the reader for the mapping)
    agent_position: np.ndarray  # [N, T, 2] float64, nan where not visible
    agent_heading: np.ndarray  # [N, T] float64 radians, nan where not visible / unknown
    agent_velocity: np.ndarray  # [N, T, 2] float64 m/s, nan where not visible / unknown
    agent_visible: np.ndarray  # [N, T] bool
    agent_type: np.ndarray  # [N] int64 index into AGENT_TYPES
    agent_category: np.ndarray  # [N] int64 index into AGENT_CATEGORIES
    agent_length: np.ndarray  # [N] float64 metres, nan where unknown
    agent_width: np.ndarray  # [N] float64 metres, nan where unknown
    focal_index: int  # row of the focal agent (AV2 focal track, AV1 AGENT); -1 where there is none
    av_index: int  # row of the autonomous/ego vehicle (AV2 "AV", AV1 "AV", INTERACTION interesting_agent); -1 if none
    agent_scored: np.ndarray  # [N] bool: agents the benchmark scores (AV2 scored+focal, AV1 AGENT,
    #                            INTERACTION track_to_predict in test, every car in train/val)

    # --- lanes ------------------------------------------------------------------------------
    lane_ids: np.ndarray  # [M] int64 raw lane ids
    lane_centerline_offsets: np.ndarray  # [M + 1] int64
    lane_centerline_points: np.ndarray  # [sum, 2] float64, in driving direction
    lane_type: np.ndarray  # [M] int64 index into LANE_TYPES (UNKNOWN allowed)
    lane_is_intersection: np.ndarray  # [M] int64: 1 / 0 / UNKNOWN
    lane_turn_direction: np.ndarray  # [M] int64 index into TURN_DIRECTIONS, or UNKNOWN
    lane_traffic_control: np.ndarray  # [M] int64: 1 / 0 / UNKNOWN
    # lane pieces: boundaries and/or centerlines, each a polyline attached to one lane
    polyline_offsets: np.ndarray  # [P + 1] int64
    polyline_points: np.ndarray  # [sum, 2] float64
    polyline_lane: np.ndarray  # [P] int64 row of the lane this polyline belongs to
    polyline_side: np.ndarray  # [P] int64 index into POLYLINE_SIDES
    # lane -> lane relations, as [2, E] int64 (row 0: source lane row, row 1: target lane row);
    # "left" means the source is the left neighbour of the target, and so on.
    lane_left: np.ndarray
    lane_right: np.ndarray
    lane_predecessor: np.ndarray  # source is a predecessor of target
    lane_successor: np.ndarray  # source is a successor of target

    case_id: int = -1  # INTERACTION case id (-1 elsewhere)
    source_files: tuple[str, ...] = ()  # the raw files this scenario was read from (for error messages)
    extras: dict[str, object] = field(default_factory=dict)  # reader-specific, documented per reader

    @property
    def num_agents(self) -> int:
        return len(self.agent_track_ids)

    @property
    def num_lanes(self) -> int:
        return int(len(self.lane_ids))

    @property
    def num_steps(self) -> int:
        return self.num_historical_steps + self.num_future_steps

    def validate(self) -> None:
        """Check shapes and dtypes; raise ``ValueError`` naming the scenario and the field."""
        n, t, m = self.num_agents, self.num_steps, self.num_lanes
        p = len(self.polyline_offsets) - 1
        expected: dict[str, tuple[int, ...]] = {
            "timestamps": (t,),
            "agent_ids": (n,),
            "agent_position": (n, t, 2),
            "agent_heading": (n, t),
            "agent_velocity": (n, t, 2),
            "agent_visible": (n, t),
            "agent_type": (n,),
            "agent_category": (n,),
            "agent_length": (n,),
            "agent_width": (n,),
            "agent_scored": (n,),
            "lane_centerline_offsets": (m + 1,),
            "lane_type": (m,),
            "lane_is_intersection": (m,),
            "lane_turn_direction": (m,),
            "lane_traffic_control": (m,),
            "polyline_lane": (p,),
            "polyline_side": (p,),
        }
        where = f"{self.dataset} scenario {self.scenario_id!r} ({', '.join(self.source_files) or 'no file'})"
        for name, shape in expected.items():
            actual = tuple(np.shape(getattr(self, name)))
            if actual != shape:
                raise ValueError(f"{where}: field {name} has shape {actual}, expected {shape}")
        for name in ("lane_left", "lane_right", "lane_predecessor", "lane_successor"):
            edges = np.asarray(getattr(self, name))
            if edges.ndim != 2 or edges.shape[0] != 2:
                raise ValueError(f"{where}: field {name} must be [2, E], got {edges.shape}")
            if edges.size and (edges.min() < 0 or edges.max() >= m):
                raise ValueError(f"{where}: field {name} points outside the {m} lanes")
        if p and (self.polyline_lane.min() < 0 or self.polyline_lane.max() >= m):
            raise ValueError(f"{where}: polyline_lane points outside the {m} lanes")
        for name in ("lane_centerline", "polyline"):
            offsets = getattr(self, f"{name}_offsets")
            points = getattr(self, f"{name}_points")
            if offsets[0] != 0 or offsets[-1] != len(points) or np.any(np.diff(offsets) < 0):
                raise ValueError(f"{where}: {name}_offsets do not index {name}_points")
        visible_position = self.agent_position[self.agent_visible]
        if not np.all(np.isfinite(visible_position)):
            raise ValueError(f"{where}: an agent has a non-finite position at a visible step")
        for index_name in ("focal_index", "av_index"):
            index = getattr(self, index_name)
            if not -1 <= index < n:
                raise ValueError(f"{where}: {index_name}={index} outside the {n} agents")
