"""Ensembles: several trained checkpoints of one config evaluated and submitted as one predictor.

``gamdtp validate | test | predict --config <the runs' config> --ensemble '[a.ckpt, b.ckpt, c.ckpt]'``
(in place of ``--ckpt_path``) runs :class:`Ensemble`: every checkpoint's weights in a copy of the
configured model (what ``--ckpt_path`` does with one), each member's ``K`` modes pooled into ``M * K``
with its probabilities divided by ``M``, and the pool reduced back to ``K`` modes by
:func:`reduce_modes`. The metrics, the predictions and the written leaderboard file are those of any
other predictor. An ensemble of one checkpoint *is* that checkpoint: a pool of ``K`` modes is returned
unchanged.

**The reduction rule** (:func:`reduce_modes`): probability-weighted k-means of the final positions,

* *what is clustered*: on a joint benchmark (INTERACTION, every agent of a scene shares the mode index)
  one point per pooled **joint** mode of a scene: the final positions of the scene's submitted agents
  together (squared distance: summed over those agents), weighted by the mode's scene probability (the
  mean over those agents, the rule of the INTERACTION writer); on a marginal benchmark (Argoverse) one
  point per pooled mode of each agent, its final position, weighted by its probability;
* *seeds*: the heaviest point, then ``K - 1`` times the point of largest ``weight * D^2`` (``D``: its
  distance to the nearest seed; deterministic weighted farthest-first, the k-means++ criterion without
  sampling);
* *Lloyd iterations* until the assignment stops changing (at most ``iterations``): each point to its
  nearest centre, each centre the weighted mean of its points;
* *output*: mode ``k`` is the probability-weighted mean of its cluster's trajectories (every step of
  every agent, with the scene's weights on a joint benchmark, so a mode stays one joint future), its
  probability per agent the sum of that agent's pooled probabilities in the cluster, renormalised to
  one; a cluster left empty keeps its seed's trajectory with probability 0. Modes are ordered by
  decreasing (scene) probability.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import HeteroData

from datamodules.graph import node_scenes
from gamdtp.benchmarks import benchmark
from gamdtp.checkpoint_format import load_checkpoint, migrate_checkpoint
from gamdtp.cli import UserError
from gamdtp.model import DATA, NETWORK, ForecastingModule

ITERATIONS = 20
_UNSET = object()


class EnsembleError(UserError):
    """An ensemble that cannot be built: the message names the checkpoint and what to fix."""


def _group_sq_distances(points: Tensor, centres: Tensor, group: Tensor, num_groups: int) -> Tensor:
    """``[G, P, C]``: squared distances of ``points [N, P, 2]`` to ``centres [N, C, 2]`` summed over the
    agents of each group (``group [N]`` in ``0..G-1``; agents that must not count are zeroed in both)."""
    per_agent = (points[:, :, None] - centres[:, None]).square().sum(-1)  # [N, P, C]
    out = per_agent.new_zeros(num_groups, *per_agent.shape[1:])
    return out.index_add_(0, group, per_agent)


def _coefficients(assign: Tensor, weights: Tensor, num_modes: int) -> tuple[Tensor, Tensor, Tensor]:
    """Cluster ``member [G, P, K]`` (one-hot of ``assign [G, P]``), the weighted-mean coefficients
    ``[G, P, K]`` of each cluster (uniform over its points where their weights sum to 0) and ``empty [G, K]``."""
    member = torch.nn.functional.one_hot(assign, num_modes).to(weights.dtype)  # [G, P, K]
    weighted = weights[..., None] * member
    coef = torch.where((weighted.sum(1) > 0)[:, None], weighted, member)
    norm = coef.sum(1)  # [G, K]
    return member, coef / norm.clamp_min(torch.finfo(norm.dtype).tiny)[:, None], norm == 0


def reduce_modes(
    trajectories: Tensor,
    probabilities: Tensor,
    num_modes: int,
    groups: Tensor,
    counted: Tensor,
    iterations: int = ITERATIONS,
) -> tuple[Tensor, Tensor]:
    """Reduce a pool of modes to ``num_modes`` by probability-weighted k-means of the final positions (the
    rule of the module docstring).

    Args:
        trajectories: ``[N, P, F, 2]`` the pooled modes of every agent.
        probabilities: ``[N, P]`` their probabilities (each row summing to one over the pool).
        num_modes: ``K``, the modes to keep.
        groups: ``[N]`` int: the agents that share mode indices (the scene of each agent for joint modes,
            ``arange(N)`` for marginal ones).
        counted: ``[N]`` bool: the agents whose final positions are clustered (in a group without one,
            all its agents count).
        iterations: the most Lloyd iterations (at least one runs).

    Returns:
        ``([N, K, F, 2], [N, K])``; the inputs themselves when ``P <= K``.
    """
    n, pool = probabilities.shape
    if pool <= num_modes:
        return trajectories, probabilities
    group = torch.unique(groups, return_inverse=True)[1]  # [N] in 0..G-1
    num_groups = int(group.max()) + 1 if n else 0
    if num_groups == 0:
        return trajectories[:, :num_modes], probabilities[:, :num_modes]
    has_counted = torch.zeros(num_groups, dtype=torch.long, device=group.device).index_add_(0, group, counted.long())
    used = counted | (has_counted[group] == 0)  # [N]
    count = torch.zeros(num_groups, dtype=probabilities.dtype, device=group.device).index_add_(
        0, group, used.to(probabilities.dtype)
    )
    weights = probabilities.new_zeros(num_groups, pool).index_add_(0, group, probabilities * used[:, None])
    weights = weights / count[:, None]  # [G, P] the mean over the counted agents
    points = trajectories[:, :, -1] * used[:, None, None]  # [N, P, 2]
    rows = torch.arange(num_groups, device=group.device)

    pairwise = _group_sq_distances(points, points, group, num_groups)  # [G, P, P]
    seeds = [weights.argmax(1)]  # [G] each
    taken = torch.zeros(num_groups, pool, dtype=torch.bool, device=group.device)
    taken[rows, seeds[0]] = True
    nearest = pairwise[rows, :, seeds[0]]  # [G, P] squared distance to the nearest seed
    for _ in range(1, num_modes):
        score = torch.where(taken, -1.0, weights * nearest)
        fallback = torch.where(taken, -1.0, weights)  # every free point on a seed: the heaviest free one
        pick = torch.where(score.max(1).values > 0, score.argmax(1), fallback.argmax(1))
        seeds.append(pick)
        taken[rows, pick] = True
        nearest = torch.minimum(nearest, pairwise[rows, :, pick])
    seed = torch.stack(seeds, 1)  # [G, K]
    centres = points.gather(1, seed[group][..., None].expand(n, num_modes, 2))  # [N, K, 2]

    assign = None
    for _ in range(max(iterations, 1)):
        new = _group_sq_distances(points, centres, group, num_groups).argmin(2)  # [G, P]
        if assign is not None and torch.equal(new, assign):
            break
        assign = new
        _, coef, empty = _coefficients(assign, weights, num_modes)
        moved = torch.einsum("npk,npd->nkd", coef[group], points)
        centres = torch.where(empty[group][..., None], centres, moved)
    member, coef, empty = _coefficients(assign, weights, num_modes)
    mean = torch.einsum("npk,npfd->nkfd", coef[group], trajectories)  # [N, K, F, 2]
    seeded = trajectories.gather(1, seed[group][..., None, None].expand(n, num_modes, *trajectories.shape[2:]))
    reduced = torch.where(empty[group][..., None, None], seeded, mean)
    reduced_probabilities = torch.einsum("npk,np->nk", member[group], probabilities)  # [N, K]
    reduced_probabilities = reduced_probabilities / reduced_probabilities.sum(-1, keepdim=True).clamp_min(
        torch.finfo(probabilities.dtype).tiny
    )
    mass = torch.einsum("gpk,gp->gk", member, weights)  # [G, K] the scene probability of each mode
    order = torch.argsort(-mass, dim=1, stable=True)[group]  # [N, K]
    reduced = reduced.gather(1, order[..., None, None].expand_as(reduced))
    return reduced, reduced_probabilities.gather(1, order)


class Ensemble(ForecastingModule):
    """Several trained predictors of one dataset as one (see the module docstring for the rule).

    Args:
        members: the predictors (:class:`ForecastingModule`, same dataset, steps and number of modes);
            the first one's ``submission_yaw`` and ``eval_agents`` apply.
        iterations: the most k-means iterations of :func:`reduce_modes`.
    """

    def __init__(self, members: Sequence[ForecastingModule], iterations: int = ITERATIONS) -> None:
        if not members:
            raise EnsembleError("an ensemble needs at least one member")
        first = members[0]
        super().__init__(
            first.dataset, first.num_historical_steps, first.num_future_steps, first.submission_yaw, first.eval_agents
        )
        for member in members[1:]:
            key = (member.dataset, member.num_historical_steps, member.num_future_steps)
            if key != (first.dataset, first.num_historical_steps, first.num_future_steps):
                raise EnsembleError(f"ensemble members differ in (dataset, historical, future steps): {key}")
        self.members = nn.ModuleList(members)
        self.joint = benchmark(first.dataset).joint
        self.iterations = iterations

    def forecast(self, data: HeteroData) -> tuple[Tensor, Tensor]:
        """Every member's ``K`` modes pooled (probabilities ``/ M``) and reduced to ``K``:
        ``([N, K, F, 2], [N, K])``."""
        outputs = [member.forecast(data) for member in self.members]
        modes = {trajectories.size(1) for trajectories, _ in outputs}
        if len(modes) != 1:
            raise EnsembleError(f"ensemble members predict different numbers of modes {sorted(modes)}")
        trajectories = torch.cat([trajectories for trajectories, _ in outputs], dim=1)  # [N, M*K, F, 2]
        probabilities = torch.cat([probabilities for _, probabilities in outputs], dim=1) / len(outputs)
        agent = data["agent"]
        groups = node_scenes(agent) if self.joint else torch.arange(agent.num_nodes, device=trajectories.device)
        return reduce_modes(
            trajectories, probabilities, modes.pop(), groups, self.submitted_agents(data), self.iterations
        )


def _default(module: ForecastingModule, key: str) -> Any:
    """The value ``key`` takes when a module is built without it: its ``__init__`` default, else the
    default of the field of its network's config dataclass (``GAMDTPModule(**network)``)."""
    parameter = inspect.signature(type(module).__init__).parameters.get(key)
    if parameter is not None and parameter.default is not inspect.Parameter.empty:
        return parameter.default
    config = getattr(getattr(module, "net", None), "config", None)
    if dataclasses.is_dataclass(config):
        for field in dataclasses.fields(config):
            if field.name == key and field.default is not dataclasses.MISSING:
                return field.default
            if field.name == key and field.default_factory is not dataclasses.MISSING:
                return field.default_factory()
    return _UNSET


def _check_same_config(template: ForecastingModule, trained: dict[str, Any], path: str) -> None:
    """Refuse a checkpoint trained with another model than the configured one in an option that
    :meth:`~gamdtp.model.ForecastingModule.option_kind` calls a data or network option (training, evaluation and
    runtime options may differ; the config's evaluation options apply to every member): its weights could load
    into the configured network and predict wrongly.
    A key the checkpoint lacks took its default; a checkpoint without hyper-parameters is left to the strict
    weight loading."""
    if not trained:
        return
    configured = dict(template.hparams)
    class_path = f"{type(template).__module__}.{type(template).__qualname__}"
    if trained.get("_class_path", class_path) != class_path:
        raise EnsembleError(
            f"ensemble checkpoint {path} is a {trained['_class_path']}, the config's model a {class_path}; "
            "pass the config the checkpoints were trained with"
        )
    for key in sorted(set(configured) | set(trained)):
        if key.startswith("_") or type(template).option_kind(key) not in (DATA, NETWORK):
            continue
        mine = configured.get(key, _default(template, key))
        theirs = trained.get(key, _default(template, key))
        if mine != theirs:
            raise EnsembleError(
                f"ensemble checkpoint {path} was trained with {key}={theirs!r}, the config gives {key}={mine!r}; "
                "pass the config the checkpoints were trained with"
            )


def read_checkpoint(path: str, what: str, error: type[UserError]) -> dict[str, Any]:
    """The Lightning checkpoint at ``path`` read with ``torch.load(weights_only=True)``; ``error`` (a
    :class:`~gamdtp.cli.UserError`) naming ``what`` and ``path`` where it is missing, refused by the safe
    loader or not a Lightning checkpoint. An older checkpoint format is migrated to the current one, a newer or
    unknown one is a :class:`~gamdtp.checkpoint_format.CheckpointFormatError` (:mod:`gamdtp.checkpoint_format`)."""
    file = Path(path).expanduser()
    if not file.is_file():
        raise error(f"{what} {path} does not exist; pass the paths of .ckpt files")
    try:
        checkpoint = load_checkpoint(file)
    except pickle.UnpicklingError as refused:
        raise error(
            f"{what} {path} was refused by the safe loader (torch.load(weights_only=True)); it holds arbitrary "
            f"Python objects and may be a crafted file, nothing in it was run: {' '.join(str(refused).split())[:300]}"
        ) from refused
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("state_dict"), dict):
        raise error(f"{what} {path} is not a Lightning checkpoint (no state_dict)")
    migrate_checkpoint(checkpoint, path)
    return checkpoint


def load_ensemble(template: ForecastingModule, checkpoints: Sequence[str | Path]) -> Ensemble:
    """An :class:`Ensemble` of ``checkpoints`` (Lightning ``.ckpt`` files, read with
    ``torch.load(weights_only=True)``), each one's weights loaded strictly into a copy of ``template``
    (the configured model, whose inference options apply to all)."""
    if isinstance(checkpoints, (str, Path)):
        checkpoints = [checkpoints]
    members = []
    for path in map(str, checkpoints):
        checkpoint = read_checkpoint(path, "ensemble checkpoint", EnsembleError)
        _check_same_config(template, checkpoint.get("hyper_parameters") or {}, path)
        member = copy.deepcopy(template)
        try:
            member.load_state_dict(checkpoint["state_dict"])
        except RuntimeError as error:
            raise EnsembleError(
                f"ensemble checkpoint {path} does not fit the configured model ({' '.join(str(error).split())[:300]})"
            ) from error
        members.append(member)
    return Ensemble(members)
