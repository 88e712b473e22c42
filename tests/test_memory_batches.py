"""Memory-bounded training batches (``data.max_batch_memory``, ``max_batch_agents``, ``max_batch_lanes``): the
scene sizes, the exact kept-bytes measurement, the memory model's fit, the batch plans (budget, equal counts per
epoch and per DDP rank, every scene once, reproducible, resumable), the over-budget policy, the datamodule's
wiring with a fit at the start of the run, and a real two-process DDP fit."""

from __future__ import annotations

import json
import math
import socket
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import torch
from fake_source import make_raw
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.strategies import DDPStrategy
from synthetic_interaction import SyntheticTrack, write_case_csv, write_lanelet2_osm
from torch_geometric.data import Batch

from datamodules.datamodule import GAMDTPDataModule
from datamodules.graph import build_graph
from datamodules.memory_batches import (
    BatchPlan,
    Limits,
    MemoryBatchLoader,
    MemoryBatchSampler,
    OverBudgetError,
    SceneCosts,
    parse_memory,
)
from datamodules.memory_sizes import (
    SIZES,
    MemoryModel,
    MemoryModelError,
    SizeSpec,
    fit_from_measurements,
    fit_memory_model,
    kept_bytes,
    module_step_bytes,
    scene_sizes,
)

GIB = 2**30


def _costs(count: int, seed: int = 0, big: float = 0.45) -> SceneCosts:
    """``count`` scenes: costs mostly 2-20 % of a 1000-byte budget, one in ten ``big`` of it."""
    rng = np.random.default_rng(seed)
    memory = rng.uniform(20, 200, count)
    memory[rng.random(count) < 0.1] = 1000 * big
    return SceneCosts(memory, rng.integers(1, 30, count).astype(float), rng.integers(5, 80, count).astype(float), 10.0)


def _epochs(plan: BatchPlan, seed: int, count: int, world_size: int = 1) -> list[list[list[list[int]]]]:
    """``count`` epochs of every rank's batches (dataset indices): ``[epoch][rank][batch]``."""
    samplers = [MemoryBatchSampler(plan, True, seed, world_size, rank) for rank in range(world_size)]
    return [[[[i for i, _ in batch] for batch in sampler] for sampler in samplers] for _ in range(count)]


def test_memory_sizes_parse_with_units_and_refuse_nonsense() -> None:
    assert parse_memory("20GiB") == 20 * GIB and parse_memory("16 GB") == 16 * 10**9 and parse_memory(1000) == 1000
    assert parse_memory("1.5gib") == int(1.5 * GIB) and parse_memory(None) is None
    for bad in ("lots", "-3GiB", 0, True, "1e400"):
        with pytest.raises(ValueError, match="data.max_batch_memory must be"):
            parse_memory(bad)
    with pytest.raises(ValueError, match="data.max_batch_agents must be a positive count, got 0"):
        Limits(agents=0)


def test_scene_sizes_count_the_edges_the_network_builds() -> None:
    """Against a brute-force count on a generated scene (agents at random positions, some invisible)."""
    graph = build_graph(make_raw("s005", num_historical_steps=6, num_future_steps=3))
    agent, h = graph["agent"], 6
    spec = SizeSpec(h, lane_radius=12.0, agent_radius=2.5, history_window=2, prediction_window=3)
    sizes = dict(zip(SIZES, scene_sizes(graph, spec)))
    visible, position, lanes = agent.visible_mask[:, :h], agent.position[:, :h], graph["lane"].position
    pairs = [(n, t) for n in range(agent.num_nodes) for t in range(h) if visible[n, t]]
    near = [
        1
        for t in range(h)
        for a in range(agent.num_nodes)
        for b in range(agent.num_nodes)
        if a != b and visible[a, t] and visible[b, t] and float((position[a, t] - position[b, t]).norm()) <= 2.5
    ]
    assert sizes["scenes"] == 1 and sizes["agent_steps"] == agent.num_nodes * h and sizes["pairs"] == len(pairs)
    assert sizes["history_edges"] == sum(visible[n, s] for n, t in pairs for s in range(max(0, t - 2), t + 1))
    assert sizes["historical_edges"] == sum(visible[n, s] for n, t in pairs for s in range(max(0, t - 3), t))
    assert sizes["agent_edges"] == len(near)
    lane_edges = sum(1 for n, t in pairs for m in range(len(lanes)) if float((position[n, t] - lanes[m]).norm()) <= 12)
    assert sizes["lane_edges"] == lane_edges and sizes["lanes"] == graph["lane"].num_nodes
    relations = sum(graph["lane", r, "lane"].edge_index.size(1) for r in ("left", "right", "predecessor", "successor"))
    assert sizes["lane_relations"] == relations and sizes["lane_pieces"] == graph["lane_piece"].num_nodes
    unbounded = dict(zip(SIZES, scene_sizes(graph, SizeSpec(h))))
    assert unbounded["lane_edges"] == len(pairs) * len(lanes) and unbounded["agent_edges"] >= len(near)


def test_kept_bytes_is_exact_without_holding_the_saved_tensors() -> None:
    x = torch.randn(1000, requires_grad=True)  # 4000 bytes

    def step() -> torch.Tensor:
        # exp saves its 4000-byte result; the three results die one after the other, so their memory can be
        # reused: each is still kept by a real backward, so each counts
        return sum((x * (i + 1)).exp().sum() for i in range(3))

    assert kept_bytes(step) == 3 * 4000
    assert kept_bytes(lambda: (x * x).sum(), exclude=[x]) == 0  # a parameter's storage is not counted
    assert kept_bytes(lambda: (x * x).sum()) == 4000  # saved twice, one storage

    held: list[torch.Tensor] = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: held.append(t) or t, lambda t: t):
        step()  # the saved tensors kept alive, as a real backward keeps them
    unique = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in held}
    assert sum(unique.values()) == kept_bytes(step)


def test_the_fit_recovers_linear_memory_and_never_under_predicts_what_it_saw() -> None:
    rng = np.random.default_rng(0)
    truth = rng.uniform(0, 500, len(SIZES))
    truth[[3, 7]] = 0.0
    rows = rng.integers(1, 400, (30, len(SIZES))).astype(float)
    measured = 1e5 + rows @ truth
    spec = SizeSpec(10)
    model = fit_memory_model(rows, measured, spec, {"module": "x"})
    np.testing.assert_allclose(model.predict(rows), measured, rtol=1e-6)
    assert all(value >= 0 for value in model.coefficients.values()) and model.margin == pytest.approx(1.0, abs=1e-6)
    noisy = measured * rng.uniform(0.95, 1.05, len(measured))
    model = fit_memory_model(rows, noisy, spec)
    assert model.margin > 1.0 and np.all(model.predict(rows) >= noisy * (1 - 1e-9))


def test_a_run_s_fit_covers_every_step_it_measured_and_reports_the_held_out_error() -> None:
    rng = np.random.default_rng(1)
    sizes = rng.integers(1, 300, (40, len(SIZES))).astype(float)
    sizes[:, 0] = 1
    noise = rng.uniform(0.97, 1.03, 10**4)
    measured: dict[tuple[int, ...], float] = {}

    def measure(batch: list[int]) -> float:
        key = tuple(batch)
        measured[key] = 5e4 + sizes[batch].sum(axis=0) @ np.arange(len(SIZES)) * 7.0 * noise[hash(key) % 10**4]
        return measured[key]

    model = fit_from_measurements(sizes, measure, SizeSpec(10))
    assert 10 < len(measured) < 30 and len(model.errors["held_out"]) == 5
    assert all(model.predict(sizes[list(key)].sum(axis=0)) >= value * (1 - 1e-9) for key, value in measured.items())
    assert max(abs(error) for error in model.errors["held_out"]) < 0.08


def test_a_memory_model_round_trips_through_json_and_bad_files_name_themselves(tmp_path: Path) -> None:
    model = MemoryModel(SizeSpec(10, 80.0, 80.0, 10, 10), {"pairs": 3.5}, 100.0, 1.02, {"module": "m"}, {"fit": [0.1]})
    model.save(tmp_path / "model.json")
    again = MemoryModel.load(tmp_path / "model.json")
    assert again == model and again.predict(np.eye(len(SIZES))[SIZES.index("pairs")]) == pytest.approx(1.02 * 103.5)
    with pytest.raises(FileNotFoundError, match=r"data.memory_model .*nothing.json: no such file"):
        MemoryModel.load(tmp_path / "nothing.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(ValueError, match="is not a gamdtp memory model"):
        MemoryModel.load(tmp_path / "other.json")


@pytest.mark.parametrize("world_size", [1, 2, 3])
def test_every_epoch_is_the_same_number_of_batches_within_budget_with_every_scene_once(world_size: int) -> None:
    costs = _costs(200)
    limits = Limits(memory=1000, agents=60, lanes=200)
    plan = BatchPlan(costs, limits, world_size=world_size)
    assert plan.count % world_size == 0 and not len(plan.skipped)
    ideal = max(costs.memory.sum() / (1000 - costs.batch_bytes), costs.agents.sum() / 60, costs.lanes.sum() / 200)
    assert plan.count < 1.5 * ideal  # next-fit in random order: batches mostly full
    for ranks in _epochs(plan, seed=1, count=4, world_size=world_size):
        assert [len(share) for share in ranks] == [plan.count // world_size] * world_size
        batches = [batch for share in ranks for batch in share]
        assert sorted(i for batch in batches for i in batch) == list(range(200))  # every scene once, one rank
        for batch in batches:
            assert costs.batch_bytes + costs.memory[batch].sum() <= limits.memory
            assert costs.agents[batch].sum() <= 60 and costs.lanes[batch].sum() <= 200


def test_epochs_differ_are_reproducible_from_the_seed_and_the_count_holds_in_awkward_cases() -> None:
    plan = BatchPlan(_costs(60), Limits(memory=1000))
    first, again, other = _epochs(plan, 5, 3), _epochs(plan, 5, 3), _epochs(plan, 6, 3)
    assert first == again and first != other and first[0] != first[1]
    for big in (0.51, 0.7, 0.95):  # scenes that pair badly: retries, then packing by decreasing cost
        awkward = BatchPlan(_costs(40, seed=2, big=big), Limits(memory=1000), world_size=2)
        for seed in range(10):
            batches = [b for epoch in _epochs(awkward, seed, 1, 2) for share in epoch for b in share]
            assert len(batches) == awkward.count and sorted(i for b in batches for i in b) == list(range(40))
    ordered = BatchPlan(_costs(30), Limits(memory=1000), shuffle=False)
    batches, _ = ordered.epoch(None)
    assert [i for batch in batches for i in batch] == list(range(30))  # unshuffled: the dataset's order


def test_too_few_scenes_for_the_ranks_leave_some_out_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    costs = SceneCosts(np.full(5, 600.0), np.ones(5), np.ones(5))  # each scene needs a batch of its own
    plan = BatchPlan(costs, Limits(memory=1000), world_size=2)
    assert plan.count == 4
    sampler = MemoryBatchSampler(plan, True, 0, 2, 0)
    assert len(list(sampler)) == 2 and len(sampler.left_out) == 1
    assert "leaves out 1 of 5 training scenes" in caplog.text
    with pytest.raises(OverBudgetError, match="5 training scenes within the batch limits cannot give each of the 8"):
        BatchPlan(costs, Limits(memory=1000), world_size=8)


def test_a_scene_over_the_budget_alone_is_an_error_or_a_counted_skip() -> None:
    costs = _costs(20)
    costs.memory[[3, 11]] = [5000.0, 2000.0]
    names = [f"case{i}" for i in range(20)]
    costs = SceneCosts(costs.memory, costs.agents, costs.lanes, costs.batch_bytes, names)
    with pytest.raises(OverBudgetError) as error:
        BatchPlan(costs, Limits(memory=1000))
    message = str(error.value)
    assert "2 of 20 training scenes exceed the batch limits on their own" in message
    assert "scene 3 (case3): 5010 bytes predicted against data.max_batch_memory 1000" in message
    assert "data.over_budget: skip" in message
    plan = BatchPlan(costs, Limits(memory=1000), over_budget="skip")
    assert plan.skipped.tolist() == [3, 11] and 3 not in plan.scenes and len(plan.scenes) == 18
    assert "2 scenes over the limits left out" in plan.describe()
    epoch = _epochs(plan, 0, 1)[0][0]
    assert sorted(i for batch in epoch for i in batch) == plan.scenes.tolist()
    with pytest.raises(OverBudgetError, match="every training scene is over the batch limits"):
        BatchPlan(costs, Limits(lanes=1), over_budget="skip")


class _Scenes(torch.utils.data.Dataset):
    """Scene ``i`` is a tensor ``[i, draw]``: ``draw`` comes from the global generator (the augmentation seed)."""

    def __init__(self, count: int) -> None:
        self.count = count

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> torch.Tensor:
        return torch.tensor([float(index), float(torch.rand(()))])


def _loader_batches(loader: MemoryBatchLoader, limit: int | None = None) -> list[torch.Tensor]:
    out = []
    for batch in loader:
        out.append(batch)
        if limit is not None and len(out) == limit:
            break
    return out


@pytest.mark.parametrize("world_size", [1, 2])
def test_the_loader_resumes_mid_epoch_exactly_on_every_rank(world_size: int) -> None:
    costs = _costs(40)
    plan = BatchPlan(costs, Limits(memory=1000), world_size=world_size)
    for rank in range(world_size):
        loader = MemoryBatchLoader(_Scenes(40), plan, True, world_size, rank, seed=7)
        full = [torch.cat(_loader_batches(loader)) for _ in range(2)]  # two uninterrupted epochs
        loader = MemoryBatchLoader(_Scenes(40), plan, True, world_size, rank, seed=7)
        _loader_batches(loader)
        part = _loader_batches(loader, 3)
        state = loader.state_dict()  # mid-epoch 2, after 3 batches
        resumed = MemoryBatchLoader(_Scenes(40), plan, True, world_size, rank, seed=99)
        resumed.load_state_dict(state)
        rest = _loader_batches(resumed)
        assert torch.equal(torch.cat(part + rest), full[1])  # same scenes, same augmentation draws
        assert len(resumed) == plan.count // world_size


def test_lightning_keeps_the_loader_under_ddp() -> None:
    plan = BatchPlan(_costs(20), Limits(memory=1000), world_size=2)
    loader = MemoryBatchLoader(_Scenes(20), plan, True, 2, 1, seed=0)
    trainer = Trainer(accelerator="cpu", devices=2, strategy="ddp", logger=False, enable_progress_bar=False)
    assert not trainer._data_connector._requires_distributed_sampler(loader)
    assert isinstance(loader.sampler, torch.utils.data.DistributedSampler)


# --- the datamodule -----------------------------------------------------------------------------------------------


def _cases(count: int) -> dict[int, list[SyntheticTrack]]:
    """Cases of 1 to 5 cars."""
    return {
        case: [
            SyntheticTrack(str(i), "car", 1, 40, (1.0 + case + 6 * i, 1.7 + 3.5 * (i % 2)), (4.0 + 0.2 * case, 0.0))
            for i in range(1 + case % 5)
        ]
        for case in range(1, count + 1)
    }


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    root = tmp_path / "interaction"
    write_lanelet2_osm(root / "maps" / "LOC.osm")
    write_case_csv(root / "cases" / "LOC_train.csv", _cases(12))
    return root


def _data(root: Path, **kwargs: object) -> GAMDTPDataModule:
    return GAMDTPDataModule(
        str(root), "interaction", train_split="cases", val_split=None, test_split=None, num_historical_steps=10,
        num_future_steps=30, preprocess_workers=0, num_visible_steps=3, cache_dir=str(root.parent / "cache"), **kwargs,
    )  # fmt: skip


class _SizedStep(LightningModule):
    """A training step that keeps exactly ``64 * pairs + 16 * lane_edges + 1000`` bytes per batch (float32 tensors
    of those lengths saved by ``exp``), with GAMDTPModule's size hyper-parameters."""

    def __init__(self, lane_radius: float = 30.0) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.weight = torch.nn.Parameter(torch.ones(()))
        self.hparams.update(num_historical_steps=10, agent_radius=30.0, history_window=4, prediction_window=4)

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        spec = SizeSpec.of_module(self, 10)
        sizes = sum(scene_sizes(scene, spec) for scene in batch.to_data_list())
        pairs, lane_edges = int(sizes[SIZES.index("pairs")]), int(sizes[SIZES.index("lane_edges")])
        parts = [torch.zeros(16 * pairs), torch.zeros(4 * lane_edges), torch.zeros(250)]
        loss = sum((part + self.weight).exp().sum() for part in parts)  # exp keeps its result, add nothing
        self.log("train_loss", loss)
        return loss

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.0)


def test_the_datamodule_fits_a_memory_model_at_the_start_and_keeps_it(root: Path, tmp_path: Path) -> None:
    module = _SizedStep()
    data = _data(root, max_batch_memory=40_000, max_batch_agents=6)
    trainer = Trainer(
        accelerator="cpu", max_epochs=1, logger=False, enable_progress_bar=False, default_root_dir=tmp_path
    )
    data.trainer = trainer
    trainer.strategy.connect(module)
    data.prepare_data()
    data.setup("fit")
    loader = data.train_dataloader()
    assert isinstance(loader, MemoryBatchLoader)
    plan = data.batch_plans[1]
    stored = list((tmp_path / "cache" / "memory_models").glob("memory_model-*.json"))
    assert len(stored) == 1
    model = MemoryModel.load(stored[0])
    assert max(abs(e) for e in model.errors["held_out"]) < 1e-6 and model.identity["hparams"]["lane_radius"] == 30.0
    epoch = [[int(i) for i, _ in batch] for batch in loader.resumable_sampler]
    assert len(epoch) == plan.count == len(loader) and plan.count < 12
    spec = SizeSpec.of_module(module, 10)
    for batch in epoch:  # every batch's real step within the budget, as predicted; its agents within the cap
        graphs = [data.eval_transform()(data.datasets["train"].get(i)) for i in batch]
        measured = module_step_bytes(module, Batch.from_data_list(graphs))
        assert measured <= 40_000 and sum(g["agent"].num_nodes for g in graphs) <= 6
        assert model.predict(sum(scene_sizes(g, spec) for g in graphs)) == pytest.approx(measured, rel=1e-6)
    again = _data(root, max_batch_memory=40_000, max_batch_agents=6)
    again.trainer = trainer
    again.setup("fit")
    again.train_dataloader()
    assert again.batch_plans[1].digest() == plan.digest()  # the kept model and sizes: the same plan
    other = _SizedStep(lane_radius=10.0)
    trainer.strategy.connect(other)
    again.batch_plans.clear()
    again.train_dataloader()
    assert len(list((tmp_path / "cache" / "memory_models").glob("*.json"))) == 2  # another model, another fit


def test_memory_options_that_cannot_work_are_refused(root: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="data.over_budget must be one of"):
        _data(root, max_batch_memory="1GiB", over_budget="drop")
    with pytest.raises(ValueError, match="data.memory_model m.json is read only with data.max_batch_memory"):
        _data(root, memory_model="m.json")
    with pytest.raises(ValueError, match="do not combine with data.part_weights or data.epoch_samples"):
        _data(root, max_batch_agents=4, epoch_samples=3)
    data = _data(root, max_batch_memory="1GiB")
    data.prepare_data()
    data.setup("fit")
    with pytest.raises(ValueError, match="data.max_batch_memory needs a memory model: set data.memory_model"):
        data.train_dataloader()
    model = MemoryModel(SizeSpec(10, 30.0, 30.0, 4, 4), {"pairs": 100.0}, 0.0)
    model.save(tmp_path / "m.json")
    data = _data(root, max_batch_memory=3000, memory_model=str(tmp_path / "m.json"))
    data.setup("fit")
    with pytest.raises(OverBudgetError, match="raise the limits, or set data.over_budget: skip"):
        data.train_dataloader()  # a 5-car case: 40 pairs x 100 bytes
    data = _data(root, max_batch_memory=3000, memory_model=str(tmp_path / "m.json"), over_budget="skip")
    data.setup("fit")
    assert len(data.train_dataloader().plan.skipped) > 0
    trainer = Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, default_root_dir=tmp_path)
    data.trainer = trainer
    trainer.strategy.connect(_SizedStep(lane_radius=50.0))
    data.batch_plans.clear()
    with pytest.raises(
        ValueError, match=r"was fit for sizes .*lane_radius=30.0.*but this model's are .*lane_radius=50"
    ):
        data.train_dataloader()


TINY = {"hidden_dim": 8, "num_heads": 1, "num_rep": 1, "num_modes": 2, "history_window": 4, "prediction_window": 4}


@pytest.mark.slow
def test_fit_resumed_mid_epoch_ends_with_the_uninterrupted_weights(root: Path, tmp_path: Path) -> None:
    from lightning.pytorch.callbacks import ModelCheckpoint

    from gamdtp.model import GAMDTPModule
    from gamdtp.random_state import RandomStateCheckpoint

    model_file = tmp_path / "memory.json"
    MemoryModel(SizeSpec(10, 50.0, 50.0, 4, 4), {"pairs": 100.0, "lanes": 10.0}, 500.0).save(model_file)

    def fit(folder: Path, ckpt_path: str | None = None) -> tuple[GAMDTPModule, GAMDTPDataModule]:
        torch.manual_seed(3)
        model = GAMDTPModule(
            dataset="interaction", num_historical_steps=10, num_future_steps=30, dropout=0.2, max_epochs=2,
            warmup_epochs=1, mamba_kwargs={"d_state": 4, "head_dim": 8}, **TINY,
        )  # fmt: skip
        data = _data(root, max_batch_memory=9000, memory_model=str(model_file), flip_p=0.5, agent_occlusion_ratio=0.3)
        trainer = Trainer(
            accelerator="cpu", max_epochs=2, logger=False, enable_progress_bar=False, enable_model_summary=False,
            default_root_dir=folder, limit_val_batches=0,
            callbacks=[
                ModelCheckpoint(dirpath=folder / "ckpt", every_n_train_steps=3, save_top_k=-1, filename="{step}"),
                RandomStateCheckpoint(),
            ],
        )  # fmt: skip
        trainer.fit(model, datamodule=data, ckpt_path=ckpt_path, weights_only=True)
        return model, data

    full, data = fit(tmp_path / "full")
    count = data.batch_plans[1].count
    assert 3 < count < 12  # several scenes per batch, and more than one checkpoint interval per epoch
    step = count + 1  # a checkpoint in the middle of epoch 2
    step = next(s for s in range(step, 2 * count) if s % 3 == 0)
    resumed, _ = fit(tmp_path / "resumed", str(tmp_path / "full" / "ckpt" / f"step={step}.ckpt"))
    expected = full.state_dict()
    for name, value in resumed.state_dict().items():
        torch.testing.assert_close(value, expected[name], rtol=0, atol=1e-6, msg=name)


class _Recorder(LightningModule):
    """Records the scenes of every training batch on its rank (a file per rank), with a real gradient all-reduce."""

    def __init__(self, folder: str) -> None:
        super().__init__()
        self.folder = folder
        self.weight = torch.nn.Parameter(torch.ones(()))
        self.seen: list[list[str]] = []

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        self.seen.append(list(batch.scenario_id))
        return self.weight * batch["agent"].position.abs().mean()

    def on_train_epoch_end(self) -> None:
        path = Path(self.folder) / f"rank{self.global_rank}-epoch{self.current_epoch}.json"
        path.write_text(json.dumps(self.seen))
        self.seen = []

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.01)


@pytest.mark.slow
def test_ddp_ranks_train_equal_batches_using_every_scene_once(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two real processes (gloo): the costs read by rank 0 and broadcast, every rank the same number of batches
    (the all-reduce of every step completes: unequal counts would stall it, here failing after the 60 s timeout),
    every scene once per epoch over the ranks."""
    with socket.socket() as probe:  # a free port of this test's own (Lightning would reuse a MASTER_PORT left set)
        probe.bind(("127.0.0.1", 0))
        monkeypatch.setenv("MASTER_PORT", str(probe.getsockname()[1]))
    model_file = tmp_path / "memory.json"
    MemoryModel(SizeSpec(10), {"pairs": 100.0}, 0.0).save(model_file)  # _Recorder has no radii: all pairs count
    data = _data(root, max_batch_memory=9000, memory_model=str(model_file))
    data.prepare_data()
    trainer = Trainer(
        accelerator="cpu", devices=2, strategy=DDPStrategy(start_method="fork", timeout=timedelta(seconds=60)),
        max_epochs=2, logger=False, enable_progress_bar=False,
        enable_model_summary=False, enable_checkpointing=False, default_root_dir=tmp_path, limit_val_batches=0,
    )  # fmt: skip
    trainer.fit(_Recorder(str(tmp_path)), datamodule=data)
    for epoch in range(2):
        ranks = [json.loads((tmp_path / f"rank{r}-epoch{epoch}.json").read_text()) for r in range(2)]
        assert len(ranks[0]) == len(ranks[1]) > 1
        scenes = [scene for share in ranks for batch in share for scene in batch]
        assert sorted(scenes) == sorted(set(scenes)) and len(scenes) == 12
    assert math.isfinite(float(trainer.callback_metrics.get("train_loss", 0.0)))


def test_the_cli_reports_an_over_budget_scene_or_a_bad_memory_model_in_one_line() -> None:
    from gamdtp.cli import _user_error

    for error in (OverBudgetError("1 of 3 training scenes exceed the batch limits"), MemoryModelError("bad model")):
        user_error = _user_error(error, [])
        assert user_error is not None and str(user_error) == str(error)


def test_gpu_budgets_and_the_offline_fit_hold_out_the_scenes_they_were_not_fit_on() -> None:
    from gamdtp.memory_model import GIB, fit_and_hold_out, max_batch_memory, scenes_per_batch

    assert max_batch_memory(24 * GIB, 6_079_852) / GIB == pytest.approx(19.48, abs=0.01)
    model = MemoryModel(SizeSpec(10), {"pairs": 1000.0}, 500.0)
    assert scenes_per_batch(model, np.eye(len(SIZES))[SIZES.index("pairs")] * 10, 10_500) == 1
    rng = np.random.default_rng(3)
    sizes = rng.integers(1, 300, (20, len(SIZES))).astype(float)
    sizes[:, 0] = 1
    seen: list[list[int]] = []

    def measure(batch: list[int]) -> float:
        seen.append(list(batch))
        return 1e4 + sizes[batch].sum(axis=0) @ np.linspace(1.0, 9.0, len(SIZES))

    fit_scenes = list(range(0, 20, 2))
    _, held = fit_and_hold_out(sizes, measure, SizeSpec(10), fit_scenes)
    assert all(i % 2 for batch in held["batches"] for i in batch) and len(held["batches"]) == 10 + 4
    assert max(abs(error) for error in held["errors"]) < 1e-6
