"""gamdtp.export.outputs: an exported graph's outputs in world coordinates, as the eager network's predictions."""

from __future__ import annotations

import pytest
import torch
from torch_geometric.data import Batch

from gamdtp.export import GAMDTPProgram, prepare
from gamdtp.export.outputs import world_predictions, world_trajectories
from gamdtp.network import GAMDTP
from gamdtp.prediction import output_predictions
from tests.test_network import TINY, graph, make_raw


def _program_outputs(network: GAMDTP, data) -> dict[str, torch.Tensor]:
    """What an exported graph returns for ``data``: the program it is traced from, run eagerly."""
    inputs = prepare(network.config, data)
    program = GAMDTPProgram(network, list(inputs)).eval()
    return dict(zip(program.output_names, program(*inputs.values())))


def test_world_predictions_equal_the_eager_networks() -> None:
    torch.manual_seed(0)
    network = GAMDTP(**TINY).eval()
    data = Batch.from_data_list([graph(make_raw(seed, num_agents=3 + seed)) for seed in (1, 2)])
    data.origin = torch.tensor([[1000.0, -200.0], [-50.0, 3000.0]])  # two scenes, far apart
    with torch.no_grad():
        outputs, eager = _program_outputs(network, data), network(data)
    expected = output_predictions(eager, data)
    got = world_predictions(outputs, data)
    assert got.track_ids == expected.track_ids and torch.equal(got.batch, expected.batch)
    torch.testing.assert_close(got.trajectories, expected.trajectories, atol=1e-4, rtol=0)
    torch.testing.assert_close(got.probabilities, expected.probabilities, atol=1e-5, rtol=0)
    world = world_trajectories(outputs["refinement"], data)  # [N, H, K, F, 2]
    scene = data["agent"].batch
    torch.testing.assert_close(
        world - outputs["refinement"].double(), data.origin[scene].double().view(-1, 1, 1, 1, 2).expand_as(world)
    )
    with pytest.raises(ValueError, match="lack"):
        world_predictions({"refinement": outputs["refinement"]}, data)
    with pytest.raises(ValueError, match=r"trajectories must be \[N="):
        world_trajectories(outputs["refinement"][1:], data)
