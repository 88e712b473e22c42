"""Where a checkpoint's joint error comes from, on a config's validation windows.

For every scored agent (the agents minJointFDE counts) the final displacement in two modes: the
scene's best joint mode (the mode minJointFDE picks: the lowest mean FDE over the scene's agents)
and the agent's own best mode (marginal, the mode minFDE would pick). Agents are grouped by whether
their raw track id occurs in a training window of the same recording (``seen``): on a time split of
one recording, a vehicle that waits at the intersection across the cut is in both parts.

    python benchmarks/error_breakdown.py --config configs/interaction_ep0_cpu.yaml \\
        --data-root $GAMDTP_SAMPLE_DATA/interaction --cache-dir /tmp/ep0cache --checkpoint best.ckpt

The per-scene mean of the joint column is checked against the Evaluator's minJointFDE.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import torch
from torch import Tensor

from datamodules.datamodule import GAMDTPDataModule
from gamdtp.evaluation import Evaluator, evaluated_agents
from gamdtp.metrics.utils import displacement_errors, scene_index, scene_sum


def joint_and_marginal_fde(
    pred: Tensor, target: Tensor, valid_mask: Tensor, scene: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Per agent the FDE in its scene's best joint mode and in its own best mode, and per scene the
    joint minimum (minJointFDE of that scene).

    Args:
        pred: [A, K, F, 2]; target: [A, F, 2]; valid_mask: [A, F]; scene: [A] dense scene index 0..S-1.

    Returns:
        ``(joint [A], marginal [A], scene_min [S])``.
    """
    _, fde = displacement_errors(pred, target, valid_mask)  # [A, K]
    num_scenes = int(scene.max()) + 1
    count = scene_sum(torch.ones_like(fde[:, 0]), scene, num_scenes)  # [S]
    scene_mean = scene_sum(fde, scene, num_scenes) / count[:, None]  # [S, K]
    best = scene_mean.argmin(-1)  # [S]
    joint = fde.gather(1, best[scene][:, None]).squeeze(1)  # [A]
    return joint, fde.min(-1).values, scene_mean.min(-1).values


def _recording(scenario_id: str) -> str:
    """``<location>_<recording>`` of a recording window's ``<location>_<recording>_f<start>`` id."""
    return scenario_id.rpartition("_f")[0]


def _seen_tracks(datamodule: GAMDTPDataModule) -> set[tuple[str, str]]:
    """(recording, raw track id) of every agent in a training window, read from the cached graphs
    (``get``: without the training transforms)."""
    datamodule.setup("fit")
    dataset = datamodule.datasets["train"]
    seen = set()
    for index in range(dataset.len()):
        data = dataset.get(index)
        seen.update((_recording(data.scenario_id), str(track)) for track in data["agent"].track_id)
    return seen


def main(argv: list[str] | None = None) -> None:
    from gamdtp.lightning_cli import build

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", action="append", required=True, help="config file(s), as for gamdtp fit")
    parser.add_argument("--data-root", required=True)
    parser.add_argument("--cache-dir", required=True)
    parser.add_argument("--checkpoint", required=True)
    args = parser.parse_args(argv)

    configs = [item for config in args.config for item in ("--config", config)]
    cli = build([*configs, "--data.root", args.data_root, "--data.cache_dir", args.cache_dir])
    model = type(cli.model).load_from_checkpoint(args.checkpoint, weights_only=True).eval()
    seen = _seen_tracks(cli.datamodule)
    cli.datamodule.setup("validate")
    evaluator = Evaluator(model.dataset, "val")
    groups: dict[bool, list[tuple[float, float]]] = defaultdict(list)
    tracks_of: dict[bool, set[tuple[str, str]]] = defaultdict(set)
    scene_minima: list[Tensor] = []
    with torch.no_grad():
        for data in cli.datamodule.val_dataloader():
            trajectories, probabilities = model.forecast(data)
            evaluator.update(data, trajectories, probabilities)
            agent = data["agent"]  # a Batch: scenario_id, track_id are per-graph lists, ptr offsets
            counted = evaluated_agents(data, model.dataset) & ~agent.av_mask  # [N]
            rows = counted.nonzero().flatten()  # [A]
            if rows.numel() == 0:
                continue
            current = agent.target.size(1) - 1
            scene, _ = scene_index(agent.batch, counted)  # [A]
            joint, marginal, scene_min = joint_and_marginal_fde(
                trajectories[rows].double(),
                agent.target[rows, current].double(),
                agent.target_mask[rows, current],
                scene,
            )
            scene_minima.append(scene_min)
            for j, row in enumerate(rows.tolist()):
                b = int(agent.batch[row])
                key = (_recording(data.scenario_id[b]), str(agent.track_id[b][row - int(agent.ptr[b])]))
                groups[key in seen].append((float(joint[j]), float(marginal[j])))
                tracks_of[key in seen].add(key)
    logged = float(evaluator.compute()["val_minJointFDE"])
    mine = float(torch.cat(scene_minima).mean())
    if abs(logged - mine) > 1e-4:
        raise RuntimeError(f"per-scene joint FDE {mine:.5f} differs from the Evaluator's minJointFDE {logged:.5f}")
    print(f"validation scenes {sum(len(m) for m in scene_minima)}, minJointFDE {logged:.3f} (matches the Evaluator)")
    print("| agents | tracks | agent-windows | FDE in the joint mode | FDE in its own best mode |")
    print("|---|---|---|---|---|")
    everything = [pair for pairs in groups.values() for pair in pairs]
    rows = (("seen in training", True), ("not seen", False), ("all", None))
    for name, flag in rows:
        pairs = everything if flag is None else groups[flag]
        tracks = len(tracks_of[True] | tracks_of[False]) if flag is None else len(tracks_of[flag])
        if pairs:
            joint_mean = sum(p[0] for p in pairs) / len(pairs)
            marginal_mean = sum(p[1] for p in pairs) / len(pairs)
            print(f"| {name} | {tracks} | {len(pairs)} | {joint_mean:.3f} | {marginal_mean:.3f} |")


if __name__ == "__main__":
    main()
