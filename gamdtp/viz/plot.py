"""Bird's-eye plots of one :class:`~datamodules.graph.ScenarioData` scene and its predictions.

:func:`plot_scenario` draws, on one matplotlib ``Axes``:

* the map: every lane polyline rebuilt from its ``lane_piece`` segments (boundaries as thin grey
  lines, centerlines dashed; lanes hidden by lane occlusion fainter), and the surface of every lane
  with a left and a right boundary shaded light grey;
* every agent's observed history (thin lines through its visible steps, a marker at the current
  step: an oriented box where length, width and heading are known, a heading arrow where only the
  heading is, a dot otherwise);
* the ground-truth future of the focal / scored / AV agents (black dashed, where visible);
* the ``K`` predicted modes of the predicted agents, above the agents' boxes (so that a short or
  standing prediction stays visible), opacity and drawing order by probability. **Joint**
  predictions (INTERACTION: mode ``k`` of every agent is one joint future of the scene) get one
  colour per joint mode, the same for every agent, and the legend gives each joint mode's
  probability (the mean of its agents' probabilities, the rule the submission ranks the joint modes
  by); marginal predictions (Argoverse) are orange for the focal agent, purple for the others, with
  the focal agent's mode probabilities written at the mode ends (``p=0.42``);
* a legend, a scale bar in metres and equal axis scales.

``frame="world"`` plots world coordinates (``origin`` added back, axes in metres);
``frame="agent"`` moves the origin to one agent's current position and rotates the scene so that
its current heading points right (+x).

matplotlib is optional (``pip install 'gamdtp[viz]'``); it is imported on the first call.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from torch import Tensor
from torch_geometric.data import Batch, HeteroData

from datamodules._optional import require
from datamodules.scenario import POLYLINE_SIDES
from gamdtp.prediction import Predictions

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

Frame = Literal["world", "agent"]
PredictionInput = Predictions | tuple[Tensor, Tensor] | None

FOCAL_COLOR = "#d62728"
SCORED_COLOR = "#1f77b4"
AV_COLOR = "#2ca02c"
OTHER_COLOR = "#8c8c8c"
TRUTH_COLOR = "#111111"
FOCAL_MODE_COLOR = "#ff7f0e"
MODE_COLOR = "#9467bd"
"""Predicted marginal modes: orange for the focal agent, purple for every other predicted agent
(distinct from the history colours, so a one-mode prediction never reads as history)."""
JOINT_MODE_COLORS: tuple[str, ...] = (
    "#9467bd",
    "#ff7f0e",
    "#17becf",
    "#e377c2",
    "#8c564b",
    "#bcbd22",
    "#c5b0d5",
    "#ffbb78",
    "#9edae5",
    "#f7b6d2",
)
"""One colour per joint mode ``k`` (cycled past ten), none of them a history or ground-truth colour."""
BOX_Z = 8.0
"""Drawing order: agent boxes and markers at ``BOX_Z``; the predicted modes above them (``MODE_Z + p``
for a mode of probability ``p``), the ground truth above the modes, the probability labels on top."""
MODE_Z = 9.0
TRUTH_Z = 10.5
LABEL_Z = 11.0
LANE_COLOR = "#9a9a9a"
CENTERLINE_COLOR = "#c4c4c4"
SURFACE_COLOR = "#efefef"
MIN_HALF_WIDTH = 25.0
"""Metres: the default window is at least 50 m wide and high."""
MAX_ASPECT = 2.0
"""The default window is at most twice as wide as high (or high as wide)."""
MIN_ALPHA = 0.2
"""Opacity of a mode with probability 0; the most likely mode of each agent is opaque."""

_LEFT, _CENTER, _RIGHT = (POLYLINE_SIDES.index(side) for side in ("left", "center", "right"))
_PURPOSE = "gamdtp.viz (plotting scenes)"


def _matplotlib() -> Any:
    return require("matplotlib.pyplot", _PURPOSE)


@dataclass(frozen=True)
class _View:
    """Maps origin-relative points to the plotted frame."""

    shift: np.ndarray  # [2] added before rotating
    rotation: np.ndarray  # [2, 2] applied to row vectors: view = (p + shift) @ rotation
    angle: float  # radians subtracted from headings

    def points(self, xy: np.ndarray) -> np.ndarray:
        return (np.asarray(xy, dtype=np.float64) + self.shift) @ self.rotation  # [..., 2]

    def headings(self, heading: np.ndarray) -> np.ndarray:
        return np.asarray(heading, dtype=np.float64) - self.angle


def _make_view(data: HeteroData, frame: Frame, agent: int) -> _View:
    origin = data.origin.reshape(-1).double().cpu().numpy()  # [2]
    if frame == "world":
        return _View(origin, np.eye(2), 0.0)
    if frame != "agent":
        raise ValueError(f"frame must be 'world' or 'agent', got {frame!r}")
    center, angle = _anchor(data, agent)
    c, s = math.cos(angle), math.sin(angle)
    # row vector p @ [[c, -s], [s, c]] rotates p by -angle: the heading ends up along +x
    return _View(-center, np.array([[c, -s], [s, c]]), angle)


def _anchor(data: HeteroData, agent: int) -> tuple[np.ndarray, float]:
    """Origin-relative position ``[2]`` and heading of ``agent`` at its last observed historical
    step (the current step when visible); the heading falls back to the direction of its last
    observed motion, then to 0."""
    store, h = data["agent"], int(data.num_historical_steps)
    steps = store.visible_mask[agent, :h].nonzero().flatten()  # [V]
    if len(steps) == 0:
        raise ValueError(f"agent {agent} of scenario {data.scenario_id!r} is never observed in the history")
    last = int(steps[-1])
    position = store.position[agent, last].double().cpu().numpy()  # [2]
    known = store.heading_mask if "heading_mask" in store else store.visible_mask
    if bool(known[agent, last]):
        return position, float(store.heading[agent, last])
    if len(steps) >= 2:
        delta = store.position[agent, last] - store.position[agent, int(steps[-2])]  # [2]
        return position, float(torch.atan2(delta[1], delta[0]))
    return position, 0.0


def default_agent(data: HeteroData) -> int:
    """The focal agent, else the first scored agent, else the AV, else agent 0."""
    store = data["agent"]
    for mask in (store.focal_mask, store.scored_mask, store.av_mask):
        rows = mask.nonzero().flatten()
        if len(rows):
            return int(rows[0])
    if store.num_nodes == 0:
        raise ValueError(f"scenario {data.scenario_id!r} has no agents")
    return 0


def _nan_where(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    out = points.copy()
    out[~mask] = np.nan
    return out


# ---------------------------------------------------------------------------------------------
# predictions


@dataclass(frozen=True)
class _Modes:
    agents: np.ndarray  # [A] agent rows of the scene
    trajectories: np.ndarray  # [A, K, F, 2] origin-relative
    probabilities: np.ndarray  # [A, K]


def _modes(data: HeteroData, prediction: PredictionInput) -> _Modes | None:
    if prediction is None:
        return None
    store = data["agent"]
    if isinstance(prediction, Predictions):
        return _modes_from_predictions(data, prediction)
    trajectories, probabilities = prediction
    n = store.num_nodes
    if trajectories.dim() != 4 or trajectories.shape[0] != n or trajectories.shape[-1] != 2:
        raise ValueError(f"trajectories must be [N={n}, K, F, 2] (origin frame), got {tuple(trajectories.shape)}")
    if probabilities.shape != trajectories.shape[:2]:
        raise ValueError(f"probabilities must be {tuple(trajectories.shape[:2])}, got {tuple(probabilities.shape)}")
    current = int(data.num_historical_steps) - 1
    rows = ((store.focal_mask | store.scored_mask) & store.visible_mask[:, current]).nonzero().flatten()  # [A]
    return _Modes(
        rows.cpu().numpy(),
        trajectories[rows].detach().double().cpu().numpy(),
        probabilities[rows].detach().double().cpu().numpy(),
    )


def _modes_from_predictions(data: HeteroData, prediction: Predictions) -> _Modes:
    """The rows of a (possibly multi-scenario) :class:`Predictions` that belong to ``data``."""
    scenario_id, case_id = str(data.scenario_id), int(data.case_id)
    matches = [
        i
        for i, (sid, cid) in enumerate(zip(prediction.scenario_ids, prediction.case_ids))
        if str(sid) == scenario_id and int(cid) == case_id
    ]
    if not matches:
        raise ValueError(
            f"the predictions hold no scenario {scenario_id!r} (they hold {prediction.scenario_ids[:5]} ...)"
        )
    prediction = prediction.scenario(matches[0])
    track_ids = [str(t) for t in data["agent"].track_id]
    row_of = {track: row for row, track in enumerate(track_ids)}
    missing = [t for t in prediction.track_ids if t not in row_of]
    if missing:
        raise ValueError(f"scenario {scenario_id!r}: predicted tracks {missing[:5]} are not agents of the scene")
    origin = data.origin.reshape(1, 1, 1, 2).double().cpu().numpy()
    return _Modes(
        np.array([row_of[t] for t in prediction.track_ids], dtype=np.int64),
        prediction.trajectories.double().cpu().numpy() - origin,
        prediction.probabilities.double().cpu().numpy(),
    )


def joint_probabilities(probabilities: np.ndarray) -> np.ndarray:
    """The probability of each joint mode of one scene: the mean over its predicted agents.

    Args:
        probabilities: ``[A, K]`` per-agent mode probabilities (rows summing to 1).

    Returns:
        ``[K]``, summing to 1 (zeros when ``A = 0``): the confidence by which the INTERACTION
        submission ranks the joint modes.
    """
    if len(probabilities) == 0:
        return np.zeros(probabilities.shape[-1])
    return probabilities.mean(axis=0)  # [K]


def is_joint(data: HeteroData) -> bool:
    """Whether the benchmark of ``data.dataset`` predicts joint modes (:attr:`gamdtp.benchmarks.Benchmark.joint`;
    ``False`` for a dataset it does not know)."""
    from gamdtp.benchmarks import BENCHMARKS

    dataset = data.dataset
    name = str(dataset[0] if isinstance(dataset, (list, tuple)) else dataset)
    return name in BENCHMARKS and BENCHMARKS[name].joint


def mode_alphas(probabilities: np.ndarray) -> np.ndarray:
    """Opacity of each mode: ``MIN_ALPHA`` at probability 0, 1 for each agent's most likely mode.

    Args:
        probabilities: ``[A, K]``. Returns ``[A, K]``, monotone in the probability within each row.
    """
    top = np.maximum(probabilities.max(axis=-1, keepdims=True), 1e-12)  # [A, 1]
    return MIN_ALPHA + (1 - MIN_ALPHA) * np.clip(probabilities / top, 0, 1)  # [A, K]


# ---------------------------------------------------------------------------------------------
# drawing


def _lane_polylines(data: HeteroData, view: _View) -> tuple[list[np.ndarray], list[int], list[int]]:
    """Polylines (view frame) rebuilt from the lane pieces, with their side and lane."""
    pieces = data["lane_piece"]
    if pieces.num_nodes == 0:
        return [], [], []
    middle = pieces.position.double().cpu().numpy()  # [S, 2]
    half = 0.5 * pieces.length.double().cpu().numpy()  # [S]
    heading = pieces.heading.double().cpu().numpy()  # [S]
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * half[:, None]  # [S, 2]
    begin, end = view.points(middle - direction), view.points(middle + direction)  # [S, 2], [S, 2]
    side = pieces.side.cpu().numpy()  # [S]
    lane = np.full(len(side), -1, dtype=np.int64)
    edges = data["lane_piece", "to", "lane"].edge_index.cpu().numpy()  # [2, S]
    lane[edges[0]] = edges[1]
    # consecutive pieces of one polyline share an end point: chain them into one line
    joined = np.zeros(len(side), dtype=bool)
    joined[1:] = (
        (lane[1:] == lane[:-1])
        & (side[1:] == side[:-1])
        & (np.linalg.norm(begin[1:] - end[:-1], axis=-1) < 1e-2 * np.maximum(half[1:], 1.0))
    )
    starts = np.flatnonzero(~joined)
    stops = np.append(starts[1:], len(side))
    lines = [np.concatenate([begin[a : a + 1], end[a:b]]) for a, b in zip(starts, stops)]
    return lines, side[starts].tolist(), lane[starts].tolist()


def _lane_surfaces(lines: list[np.ndarray], sides: list[int], lanes: list[int]) -> list[np.ndarray]:
    """The area of every lane with exactly one left and one right boundary: the polygon along
    the left boundary and back along the right one (turned to run the same way first)."""
    boundaries: dict[int, dict[int, list[np.ndarray]]] = {}
    for line, side, lane in zip(lines, sides, lanes):
        if side != _CENTER and lane >= 0:
            boundaries.setdefault(lane, {}).setdefault(side, []).append(line)
    surfaces = []
    for by_side in boundaries.values():
        lefts, rights = by_side.get(_LEFT, []), by_side.get(_RIGHT, [])
        if len(lefts) != 1 or len(rights) != 1:
            continue
        left, right = lefts[0], rights[0]
        if np.linalg.norm(left[0] - right[0]) > np.linalg.norm(left[0] - right[-1]):
            right = right[::-1]
        surfaces.append(np.concatenate([left, right[::-1]]))
    return surfaces


def _draw_map(ax: Axes, data: HeteroData, view: _View, show_lane_ids: bool) -> None:
    collections = require("matplotlib.collections", _PURPOSE)
    lines, sides, lanes = _lane_polylines(data, view)
    lane_store = data["lane"]
    visible = (
        lane_store.visible_mask.cpu().numpy() if "visible_mask" in lane_store else np.ones(lane_store.num_nodes, bool)
    )
    groups: dict[tuple[bool, bool], list[np.ndarray]] = {}
    for line, side, lane in zip(lines, sides, lanes):
        groups.setdefault((side == _CENTER, bool(visible[lane]) if lane >= 0 else True), []).append(line)
    surfaces = _lane_surfaces(lines, sides, lanes)
    if surfaces:
        ax.add_collection(
            collections.PolyCollection(surfaces, facecolors=SURFACE_COLOR, edgecolors="none", zorder=0.5),
            autolim=False,
        )
    centerlines_only = all(side == _CENTER for side in sides)  # e.g. the Argoverse 1 derived map
    for (is_center, is_visible), group in groups.items():
        ax.add_collection(
            collections.LineCollection(
                group,
                colors=CENTERLINE_COLOR if is_center and not centerlines_only else LANE_COLOR,
                linewidths=0.6 if is_center and not centerlines_only else 0.8,
                linestyles=(0, (4, 4)) if is_center else "solid",
                alpha=1.0 if is_visible else 0.35,
                zorder=1,
            ),
            autolim=False,
        )
    if show_lane_ids and lane_store.num_nodes:
        xlim, ylim = ax.get_xlim(), ax.get_ylim()
        positions = view.points(lane_store.position.double().cpu().numpy())  # [M, 2]
        for position, lane_id in zip(positions, lane_store.id.tolist()):
            if xlim[0] <= position[0] <= xlim[1] and ylim[0] <= position[1] <= ylim[1]:
                ax.text(
                    *position,
                    str(lane_id),
                    fontsize=5,
                    color="#555555",
                    ha="center",
                    va="center",
                    zorder=2,
                    clip_on=True,
                )


def _roles(data: HeteroData) -> tuple[np.ndarray, np.ndarray]:
    """Colour and rank of every agent: 0 other, 1 scored, 2 AV / ego, 3 focal (a scored AV, such
    as INTERACTION's ``interesting_agent``, keeps the AV colour). Higher ranks are drawn on top."""
    store = data["agent"]
    rank = np.zeros(store.num_nodes, dtype=np.int64)
    rank[store.scored_mask.cpu().numpy()] = 1
    rank[store.av_mask.cpu().numpy()] = 2
    rank[store.focal_mask.cpu().numpy()] = 3
    colors = np.array([OTHER_COLOR, SCORED_COLOR, AV_COLOR, FOCAL_COLOR])[rank]
    return colors, rank


def _emphasised(data: HeteroData) -> np.ndarray:
    """``[N]`` bool: the focal and scored agents (the benchmark's agents)."""
    store = data["agent"]
    return (store.focal_mask | store.scored_mask).cpu().numpy()


def _box_corners(center: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """``[N, 4, 2]`` corners of oriented boxes."""
    unit = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # [4, 2]
    local = unit[None] * np.stack([length, width], axis=-1)[:, None]  # [N, 4, 2]
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]  # [N, 1]
    x = local[..., 0] * c - local[..., 1] * s  # [N, 4]
    y = local[..., 0] * s + local[..., 1] * c  # [N, 4]
    return center[:, None] + np.stack([x, y], axis=-1)  # [N, 4, 2]


def _draw_agents(ax: Axes, data: HeteroData, view: _View, truth_rows: np.ndarray, compared: set[int]) -> None:
    """Histories, current states and the ground-truth future of ``truth_rows`` (black for the
    ``compared`` agents, whose predictions are drawn, else in the agent's colour)."""
    collections = require("matplotlib.collections", _PURPOSE)
    store = data["agent"]
    h = int(data.num_historical_steps)
    current = h - 1
    position = view.points(store.position.double().cpu().numpy())  # [N, T, 2]
    visible = store.visible_mask.cpu().numpy()  # [N, T]
    colors, rank = _roles(data)
    order = np.argsort(rank, kind="stable")  # emphasised agents drawn last, on top
    width = np.array([0.8, 1.5, 1.5, 2.0])[rank]  # [N]
    history = _nan_where(position[:, :h], visible[:, :h])  # [N, H, 2]
    ax.add_collection(
        collections.LineCollection(
            [history[i] for i in order], colors=colors[order], linewidths=width[order], zorder=3, capstyle="round"
        ),
        autolim=False,
    )
    future_rows = [i for i in truth_rows if visible[i, h:].any()]
    if future_rows:
        future = _nan_where(position[:, current:], visible[:, current:])  # [N, F + 1, 2]
        truth_colors = [TRUTH_COLOR if i in compared else colors[i] for i in future_rows]
        ax.add_collection(
            collections.LineCollection(
                [future[i] for i in future_rows],
                colors=truth_colors,
                linewidths=1.2,
                linestyles=(0, (3, 2)),
                zorder=TRUTH_Z,
                gid="ground_truth",
            ),
            autolim=False,
        )
        last = [np.flatnonzero(visible[i, h:])[-1] + h for i in future_rows]
        ends = position[future_rows, last]  # [R, 2]
        ax.scatter(ends[:, 0], ends[:, 1], marker="x", s=16, c=truth_colors, linewidths=1.1, zorder=TRUTH_Z)
    _draw_current(ax, data, view, position[:, current], visible[:, current], colors, rank)


_ARROW = np.array([[1.0, 0.0], [-0.7, 0.6], [-0.35, 0.0], [-0.7, -0.6], [1.0, 0.0]])  # [5, 2] pointing +x


def _arrow_marker(heading: float) -> np.ndarray:
    """Marker vertices of an arrow head pointing along ``heading``."""
    c, s = math.cos(heading), math.sin(heading)
    return _ARROW @ np.array([[c, s], [-s, c]])  # [5, 2]


def _draw_current(
    ax: Axes,
    data: HeteroData,
    view: _View,
    position: np.ndarray,
    visible: np.ndarray,
    colors: np.ndarray,
    rank: np.ndarray,
) -> None:
    """Oriented boxes (size and heading known), heading arrows (heading known), dots (neither)."""
    collections = require("matplotlib.collections", _PURPOSE)
    store, current = data["agent"], int(data.num_historical_steps) - 1
    heading_known = (store.heading_mask if "heading_mask" in store else store.visible_mask)[:, current].cpu().numpy()
    heading = view.headings(store.heading[:, current].double().cpu().numpy())  # [N]
    size_known = store.size_mask.cpu().numpy() & (store.length.cpu().numpy() > 0) & (store.width.cpu().numpy() > 0)
    box = visible & heading_known & size_known
    arrow = visible & heading_known & ~size_known
    dot = visible & ~heading_known
    if box.any():
        corners = _box_corners(
            position[box],
            heading[box],
            store.length.double().cpu().numpy()[box],
            store.width.double().cpu().numpy()[box],
        )
        ax.add_collection(
            collections.PolyCollection(
                corners, facecolors=colors[box], edgecolors="#222222", linewidths=0.5, alpha=0.9, zorder=BOX_Z
            ),
            autolim=False,
        )
    if arrow.any():
        # an arrow-head marker per agent, turned to its heading (marker vertices are in screen
        # space, which matches data space because the aspect is equal)
        for i in np.flatnonzero(arrow):
            ax.plot(
                *position[i],
                marker=_arrow_marker(float(heading[i])),
                markersize=7 + 2 * rank[i],
                color=colors[i],
                markeredgecolor="#222222",
                markeredgewidth=0.5,
                zorder=BOX_Z + 0.1 * rank[i],
                linestyle="none",
            )
    if dot.any():
        ax.scatter(
            position[dot, 0],
            position[dot, 1],
            s=12,
            c=colors[dot],
            edgecolors="#222222",
            linewidths=0.4,
            zorder=BOX_Z,
        )


def _draw_modes(
    ax: Axes, data: HeteroData, view: _View, modes: _Modes, annotate_agent: int | None, joint: bool
) -> None:
    """Every mode as a line from the current position, above the agents' boxes, opacity and drawing
    order by probability. ``joint``: mode ``k`` in :data:`JOINT_MODE_COLORS` ``[k]`` for every agent,
    opacity by the joint mode's probability (:func:`joint_probabilities`, given in the legend).
    Otherwise orange / purple by agent, and the modes of ``annotate_agent`` labelled ``p=<probability>``
    (where labels do not collide)."""
    store, current = data["agent"], int(data.num_historical_steps) - 1
    _, rank = _roles(data)
    start = view.points(store.position[modes.agents, current].double().cpu().numpy())  # [A, 2]
    paths = view.points(modes.trajectories)  # [A, K, F, 2]
    num_modes = modes.probabilities.shape[1]
    if joint:
        joint_p = joint_probabilities(modes.probabilities)  # [K]
        probabilities = np.broadcast_to(joint_p, modes.probabilities.shape)  # [A, K]: each agent's joint mode
        alphas = np.broadcast_to(mode_alphas(joint_p[None]), modes.probabilities.shape)  # [A, K]
    else:
        probabilities, alphas = modes.probabilities, mode_alphas(modes.probabilities)  # [A, K]
    xlim = ax.get_xlim()
    spacing = 0.06 * (xlim[1] - xlim[0])  # about a label's width
    for a, row in enumerate(modes.agents.tolist()):
        order = np.argsort(probabilities[a], kind="stable")  # most likely drawn last, on top
        for k in order.tolist():
            if joint:
                color = JOINT_MODE_COLORS[k % len(JOINT_MODE_COLORS)]
            else:
                color = FOCAL_MODE_COLOR if rank[row] == 3 else MODE_COLOR
            line = np.concatenate([start[a : a + 1], paths[a, k]])  # [F + 1, 2]
            z = MODE_Z + float(probabilities[a, k])
            style = {"color": color, "alpha": float(alphas[a, k]), "zorder": z}
            ax.plot(line[:, 0], line[:, 1], linewidth=1.4, gid="mode", **style)
            ax.plot(*line[-1], marker="o", markersize=3, **style)
        if joint or row != annotate_agent or num_modes < 2:
            continue
        placed: list[np.ndarray] = []
        color = FOCAL_MODE_COLOR if rank[row] == 3 else MODE_COLOR
        for k in order[::-1].tolist():  # most likely first: it keeps its label
            end = paths[a, k, -1]
            if any(np.linalg.norm(end - other) < spacing for other in placed):
                continue
            placed.append(end)
            ax.annotate(
                f"p={modes.probabilities[a, k]:.2f}",
                end,
                xytext=(3, 3),
                textcoords="offset points",
                fontsize=6,
                color=color,
                zorder=LABEL_Z,
                clip_on=True,
                annotation_clip=True,
                gid="mode_probability",
            )


def _limits(
    data: HeteroData, view: _View, agent: int, radius: float | None, modes: _Modes | None, agent_only: bool
) -> tuple[tuple[float, float], tuple[float, float]]:
    """A square window of ``radius`` around ``agent``; else a window fitted to the observed motion
    (history and future) and predictions of ``agent`` (``agent_only``) or of all the emphasised
    agents, at least ``2 * MIN_HALF_WIDTH`` wide and high, at most ``MAX_ASPECT`` times wider than high."""
    store = data["agent"]
    position = view.points(store.position.double().cpu().numpy())  # [N, T, 2]
    if radius is not None:
        center = view.points(_anchor(data, agent)[0])  # [2]
        return (center[0] - radius, center[0] + radius), (center[1] - radius, center[1] + radius)
    rows = np.array([agent]) if agent_only else np.flatnonzero(_emphasised(data))
    if len(rows) == 0:
        rows = np.array([agent])
    points = [position[rows][store.visible_mask[rows].cpu().numpy()]]  # [P, 2]
    if modes is not None:
        predicted = np.isin(modes.agents, rows)  # [A]
        points.append(view.points(modes.trajectories[predicted]).reshape(-1, 2))
    cloud = np.concatenate(points)
    cloud = cloud[np.isfinite(cloud).all(-1)]
    if len(cloud) == 0:
        cloud = view.points(_anchor(data, agent)[0])[None]  # [1, 2]
    low, high = cloud.min(0), cloud.max(0)
    center = (low + high) / 2
    half = np.maximum((high - low) / 2 * 1.15 + 8.0, MIN_HALF_WIDTH)  # [2]
    half = np.maximum(half, half.max() / MAX_ASPECT)  # no window flatter than MAX_ASPECT : 1
    return (center[0] - half[0], center[0] + half[0]), (center[1] - half[1], center[1] + half[1])


def _nice_length(span: float) -> float:
    """A 1/2/5 x 10^n length near a fifth of ``span``."""
    target = max(span / 5, 1e-6)
    power = 10 ** math.floor(math.log10(target))
    return min((m * power for m in (1, 2, 5, 10)), key=lambda v: abs(v - target))


def _draw_scale_bar(ax: Axes) -> None:
    anchored = require("mpl_toolkits.axes_grid1.anchored_artists", _PURPOSE)
    xlim = ax.get_xlim()
    length = _nice_length(xlim[1] - xlim[0])
    label = f"{length:g} m"
    bar = anchored.AnchoredSizeBar(
        ax.transData,
        length,
        label,
        "lower right",
        pad=0.4,
        sep=3,
        frameon=True,
        size_vertical=0,
        fontproperties={"size": 7},
    )
    bar.patch.set_alpha(0.8)
    bar.patch.set_edgecolor("none")
    bar.set_gid("scale_bar")
    ax.add_artist(bar)


def _role_handles(data: HeteroData) -> list[Any]:
    """Legend entries for the roles present in the scene and the ground truth."""
    lines = require("matplotlib.lines", _PURPOSE)
    store, h = data["agent"], int(data.num_historical_steps)
    handles = []
    for mask, color, name in (
        (store.focal_mask, FOCAL_COLOR, "focal agent"),
        (store.av_mask & ~store.focal_mask, AV_COLOR, "AV / ego"),
        (store.scored_mask & ~store.av_mask & ~store.focal_mask, SCORED_COLOR, "scored agent"),
        (~(store.av_mask | store.scored_mask | store.focal_mask), OTHER_COLOR, "other agent"),
    ):
        if bool(mask.any()):
            handles.append(lines.Line2D([], [], color=color, linewidth=2, label=f"{name} (history)"))
    if bool(store.visible_mask[:, h:].any()):
        handles.append(
            lines.Line2D(
                [], [], color=TRUTH_COLOR, linestyle=(0, (3, 2)), marker="x", markersize=4, label="ground truth"
            )
        )
    return handles


def _mode_handles(data: HeteroData, modes: _Modes | None, joint: bool, probabilities: bool = True) -> list[Any]:
    """Legend entries of the predictions. ``joint``: one per joint mode, most likely first, with its
    probability when ``probabilities`` (else the colours alone, for a legend shared by several scenes)."""
    lines = require("matplotlib.lines", _PURPOSE)
    if modes is None or not len(modes.agents):
        return []
    if joint:
        joint_p = joint_probabilities(modes.probabilities)  # [K]
        order = np.argsort(-joint_p, kind="stable") if probabilities else np.arange(len(joint_p))
        header = "joint modes, p = mean over agents:" if probabilities else "joint modes (opacity = p):"
        handles = [lines.Line2D([], [], color="none", label=header)]
        for k in order.tolist():
            label = f"joint mode {k + 1}" + (f": p = {joint_p[k]:.2f}" if probabilities else "")
            color = JOINT_MODE_COLORS[k % len(JOINT_MODE_COLORS)]
            handles.append(lines.Line2D([], [], color=color, marker="o", markersize=3, label=label))
        if probabilities:
            handles.append(lines.Line2D([], [], color="none", label="(opacity = p)"))
        return handles
    store = data["agent"]
    focal = store.focal_mask[torch.as_tensor(modes.agents, dtype=torch.long)]  # [A]
    names = ("focal agent's modes", "other agents' modes") if bool(focal.any()) else ("", "predicted modes")
    handles = []
    for present, color, name in ((focal.any(), FOCAL_MODE_COLOR, names[0]), ((~focal).any(), MODE_COLOR, names[1])):
        if bool(present):
            handles.append(lines.Line2D([], [], color=color, marker="o", markersize=3, label=name))
    handles.append(lines.Line2D([], [], color="none", label="(p=, opacity: mode probability)"))
    return handles


def _legend_handles(data: HeteroData, modes: _Modes | None, joint: bool) -> list[Any]:
    """Legend entries for the roles present in the scene, the ground truth and the predictions."""
    return _role_handles(data) + _mode_handles(data, modes, joint)


def legend_handles(data: HeteroData, prediction: PredictionInput = None, joint: bool | None = None) -> list[Any]:
    """The legend entries :func:`plot_scenario` uses for ``data`` (matplotlib ``Line2D`` proxies);
    ``joint`` as there."""
    return _legend_handles(data, _modes(data, prediction), is_joint(data) if joint is None else joint)


def plot_scenario(
    data: HeteroData,
    prediction: PredictionInput = None,
    *,
    ax: Axes | None = None,
    frame: Frame = "world",
    agent: int | None = None,
    radius: float | None = None,
    show_lane_ids: bool = False,
    title: str | None = None,
    legend: bool = True,
    joint: bool | None = None,
) -> Axes:
    """Draw one scene (map, agents, ground truth) and optionally its predictions.

    Args:
        data: one :class:`~datamodules.graph.ScenarioData`, or a batch holding one (for several,
            see :func:`plot_scenarios`). The ground-truth future is drawn where ``visible_mask`` says so.
        prediction: a :class:`~gamdtp.prediction.Predictions` (world frame; the rows of this
            scenario are matched by ``scenario_id`` / ``case_id`` and track id), or the
            ``(trajectories [N, K, F, 2] origin frame, probabilities [N, K])`` tuple of
            :meth:`~gamdtp.model.ForecastingModule.forecast` (drawn for the focal and scored agents
            visible at the current step).
        ax: the axes to draw on (default: a new 7 x 7 inch figure).
        frame: ``"world"`` (world coordinates in metres) or ``"agent"`` (origin at ``agent``, its
            current heading along +x).
        agent: the agent row whose frame, zoom and mode probabilities are used (default
            :func:`default_agent`: the focal agent, else the first scored one).
        radius: half-width in metres of the window around ``agent``. Default: a window fitted to
            the history, future and predictions of ``agent`` when it is given, else of all the
            focal and scored agents (at least 50 m wide and high).
        show_lane_ids: write each lane's id at its middle point.
        title: the axes title (default: dataset, scenario id, city and the folder the scene was read
            from on a second line, e.g. ``interaction DR_USA_Intersection_GL_35 (DR_USA_Intersection_GL)``
            / ``read from train/``; the folder, not the role the scene played in a run: a case of ``train/`` may
            be a validation case).
        legend: draw the legend.
        joint: colour the modes by joint mode (one colour per mode ``k`` for all agents, each joint
            mode's probability in the legend). Default: the benchmark's rule (INTERACTION joint,
            Argoverse marginal).

    Returns:
        The axes. Predicted mode lines carry ``gid="mode"``, probability labels ``gid="mode_probability"``.
    """
    plt = _matplotlib()
    if isinstance(data, Batch):  # e.g. from a DataLoader with batch_size=1
        if data.num_graphs != 1:
            raise ValueError("plot_scenario draws one scenario: use plot_scenarios(batch) for a batch")
        data = data.get_example(0)
    store = data["agent"]
    explicit_agent = agent is not None
    agent = default_agent(data) if agent is None else int(agent)
    if not 0 <= agent < store.num_nodes:
        raise ValueError(
            f"agent={agent} is not an agent row of scenario {data.scenario_id!r} ({store.num_nodes} agents)"
        )
    view = _make_view(data, frame, agent)
    modes = _modes(data, prediction)
    joint = is_joint(data) if joint is None else bool(joint)
    xlim, ylim = _limits(data, view, agent, radius, modes, agent_only=explicit_agent)
    own_figure = ax is None
    if ax is None:
        aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
        width = 7.0 if aspect <= 1 else 7.0 / aspect
        _, ax = plt.subplots(figsize=(width + 1.8 * legend, width * aspect + 0.8), layout="constrained")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    _draw_map(ax, data, view, show_lane_ids)
    _, rank = _roles(data)
    truth_rows = np.flatnonzero(rank >= 1)
    compared = set(np.flatnonzero(_emphasised(data)).tolist())
    if modes is not None:
        truth_rows = np.union1d(truth_rows, modes.agents)
        compared |= set(modes.agents.tolist())
    _draw_agents(ax, data, view, truth_rows, compared)
    if modes is not None:
        _draw_modes(ax, data, view, modes, agent, joint)
    if legend:
        handles = _legend_handles(data, modes, joint)
        if own_figure:  # outside the map, to the right (constrained layout makes room)
            ax.figure.legend(handles=handles, loc="outside right center", fontsize=7, frameon=False)
        else:
            ax.legend(handles=handles, loc="upper left", fontsize=6, framealpha=0.85)
    _draw_scale_bar(ax)
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=7)
    if frame == "world":
        ax.set_xlabel("x (m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
    else:
        name = "the focal agent" if bool(store.focal_mask[agent]) else f"agent {_short(store.track_id[agent])}"
        ax.set_xlabel(f"along the heading of {name} (m)", fontsize=8)
        ax.set_ylabel("to its left (m)", fontsize=8)
    title = _default_title(data) if title is None else title
    if own_figure:  # above the legend too
        ax.figure.suptitle(title, fontsize=9)
    else:
        ax.set_title(title, fontsize=9)
    ax.set_facecolor("white")
    return ax


def _short(text: object, width: int = 16) -> str:
    text = str(text)
    return text if len(text) <= width else "..." + text[-(width - 3) :]


def _default_title(data: HeteroData) -> str:
    """Dataset, scenario id, city and the folder the scene was read from (``split`` names the folder,
    which says nothing of the role the scene played in a run)."""
    parts = [str(data.dataset), str(data.scenario_id)]
    if getattr(data, "city", ""):
        parts.append(f"({data.city})")
    text = " ".join(parts)
    return f"{text}\nread from {data.split}/" if getattr(data, "split", "") else text


def plot_scenarios(
    scenes: Sequence[HeteroData] | Batch,
    predictions: Sequence[PredictionInput] | Predictions | None = None,
    *,
    ncols: int = 3,
    size: float = 5.0,
    legend: bool = True,
    **kwargs: Any,
) -> Figure:
    """A grid of :func:`plot_scenario` panels, one per scene.

    Args:
        scenes: scenes, or a PyG batch of them.
        predictions: one entry per scene (``None`` entries allowed), or one
            :class:`~gamdtp.prediction.Predictions` covering all of them.
        ncols: panels per row; size: inches per panel.
        legend: one legend for the figure (the union of the panels' entries).
        **kwargs: forwarded to :func:`plot_scenario` (``frame``, ``radius``, ...).
    """
    plt = _matplotlib()
    if isinstance(scenes, Batch):
        scenes = scenes.to_data_list()
    scenes = list(scenes)
    if not scenes:
        raise ValueError("plot_scenarios needs one scene at least")
    if predictions is None or isinstance(predictions, Predictions):
        per_scene: list[PredictionInput] = [predictions] * len(scenes)
    else:
        per_scene = list(predictions)
        if len(per_scene) != len(scenes):
            raise ValueError(f"{len(per_scene)} predictions for {len(scenes)} scenes")
    ncols = max(1, min(ncols, len(scenes)))
    nrows = math.ceil(len(scenes) / ncols)
    figure, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, size * nrows), squeeze=False, layout="constrained")
    handles: dict[str, Any] = {}
    for index, ax in enumerate(axes.flat):
        if index < len(scenes):
            scene, prediction = scenes[index], per_scene[index]
            plot_scenario(scene, prediction, ax=ax, legend=False, **kwargs)
            joint = is_joint(scene) if kwargs.get("joint") is None else bool(kwargs["joint"])
            modes = _modes(scene, prediction)
            for handle in _role_handles(scene) + _mode_handles(scene, modes, joint, probabilities=False):
                handles.setdefault(handle.get_label(), handle)
            if legend and joint and modes is not None and len(modes.agents):  # this scene's joint probabilities
                ax.legend(handles=_mode_handles(scene, modes, joint)[:-1], loc="best", fontsize=6, framealpha=0.8)
        else:
            ax.set_axis_off()
    if legend:
        figure.legend(handles=list(handles.values()), loc="outside right center", fontsize=8, frameon=False)
    return figure
