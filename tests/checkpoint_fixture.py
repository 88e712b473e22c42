"""The committed checkpoint of format 1 (``tests/data/checkpoint_format1/``) and how its predictions are computed.

The folder holds ``model.ckpt`` (a tiny GAMDTPModule trained for two steps by ``gamdtp fit``; see ``make.py``
there), ``av2/val/<scenario>/``, one generated Argoverse 2 scene in the raw format, and ``expected.pt``, the
predictions the checkpoint gave on it when it was written (:func:`predictions`, plain tensors). The scene is kept
raw, so the graph is built by today's pipeline: a change of the features that alters an old checkpoint's
predictions fails the test as a change of the weights' layout does.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor
from torch_geometric.data import Batch

from datamodules.benchmarks import make_source
from datamodules.graph import build_graph
from datamodules.transforms import TargetBuilder

FIXTURE = Path(__file__).resolve().parent / "data" / "checkpoint_format1"
CHECKPOINT = FIXTURE / "model.ckpt"
SCENES = FIXTURE / "av2"
"""A dataset root with one ``val`` scene."""
EXPECTED = FIXTURE / "expected.pt"
NUM_VISIBLE_STEPS = 2
"""``data.num_visible_steps`` of ``configs/av2.yaml``: the target builder's, as in evaluation."""


def scene_batch(root: Path = SCENES) -> Batch:
    """The ``val`` scenes of ``root`` as one batch, built as the evaluation loader builds them."""
    source = make_source("av2", root, "val")
    return Batch.from_data_list(
        [TargetBuilder(NUM_VISIBLE_STEPS)(build_graph(source.read(key))) for key in source.keys()]
    )


def predictions(module: torch.nn.Module, batch: Batch) -> dict[str, Tensor]:
    """What a ForecastingModule predicts on ``batch`` (in eval mode): ``trajectories [N, K, F, 2]`` and
    ``probabilities [N, K]`` (:meth:`forecast`, every agent, relative to the scene's origin), and the
    submitted agents' world-frame ``world_trajectories [A, K, F, 2]`` / ``world_probabilities [A, K]``
    (:meth:`to_predictions`, what the submission writers receive)."""
    module.eval()
    with torch.no_grad():
        trajectories, probabilities = module.forecast(batch)
        world = module.to_predictions(batch, trajectories, probabilities, module.submitted_agents(batch))
    found = {
        "trajectories": trajectories,
        "probabilities": probabilities,
        "world_trajectories": world.trajectories,
        "world_probabilities": world.probabilities,
    }
    return {name: value.clone() for name, value in found.items()}  # (views would save their whole storage)
