"""The benchmark registries: the data side (datamodules.benchmarks) and the model side (gamdtp.benchmarks)
hold the same datasets, every entry is complete, and the code that used to list datasets reads them."""

from __future__ import annotations

import inspect
import typing
from pathlib import Path

import pytest
import torch
from raw_scenarios import hand_made_raw
from torchmetrics import Metric

from datamodules import benchmarks as data_side
from datamodules.graph import build_graph
from datamodules.preprocess import build_parser
from datamodules.sources import ScenarioSource
from datamodules.transforms import TargetBuilder
from gamdtp import benchmarks as model_side
from gamdtp.submission.writer import SubmissionWriter

NAMES = list(data_side.BENCHMARKS)


def test_the_two_registries_hold_the_same_datasets() -> None:
    assert NAMES == list(model_side.BENCHMARKS)
    assert sorted(NAMES) == ["argoverse1", "av2", "interaction"]


@pytest.mark.parametrize("name", NAMES)
def test_every_data_entry_is_complete(name: str) -> None:
    record = data_side.BENCHMARKS[name]
    assert record.name == name == record.source.dataset and record.title
    assert issubclass(record.source, ScenarioSource) and not inspect.isabstract(record.source)
    assert record.num_historical_steps > 0 and record.num_future_steps > 0
    assert 1 <= record.num_visible_steps <= record.num_historical_steps
    keywords = inspect.signature(record.source.__init__).parameters
    flags = {action.dest for action in build_parser()._actions}
    for option in (*data_side.STEP_OPTIONS, *record.source_options):
        assert option in keywords or option in data_side.STEP_OPTIONS, f"{name}: the source takes no {option!r}"
        assert option in flags, f"{name}: gamdtp preprocess has no flag for {option!r}"
    source = data_side.make_source(name, "/nonexistent", "train")
    assert (source.num_historical_steps, source.num_future_steps) == (
        record.num_historical_steps,
        record.num_future_steps,
    )


@pytest.mark.parametrize("name", NAMES)
def test_every_model_entry_is_complete(name: str) -> None:
    record = model_side.BENCHMARKS[name]
    assert record.name == name and record.data is data_side.BENCHMARKS[name]
    metrics = model_side.load(record.metrics)()
    assert metrics and all(isinstance(metric, Metric) for metric in metrics.values())
    writer = model_side.load(record.writer)
    assert issubclass(writer, SubmissionWriter) and writer.dataset == name
    assert callable(model_side.load(record.write))
    assert list(inspect.signature(model_side.load(record.check)).parameters)[:3] == ["path", "num_modes", "expected"]
    assert Path(record.submission_file).suffix in record.submission_suffixes
    assert record.num_modes is None or record.num_modes >= 1
    masks = typing.get_args(model_side.AgentMask)
    assert record.scored_agents in masks and record.submitted_agents and set(record.submitted_agents) <= set(masks)


def test_agent_masks_are_graph_fields() -> None:
    """The masks a record may name exist on every built graph."""
    agent = build_graph(hand_made_raw())["agent"]
    for mask in typing.get_args(model_side.AgentMask):
        assert agent[mask].dtype == torch.bool and agent[mask].shape == (agent.num_nodes,)


def test_submission_suffixes_name_one_format_each() -> None:
    suffixes = [suffix for record in model_side.BENCHMARKS.values() for suffix in record.submission_suffixes]
    assert len(suffixes) == len(set(suffixes))


def test_a_name_registers_once() -> None:
    with pytest.raises(ValueError, match="already registered"):
        data_side.register(data_side.BENCHMARKS["av2"])
    with pytest.raises(ValueError, match="already registered"):
        model_side.register(model_side.BENCHMARKS["av2"])


def test_unknown_datasets_name_the_registered_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown dataset 'waymo'.*argoverse1"):
        data_side.data_benchmark("waymo")
    with pytest.raises(ValueError, match=r"unknown dataset 'waymo'.*interaction"):
        model_side.benchmark("waymo")


def test_preprocess_option_scopes_come_from_the_registry(capsys: pytest.CaptureFixture[str]) -> None:
    """``--map-radius`` belongs to argoverse1 alone, as its record says."""
    from datamodules.preprocess import main

    with pytest.raises(SystemExit):
        main(["--dataset", "av2", "--root", "/nonexistent", "--split", "train", "--map-radius", "3"])
    assert "--map-radius applies to argoverse1 only, not av2" in capsys.readouterr().err


SUBMITTED = {"argoverse1": "focal", "av2": "scored or focal", "interaction": "scored or focal"}
"""The leaderboards' agents: AV1 the focal agent; AV2 the scored and focal tracks; INTERACTION every
``track_to_predict`` agent, the ego included."""
SCORED = {"argoverse1": "focal", "av2": "focal", "interaction": "scored"}
"""The agents the metrics read: the focal agent (single-agent benchmarks), the scored agents (joint)."""


@pytest.mark.parametrize("name", NAMES)
def test_submitted_and_scored_agents_are_the_benchmarks(name: str) -> None:
    """The agents a model of each dataset submits and scores, from the graph's focal and scored marks."""
    from gamdtp.baselines import ConstantVelocity
    from gamdtp.evaluation import evaluated_agents

    raw = hand_made_raw()
    data = TargetBuilder(1)(build_graph(raw))
    agent = data["agent"]
    agent.scored_mask = ~agent.focal_mask  # every other agent scored, the focal one not: the rules differ
    focal, scored = agent.focal_mask, agent.scored_mask
    rules = {"focal": focal, "scored": scored, "scored or focal": scored | focal}
    current = agent.visible_mask[:, raw.num_historical_steps - 1]
    has_target = agent.target_mask[:, -1].any(-1)
    assert len({tuple((rule & current & has_target).tolist()) for rule in rules.values()}) == 3
    model = ConstantVelocity(dataset=name, num_historical_steps=raw.num_historical_steps)
    assert torch.equal(model.submitted_agents(data), rules[SUBMITTED[name]] & current)
    assert torch.equal(evaluated_agents(data, name), rules[SCORED[name]] & current & has_target)
