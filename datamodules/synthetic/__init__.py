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

from datamodules.synthetic.av2 import (
    CITIES,
    SCHEMA,
    WorldFrame,
    map_archive,
    scenario_seed,
    scenario_table,
    write_synthetic_av2_scenario,
    write_synthetic_av2_split,
)
from datamodules.synthetic.road import (
    LANE_WIDTH,
    MAX_SEGMENT_LENGTH,
    Lane,
    RoadNetwork,
    Route,
    make_road_network,
    make_route,
)
from datamodules.synthetic.traffic import (
    DT,
    HEADING_NOISE,
    MAX_ACCELERATION,
    MAX_DECELERATION,
    MAX_SPEED,
    NUM_FUTURE_STEPS,
    NUM_HISTORICAL_STEPS,
    NUM_STEPS,
    POSITION_NOISE,
    TRACKING_DRIFT,
    VELOCITY_NOISE,
    Scene,
    Track,
    generate_scene,
    simulate_scene,
)

__all__ = [
    "CITIES",
    "DT",
    "HEADING_NOISE",
    "LANE_WIDTH",
    "MAX_ACCELERATION",
    "MAX_DECELERATION",
    "MAX_SEGMENT_LENGTH",
    "MAX_SPEED",
    "NUM_FUTURE_STEPS",
    "NUM_HISTORICAL_STEPS",
    "NUM_STEPS",
    "POSITION_NOISE",
    "SCHEMA",
    "TRACKING_DRIFT",
    "VELOCITY_NOISE",
    "Lane",
    "RoadNetwork",
    "Route",
    "Scene",
    "Track",
    "WorldFrame",
    "generate_scene",
    "make_road_network",
    "make_route",
    "map_archive",
    "scenario_seed",
    "scenario_table",
    "simulate_scene",
    "write_synthetic_av2_scenario",
    "write_synthetic_av2_split",
]
