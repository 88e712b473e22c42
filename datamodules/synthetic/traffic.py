"""The synthetic traffic: drivers, cyclists and pedestrians moving through a road network, as measured tracks.

:func:`simulate_scene` runs the intelligent driver model along lane routes (car following, curve
speeds, red lights, lane changes, pedestrians) and adds tracker-like noise; :func:`generate_scene`
draws a network and a scene from a seed (see :mod:`datamodules.synthetic`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datamodules.synthetic.road import (
    LANE_WIDTH,
    STEP,
    RoadNetwork,
    Route,
    arc_length,
    left_normal,
    make_road_network,
    make_route,
    resample,
    tangent,
)

NUM_HISTORICAL_STEPS = 50
NUM_FUTURE_STEPS = 60
NUM_STEPS = NUM_HISTORICAL_STEPS + NUM_FUTURE_STEPS
DT = 0.1  # seconds per step
MAX_SPEED = 15.0  # m/s, the highest desired vehicle speed
MAX_ACCELERATION = 2.2  # m/s^2, the highest IDM acceleration of a driver
MAX_DECELERATION = 6.0  # m/s^2, emergency braking
POSITION_NOISE = 0.01  # metres: standard deviation of the white position noise
TRACKING_DRIFT = 0.05  # metres: standard deviation of the slowly varying tracking error
HEADING_NOISE = 0.015  # radians
VELOCITY_NOISE = 0.05  # m/s per component
_WARMUP_STEPS = 30  # simulated before step 0 so that the first observed states are settled
_VEHICLE_LENGTH = 4.6
_CYCLIST_LENGTH = 1.8


@dataclass
class Track:
    """One simulated agent over the ``NUM_STEPS`` steps (world or local frame)."""

    object_type: str
    position: np.ndarray  # [T, 2]
    heading: np.ndarray  # [T]
    velocity: np.ndarray  # [T, 2]
    visible: np.ndarray  # [T] bool
    category: int = 1
    track_id: str = ""


@dataclass
class _Driver:
    route: Route
    object_type: str
    length: float
    speed: float  # desired speed
    max_accel: float
    comfort_decel: float
    headway: float
    lateral_accel: float
    spawn_step: int  # simulation step (0 = first warm-up step) when it enters
    s: float
    v: float


def _signal_green(
    step: np.ndarray, arm: np.ndarray, order: np.ndarray, green: float, clearance: float, offset: float
) -> np.ndarray:
    """Whether the signal of ``arm`` is green at simulation ``step`` (one phase per arm, in ``order``)."""
    period = green + clearance
    tau = (step * DT + offset) % (len(order) * period)
    phase = (tau // period).astype(np.int64)
    return (order[phase] == arm) & (tau % period < green)


def _idm_accel(
    v: np.ndarray, desired: np.ndarray, gap: np.ndarray, closing: np.ndarray, drivers: list[_Driver]
) -> np.ndarray:
    """Intelligent driver model acceleration ``[N]``."""
    a = np.array([d.max_accel for d in drivers])
    b = np.array([d.comfort_decel for d in drivers])
    headway = np.array([d.headway for d in drivers])
    wanted = 2.0 + np.maximum(0.0, v * headway + v * closing / (2 * np.sqrt(a * b)))  # [N]
    return a * (1 - (v / np.maximum(desired, 0.1)) ** 4 - (wanted / np.maximum(gap, 0.1)) ** 2)


def _simulate_drivers(
    drivers: list[_Driver], walkers: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the drivers, yielding to the pedestrians ``walkers`` [P, S, 2] on their path.

    Returns arc length ``s``, speed ``v`` and activity, each ``[N, NUM_STEPS]`` (warm-up dropped).
    """
    n, steps = len(drivers), _WARMUP_STEPS + NUM_STEPS
    lookahead = 140  # samples: 70 m
    longest = max(len(d.route.points) for d in drivers) + lookahead + 1
    points = np.full((n, longest, 2), 1e6)
    heading = np.zeros((n, longest))
    curve_speed = np.full((n, longest), MAX_SPEED)
    for i, d in enumerate(drivers):
        count = len(d.route.points)
        points[i, :count], heading[i, :count] = d.route.points, d.route.heading
        curve_speed[i, :count] = np.sqrt(d.lateral_accel / np.maximum(np.abs(d.route.curvature), 1e-4))
    lengths = np.array([d.length for d in drivers])
    route_end = np.array([d.route.length for d in drivers])
    stop_s = np.array([d.route.stop_s for d in drivers])
    stop_arm = np.array([d.route.stop_arm for d in drivers])
    spawn = np.array([d.spawn_step for d in drivers])
    cruise = np.array([d.speed for d in drivers]) * (1 + 0.04 * np.sin(rng.uniform(0, 2 * np.pi, n)))
    s = np.array([d.s for d in drivers])
    v = np.array([d.v for d in drivers])
    accel = np.zeros(n)
    comfort = np.array([d.comfort_decel for d in drivers])
    order, green, clearance = rng.permutation(4), rng.uniform(6.0, 9.0), 2.0
    offset = rng.uniform(0.0, 4 * (green + clearance))
    going = np.zeros(n, dtype=bool)  # committed to cross on amber / red
    out_s, out_v, out_active = np.zeros((n, steps)), np.zeros((n, steps)), np.zeros((n, steps), dtype=bool)
    active = np.zeros(n, dtype=bool)
    window = np.arange(lookahead)
    rows = np.arange(n)
    for step in range(steps):
        index = np.clip(np.round(s / STEP).astype(np.int64), 0, longest - lookahead - 1)
        position = points[rows, index]  # [N, 2]
        direction = heading[rows, index]  # [N]
        entering = (~active) & (spawn == step) & (s < route_end)
        for i in np.flatnonzero(entering):  # enter only where nobody stands
            others = active & (rows != i)
            if others.any() and np.min(np.linalg.norm(position[others] - position[i], axis=1)) < max(12.0, 3.0 * v[i]):
                spawn[i] += 5
            else:
                active[i] = True
        ahead = index[:, None] + window  # [N, W]
        path = points[rows[:, None], ahead[:, ::2]]  # [N, W / 2, 2]: every metre
        dx = path[:, :, None, 0] - position[None, None, :, 0]  # [N, W / 2, N]
        dy = path[:, :, None, 1] - position[None, None, :, 1]  # [N, W / 2, N]
        squared = dx * dx + dy * dy  # [N, W / 2, N]
        nearest = np.argmin(squared, axis=1)  # [N, N]: path sample closest to each other agent
        closest = squared[rows[:, None], nearest, rows[None, :]]  # [N, N]
        path_heading = heading[rows[:, None], index[:, None] + 2 * nearest]  # [N, N]
        aligned = np.cos(direction[None, :] - path_heading) > 0.5  # [N, N]
        blocking = (
            active[None, :] & active[:, None] & (closest < 2.2**2) & aligned & (nearest > 0) & ~np.eye(n, dtype=bool)
        )
        gap = np.where(blocking, nearest * 2 * STEP - (lengths[:, None] + lengths[None, :]) / 2, np.inf)  # [N, N]
        leader = np.argmin(gap, axis=1)
        free_gap = gap[rows, leader]
        closing = np.where(np.isfinite(free_gap), v - v[leader], 0.0)
        if len(walkers):  # a pedestrian within 2 m of the path ahead, now or in 1.5 s, is a standing obstacle
            soon = walkers[:, [step, min(step + 15, walkers.shape[1] - 1)]].reshape(-1, 2)  # [2 P, 2]
            dx, dy = path[:, :, None, 0] - soon[:, 0], path[:, :, None, 1] - soon[:, 1]  # [N, W / 2, 2 P]
            squared = dx * dx + dy * dy  # [N, W / 2, 2 P]
            near = squared.min(axis=2) < 2.0**2  # [N, W / 2]
            first = np.argmax(near, axis=1)  # [N]
            walker_gap = np.where(near.any(axis=1), first * 2 * STEP - lengths / 2 - 1.0, np.inf)
            closing = np.where(walker_gap < free_gap, v, closing)
            free_gap = np.minimum(free_gap, walker_gap)
        wanted = _idm_accel(v, cruise, free_gap, closing, drivers)  # [N]
        # red light: brake at the constant deceleration that stops the front 1 m before the line,
        # once it exceeds half the comfortable deceleration; cross when that would be too hard
        red = ~_signal_green(np.full(n, step), stop_arm, order, green, clearance, offset) & (stop_arm >= 0)
        to_line = stop_s - s - lengths / 2 - 1.0
        stop_decel = v**2 / (2 * np.maximum(to_line + 0.3, 0.05))  # [N]
        going = np.where(red, going | (stop_decel > 3.5) | (to_line < -0.5), False)
        braking = red & ~going & (stop_decel > 0.5 * comfort)
        wanted = np.where(braking, np.minimum(wanted, -stop_decel), wanted)
        limit = curve_speed[rows[:, None], ahead]  # [N, W]
        needed = (limit**2 - v[:, None] ** 2) / (2 * (window * STEP + 3.0))  # [N, W]
        wanted = np.minimum(wanted, np.min(needed, axis=1) * 1.5)
        wanted = np.clip(wanted, -MAX_DECELERATION, None)
        accel = accel + np.clip(wanted - accel, -0.8, 0.5)  # bounded jerk
        accel = np.where(active, accel, 0.0)
        v_next = np.clip(v + accel * DT, 0.0, MAX_SPEED)
        accel = np.where(active, (v_next - v) / DT, 0.0)
        s = np.where(active, s + (v + v_next) / 2 * DT, s)
        v = np.where(active, v_next, v)
        active &= s < route_end - 0.5
        out_s[:, step], out_v[:, step], out_active[:, step] = s, v, active
    return out_s[:, _WARMUP_STEPS:], out_v[:, _WARMUP_STEPS:], out_active[:, _WARMUP_STEPS:]


def _along(route: Route, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``[..., 2]`` and headings ``[...]`` at arc lengths ``s`` of a route (linear interpolation)."""
    u = np.clip(s / STEP, 0.0, len(route.points) - 1.0)
    i = np.minimum(np.floor(u).astype(np.int64), len(route.points) - 2)
    w = (u - i)[..., None]
    position = (1 - w) * route.points[i] + w * route.points[i + 1]
    heading = (1 - w[..., 0]) * route.heading[i] + w[..., 0] * route.heading[i + 1]
    return position, heading


def _driver(
    network: RoadNetwork,
    rng: np.random.Generator,
    lane_id: int,
    *,
    kind: str,
    spawn_step: int,
    start: float | None = None,
) -> _Driver:
    cyclist = kind == "cyclist"
    route = make_route(network, lane_id, rng, lane_change=not cyclist and rng.random() < 0.35)
    speed = rng.uniform(3.0, 6.5) if cyclist else rng.uniform(8.0, MAX_SPEED - 0.5)
    lane_length = float(arc_length(network.lanes[lane_id].centerline)[-1])
    return _Driver(
        route=route,
        object_type=kind,
        length=_CYCLIST_LENGTH if cyclist else _VEHICLE_LENGTH,
        speed=speed,
        max_accel=rng.uniform(0.8, 1.5) if cyclist else rng.uniform(1.0, MAX_ACCELERATION),
        comfort_decel=rng.uniform(1.5, 3.0),
        headway=rng.uniform(1.0, 1.8),
        lateral_accel=rng.uniform(1.5, 2.5),
        spawn_step=spawn_step,
        s=rng.uniform(0.0, lane_length) if start is None else start,
        v=speed * rng.uniform(0.3, 1.0),
    )


def _count(rng: np.random.Generator, low: int, high: int, traffic: float) -> int:
    """A random count in ``[low, high)`` scaled by ``traffic`` (at least ``low`` scaled, rounded)."""
    return round(int(rng.integers(low, high)) * traffic)


def _drivers(network: RoadNetwork, rng: np.random.Generator, traffic: float) -> list[_Driver]:
    """The AV first, then vehicles on the roads, vehicles entering later, and cyclists."""
    entries = network.entry_lanes()
    arm_lanes = sorted(i for i, lane in network.lanes.items() if lane.arm >= 0)
    outer = [i for i in arm_lanes if network.lanes[i].right_neighbor is None]
    av = _driver(network, rng, int(rng.choice(entries)), kind="vehicle", spawn_step=0, start=rng.uniform(0.0, 8.0))
    av.speed = rng.uniform(7.0, 10.0)
    drivers, starts = [av], [av.route.points[0]]
    for _ in range(max(1, _count(rng, 9, 17, traffic))):
        lane_id = int(
            rng.choice([i for i in arm_lanes if network.lanes[i].inbound] if rng.random() < 0.7 else arm_lanes)
        )
        driver = _driver(network, rng, lane_id, kind="vehicle", spawn_step=0)
        position, _ = _along(driver.route, np.array(driver.s))
        if min(np.linalg.norm(position - other) for other in starts) < 12.0:
            continue
        drivers.append(driver)
        starts.append(position)
    for _ in range(_count(rng, 2, 6, traffic)):
        spawn = int(rng.integers(1, _WARMUP_STEPS + NUM_STEPS - 20))
        drivers.append(_driver(network, rng, int(rng.choice(entries)), kind="vehicle", spawn_step=spawn, start=0.0))
    for _ in range(_count(rng, 0, 3, traffic)):
        drivers.append(_driver(network, rng, int(rng.choice(outer)), kind="cyclist", spawn_step=0))
    return drivers


def _pedestrian(network: RoadNetwork, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pedestrian's positions ``[S, 2]``, headings ``[S]`` and velocities ``[S, 2]`` (noise-free)
    over the ``S`` simulated steps (warm-up included)."""
    arm = int(rng.integers(0, 4))
    half = int(network.arm_lanes[arm]) * LANE_WIDTH + 2.5
    reference = network.arm_reference[arm]
    side = rng.choice([-1.0, 1.0])
    sidewalk = reference + side * half * left_normal(tangent(reference))  # [P, 2] outwards
    if rng.random() < 0.5:  # cross the arm at its crosswalk, then walk on along the sidewalk
        edge1, edge2 = network.crossings[arm]
        middle = (edge1 + edge2) / 2  # [2, 2]: the crosswalk's centre line, across the road
        across = middle if side < 0 else middle[::-1]
        path = np.concatenate([across, sidewalk[::-1][-int(rng.integers(10, 40)) :][::-1]])
    else:
        path = sidewalk[int(rng.integers(0, len(sidewalk) // 2)) :]
        path = path if rng.random() < 0.5 else path[::-1]
    path = resample(path)
    heading = np.unwrap(tangent(path))
    times = (np.arange(_WARMUP_STEPS + NUM_STEPS) - _WARMUP_STEPS) * DT
    walking = rng.uniform(0.9, 1.6) if rng.random() < 0.85 else 0.0
    start = rng.uniform(-3.0, 8.0)
    ramp = np.clip((times - start) / 1.5, 0.0, 1.0)  # [T]
    speed = walking * ramp * (1 + 0.08 * np.sin(2 * np.pi * times / rng.uniform(3.0, 6.0) + rng.uniform(0, 2 * np.pi)))
    s = np.minimum(np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * DT)]), (len(path) - 1) * STEP)
    route = Route(path, heading, np.zeros(len(path)), np.inf, -1)
    position, direction = _along(route, s)
    speed = np.gradient(s, DT)
    if walking == 0.0:
        direction = np.full(len(times), rng.uniform(-np.pi, np.pi))
    velocity = speed[:, None] * np.stack([np.cos(direction), np.sin(direction)], axis=-1)
    return position, direction, velocity


def _measure(
    rng: np.random.Generator, position: np.ndarray, heading: np.ndarray, velocity: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Add tracking error and noise to true states ``[T, 2]``, ``[T]``, ``[T, 2]``."""
    rho = 0.95
    drift = np.zeros_like(position)
    drift[0] = rng.normal(0.0, TRACKING_DRIFT, 2)
    shocks = rng.normal(0.0, TRACKING_DRIFT * np.sqrt(1 - rho**2), position.shape)
    for t in range(1, len(position)):
        drift[t] = rho * drift[t - 1] + shocks[t]
    position = position + drift + rng.normal(0.0, POSITION_NOISE, position.shape)
    heading = np.arctan2(np.sin(heading), np.cos(heading)) + rng.normal(0.0, HEADING_NOISE, heading.shape)
    velocity = velocity + rng.normal(0.0, VELOCITY_NOISE, velocity.shape)
    return position, np.arctan2(np.sin(heading), np.cos(heading)), velocity


@dataclass
class Scene:
    """A generated scenario in the local frame (see :func:`generate_scene`)."""

    network: RoadNetwork
    tracks: list[Track]  # the AV first; tracks with no visible step are left out
    focal_index: int
    true_tracks: list[Track]  # the same agents without measurement noise


def _focal_weight(track: Track) -> float:
    """How far the future leaves a constant-velocity extrapolation from the current step (noise-free)."""
    current = NUM_HISTORICAL_STEPS - 1
    horizon = (NUM_STEPS - 1 - current) * DT
    extrapolated = track.position[current] + horizon * track.velocity[current]
    return float(np.linalg.norm(track.position[-1] - extrapolated))


def simulate_scene(network: RoadNetwork, rng: np.random.Generator, traffic: float = 1.0) -> Scene | None:
    """Simulate agents on ``network``; ``None`` when no vehicle qualifies as the focal track.

    ``traffic`` scales the numbers of vehicles, cyclists and pedestrians (1: about 10-25 agents).
    """
    drivers = _drivers(network, rng, traffic)
    walkers = [_pedestrian(network, rng) for _ in range(_count(rng, 2, 6, traffic))]
    s, v, active = _simulate_drivers(
        drivers, np.array([w[0] for w in walkers]).reshape(-1, _WARMUP_STEPS + NUM_STEPS, 2), rng
    )
    true_tracks = []
    for i, driver in enumerate(drivers):
        position, heading = _along(driver.route, s[i])
        velocity = v[i][:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        true_tracks.append(Track(driver.object_type, position, heading, velocity, active[i].copy()))
    for position, heading, velocity in walkers:
        observed = slice(_WARMUP_STEPS, None)
        true_tracks.append(
            Track(
                "pedestrian", position[observed], heading[observed], velocity[observed], np.ones(NUM_STEPS, dtype=bool)
            )
        )
    true_tracks = [track for track in true_tracks if track.visible.any()]
    if not true_tracks[0].visible.all():
        return None
    eligible = [i for i, t in enumerate(true_tracks) if i > 0 and t.object_type == "vehicle" and t.visible.all()]
    if not eligible:
        return None
    weights = np.array([1.0 + _focal_weight(true_tracks[i]) for i in eligible])
    focal = int(rng.choice(eligible, p=weights / weights.sum()))
    others = [i for i in eligible if i != focal]
    scored = (
        set(rng.choice(others, size=min(len(others), int(rng.integers(1, 5))), replace=False).tolist())
        if others
        else set()
    )
    first_id = int(rng.integers(10_000, 900_000))
    tracks = []
    for i, true in enumerate(true_tracks):
        if i == 0:
            category, track_id = 1, "AV"
        else:
            category = 3 if i == focal else 2 if i in scored else 1 if true.visible.sum() >= 60 else 0
            track_id = str(first_id + 7 * i)
        true.category, true.track_id = category, track_id
        position, heading, velocity = _measure(rng, true.position, true.heading, true.velocity)
        tracks.append(Track(true.object_type, position, heading, velocity, true.visible, category, track_id))
    return Scene(network, tracks, focal, true_tracks)


def generate_scene(seed: int | np.random.SeedSequence, traffic: float = 1.0) -> Scene:
    """A scene (road network + agents) in the local frame, deterministic from ``seed``."""
    rng = np.random.default_rng(seed)
    for _ in range(100):
        scene = simulate_scene(make_road_network(rng), rng, traffic)
        if scene is not None:
            return scene
    raise RuntimeError(f"no scene with a focal vehicle after 100 attempts (seed {seed})")
