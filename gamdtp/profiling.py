"""``gamdtp profile``: the size, FLOPs, memory and latency of a configured network on real scenes.

    gamdtp profile --config configs/av2.yaml --data.root /path/to/av2 --num-scenes 8

builds the model and the datamodule from ``--config`` exactly as ``gamdtp fit`` does (any ``--model.*`` /
``--data.*`` override too; ``--ckpt_path`` loads a checkpoint's network), reads ``--num-scenes`` scenes of the
configured training and validation splits straight from the raw files (evenly spaced over the splits, nothing
is written to the cache) and measures each scene alone (a batch of one, without augmentation):

* ``flops_forward``: the FLOPs of an inference forward (``eval``, ``no_grad``) counted by
  :class:`torch.utils.flop_counter.FlopCounterMode`: the matrix products (``mm``, ``bmm``, ``addmm``,
  convolutions, attention kernels), the convention of model FLOP utilisation; ``flops_train``: the same for a
  training step (forward in ``train`` mode, the module's loss, backward; the optimiser's update is elementwise);
* ``elementwise_forward`` / ``elementwise_train``: an approximate count of the other arithmetic
  (:class:`ElementwiseCounter`: one per output element of each pointwise operator, one per input element of
  each reduction and scatter), which a sparse graph network spends on its edges;
* ``kept_bytes``: what a training forward and its loss leave allocated for the backward (the activations kept),
  ``peak_bytes``: the most a whole training step (forward, loss, backward, AdamW) holds above what it started
  with (gradients included); on CPU both from the profiler's allocation records (exact, free of the allocator's
  noise), on CUDA from the caching allocator's counters (:func:`step_memory`);
* ``forward_ms`` / ``train_ms``: the least of ``--repeats`` eager calls (after one warm-up step); with
  ``--compile`` also the forward with the Mamba2 layers ``torch.compile``'d (:mod:`gamdtp.compile`; the
  warm-up's seconds recorded), with ``--export onnx|pt2`` the exported graph (:mod:`gamdtp.export`);
* the scene's size: agents, lanes, lane pieces and the lane graph's edges.

It prints a table (median, 99th percentile and largest over the scenes) and writes everything as JSON
(:data:`SCHEMA`; default ``<trainer.default_root_dir>/profile.json``), with the model FLOP utilisation of a
training step: ``flops_train / train step time / peak``, the peak being ``--peak-tflops`` or, on a CPU, the
estimate :func:`cpu_peak_flops` (threads x clock x fp32 FLOPs per cycle of the vector units cpuinfo names).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import platform
import re
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import Tensor, nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode
from torch_geometric.data import Batch, HeteroData

SCHEMA = "gamdtp.profile/1"
"""The ``schema`` field of the JSON file; a change of its keys is a new version (tests/test_profile.py)."""
SCENE_FIELDS = (
    "split",
    "key",
    "agents",
    "lanes",
    "lane_pieces",
    "lane_edges",
    "flops_forward",
    "flops_train",
    "elementwise_forward",
    "elementwise_train",
    "kept_bytes",
    "peak_bytes",
    "forward_ms",
    "train_ms",
    "mfu_train",
)
"""The keys of each scene's record; every numeric one but ``split`` / ``key`` is summarised."""
SUMMARY_STATISTICS = ("median", "p99", "max")
_BACKWARD_MARK = "gamdtp.profile.backward"
_REDUCING = frozenset({"scatter_add", "scatter_add_", "scatter_reduce", "scatter_reduce_", "index_add", "index_add_"})
T = TypeVar("T")


# --- counting -----------------------------------------------------------------------------------------------


class ElementwiseCounter(TorchDispatchMode):
    """Counts the arithmetic outside matrix products, approximately: one operation per output element of every
    pointwise operator (``torch.Tag.pointwise``: add, mul, exp, where, ...), one per input element of every
    reduction (``torch.Tag.reduction``: sum, amax, ...) and of every scatter / index reduction (PyG's message
    aggregation and softmax). Norm and softmax kernels and data movement (copies, gathers) count nothing."""

    def __init__(self) -> None:
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001, ANN204 - the dispatch protocol
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        tags = func.tags
        if torch.Tag.pointwise in tags:
            self.total += sum(t.numel() for t in _tensors(out))
        elif torch.Tag.reduction in tags:
            self.total += args[0].numel() if isinstance(args[0], Tensor) else 0
        elif func.__name__.split(".")[0] in _REDUCING:  # (self, dim, index, src / source, ...)
            source = args[3] if len(args) > 3 else kwargs.get("src", kwargs.get("source"))
            self.total += source.numel() if isinstance(source, Tensor) else 0
        return out


def _tensors(value: object) -> Iterator[Tensor]:
    if isinstance(value, Tensor):
        yield value
    elif isinstance(value, (tuple, list)):
        for item in value:
            yield from _tensors(item)


@dataclass(frozen=True)
class OperationCount:
    """What :func:`count_operations` counted: ``flops`` (matrix products, :class:`FlopCounterMode`) and
    ``elementwise`` (:class:`ElementwiseCounter`)."""

    flops: int
    elementwise: int


def count_operations(fn: Callable[[], T]) -> tuple[T, OperationCount]:
    """``fn()`` and the operations it ran (forward and, if ``fn`` calls it, backward)."""
    counter = FlopCounterMode(display=False)
    elementwise = ElementwiseCounter()
    with counter, elementwise:
        result = fn()
    return result, OperationCount(int(counter.get_total_flops()), elementwise.total)


def parameter_counts(module: nn.Module) -> dict[str, Any]:
    """``{"total", "trainable", "modules": {child name: count}}``: the parameters of ``module`` and of each of its
    top-level children (a parameter held by ``module`` itself is listed under its own name)."""
    modules = {name: sum(p.numel() for p in child.parameters()) for name, child in module.named_children()}
    modules.update({name: p.numel() for name, p in module.named_parameters(recurse=False)})
    return {
        "total": sum(p.numel() for p in module.parameters()),
        "trainable": sum(p.numel() for p in module.parameters() if p.requires_grad),
        "modules": modules,
    }


# --- memory -------------------------------------------------------------------------------------------------


def _events(nodes: Sequence[Any]) -> Iterator[Any]:
    for node in nodes:
        yield node
        yield from _events(node.children)


def _allocation_trace(fn: Callable[[], T]) -> tuple[T, list[tuple[int, int]], dict[str, int]]:
    """``fn()``, every CPU allocation (+bytes) and free (-bytes) it made in time order ``(ns, bytes)``, and the
    start times of the ``record_function`` marks it entered (the profiler's allocation records)."""
    from torch._C._profiler import _EventType
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        result = fn()
    events = list(_events(prof.profiler.kineto_results.experimental_event_tree()))
    allocations = sorted(
        (event.start_time_ns, event.extra_fields.alloc_size)
        for event in events
        if event.tag == _EventType.Allocation and event.extra_fields.device.type == "cpu"
    )
    marks = {event.name: event.start_time_ns for event in events if event.name.startswith("gamdtp.profile.")}
    return result, allocations, marks


def kept_bytes(fn: Callable[[], object], device: torch.device | str = "cpu") -> int:
    """Bytes that ``fn()`` leaves allocated while its result is alive (allocated minus freed), e.g. a training
    forward and its loss: the activations kept for the backward. Exact: the profiler's allocation records on
    CPU, the caching allocator's count of allocated bytes on CUDA."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        before = torch.cuda.memory_allocated(device)
        result = fn()
        torch.cuda.synchronize(device)
        kept = torch.cuda.memory_allocated(device) - before
        del result
        return kept
    result, allocations, _ = _allocation_trace(fn)
    del result
    return sum(size for _, size in allocations)


@dataclass(frozen=True)
class StepMemory:
    """The memory of one training step (bytes): ``kept`` for the backward when the loss is computed, ``peak``
    above the step's start at any moment of forward, loss, backward and optimiser update."""

    kept: int
    peak: int


# --- the training step --------------------------------------------------------------------------------------


class TrainingStep:
    """One optimiser step of a :class:`gamdtp.model.GAMDTPModule` as ``fit`` takes it, without a trainer: the
    module's ``training_step`` (forward in ``train`` mode and its loss, with its ``loss_agents`` rule), backward,
    AdamW over the module's parameter groups (:func:`gamdtp.optim.parameter_groups`) at the module's ``lr``.

    ``autocast``: a dtype for :func:`torch.autocast` around the forward and loss (``torch.bfloat16``: what
    ``precision: bf16-mixed`` runs), ``None`` for full precision."""

    def __init__(self, module: nn.Module, autocast: torch.dtype | None = None) -> None:
        from gamdtp.optim import parameter_groups

        self.module = module
        hparams = getattr(module, "hparams", {})
        groups = parameter_groups(module, hparams.get("weight_decay", 1e-4))
        self.optimizer = torch.optim.AdamW(groups, lr=hparams.get("lr", 3e-4))
        self.autocast = autocast

    @property
    def device(self) -> torch.device:
        return next(self.module.parameters()).device

    def loss(self, data: HeteroData) -> Tensor:
        """The training forward and loss (a scalar) of ``data``; the gradients of the last step are dropped."""
        self.module.train()
        self.optimizer.zero_grad(set_to_none=True)
        context = (
            torch.autocast(self.device.type, dtype=self.autocast)
            if self.autocast is not None
            else contextlib.nullcontext()
        )
        with warnings.catch_warnings(), context:
            warnings.filterwarnings("ignore", message=r".*self\.log\(\)")  # no trainer: Lightning's log is a no-op
            return self.module.training_step(data, 0)

    def finish(self, loss: Tensor) -> None:
        """Backward of ``loss`` and the optimiser's update."""
        loss.backward()
        self.optimizer.step()

    def __call__(self, data: HeteroData) -> float:
        loss = self.loss(data)
        self.finish(loss)
        return float(loss.detach())

    def state_bytes(self) -> dict[str, int]:
        """Bytes of what a step starts with: the parameters and the optimiser's state (after one step)."""
        parameters = sum(p.numel() * p.element_size() for p in self.module.parameters())
        state = sum(
            value.numel() * value.element_size()
            for entry in self.optimizer.state.values()
            for value in entry.values()
            if isinstance(value, Tensor)
        )
        return {"parameters": parameters, "optimizer": state}


def step_memory(step: TrainingStep, data: HeteroData) -> StepMemory:
    """The kept and peak bytes of one training step of ``step`` on ``data`` (see :class:`StepMemory`)."""
    device = step.device
    step.optimizer.zero_grad(set_to_none=True)  # the step starts without gradients, and frees none in the record
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        loss = step.loss(data)
        torch.cuda.synchronize(device)
        kept = torch.cuda.memory_allocated(device) - before
        step.finish(loss)
        del loss
        torch.cuda.synchronize(device)
        return StepMemory(kept, torch.cuda.max_memory_allocated(device) - before)
    from torch.profiler import record_function

    def run() -> None:
        loss = step.loss(data)
        with record_function(_BACKWARD_MARK):
            pass
        step.finish(loss)

    _, allocations, marks = _allocation_trace(run)
    backward = marks[_BACKWARD_MARK]
    kept = sum(size for at, size in allocations if at < backward)
    held, peak = 0, 0
    for _, size in allocations:
        held += size
        peak = max(peak, held)
    return StepMemory(kept, peak)


# --- scenes -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scene:
    """One scene to measure: its split and key, and its graph as a batch of one (targets built)."""

    split: str
    key: str
    data: Batch


def scene_size(data: HeteroData) -> dict[str, int]:
    """Agents, lanes, lane pieces and lane-graph edges (every lane-to-lane relation) of a scene."""
    lane_edges = sum(
        int(data[edge_type].edge_index.size(1))
        for edge_type in data.edge_types
        if edge_type[0] == "lane" and edge_type[2] == "lane"
    )
    pieces = int(data["lane_piece"].num_nodes) if "lane_piece" in data.node_types else 0
    return {
        "agents": int(data["agent"].num_nodes),
        "lanes": int(data["lane"].num_nodes),
        "lane_pieces": pieces,
        "lane_edges": lane_edges,
    }


def read_scenes(
    datamodule: Any, count: int, roles: Sequence[str] = ("train", "val")
) -> tuple[list[Scene], list[dict[str, str]]]:
    """Up to ``count`` scenes of the datamodule's ``roles`` (their parts in order, a split whose folder is missing
    left out), evenly spaced over all their scenarios, read from the raw files and built as in the cache
    (:func:`datamodules.graph.build_graph`) with the evaluation transform (targets, no augmentation). Also
    returns ``[{"key", "reason"}]`` for the scenarios that could not be read or were skipped.

    Raises:
        FileNotFoundError: none of the roles has a split folder with a scenario (names the folders).
    """
    from datamodules.errors import ScenarioReadError, ScenarioSkipped
    from datamodules.graph import build_graph

    keys: list[tuple[Any, str]] = []
    looked: list[str] = []
    for role in roles:
        for part in datamodule.parts(role):
            source = datamodule.part_source(part)
            looked.append(str(source.split_dir))
            if source.split_dir.is_dir():
                keys += [(source, key) for key in source.keys()]
    if not keys:
        raise FileNotFoundError(
            f"no scenario to profile in {', '.join(looked) or 'no configured split'}; set --data.root to the "
            f"{datamodule.dataset} folder (or --data.train_split / --data.val_split to split folders that exist)"
        )
    step = len(keys) / count
    chosen = keys if count >= len(keys) else [keys[int(i * step)] for i in range(count)]
    transform = datamodule.eval_transform()
    scenes: list[Scene] = []
    skipped: list[dict[str, str]] = []
    groups: dict[tuple[int, str], tuple[Any, list[str]]] = {}  # read_many reads the keys of one group (file)
    for source, key in chosen:
        groups.setdefault((id(source), source.group(key)), (source, []))[1].append(key)
    for source, group_keys in groups.values():
        for key, raw in source.read_many(group_keys):
            if isinstance(raw, (ScenarioReadError, ScenarioSkipped)):
                skipped.append({"key": key, "reason": " ".join(str(raw).split())})
                continue
            try:
                graph = build_graph(raw)
            except (ScenarioReadError, ScenarioSkipped) as error:
                skipped.append({"key": key, "reason": " ".join(str(error).split())})
                continue
            scenes.append(Scene(source.split, key, Batch.from_data_list([transform(graph)])))
    return scenes, skipped


# --- timing and utilisation ---------------------------------------------------------------------------------


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def least_ms(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """The least wall time (ms) of ``repeats`` calls of ``fn`` (CUDA work waited for)."""
    best = math.inf
    for _ in range(max(1, repeats)):
        _synchronize(device)
        start = time.perf_counter()
        fn()
        _synchronize(device)
        best = min(best, 1e3 * (time.perf_counter() - start))
    return best


def _forward(net: nn.Module, data: HeteroData) -> Callable[[], object]:
    def run() -> object:
        net.eval()
        with torch.no_grad():
            return net(data)

    return run


_VECTOR_FLOPS = (  # fp32 FLOPs per cycle and core: two FMA units x lanes x 2 (multiply and add)
    ("avx512f", 64, "AVX-512, 2 FMA units"),
    ("avx2", 32, "AVX2 + FMA, 2 FMA units"),
    ("avx", 16, "AVX, no FMA"),
    ("sse2", 8, "SSE2"),
)


def cpu_peak_flops(threads: int, cpuinfo: str | None = None) -> tuple[float, str] | None:
    """An estimate of the fp32 peak (FLOP/s) of ``threads`` cores of this CPU and how it was made: the cores'
    clock (``cpu MHz`` of ``/proc/cpuinfo``, the nominal clock on a virtual machine) times the FLOPs per cycle
    of the widest vector unit its flags name (two FMA units assumed, as on current x86 server cores); ``None``
    without a ``/proc/cpuinfo``. Pass ``--peak-tflops`` for a vendor's figure."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return None
    clock = re.search(r"^cpu MHz\s*:\s*([\d.]+)", cpuinfo, flags=re.M)
    flags = re.search(r"^flags\s*:\s*(.*)$", cpuinfo, flags=re.M)
    if clock is None or flags is None:
        return None
    names = set(flags.group(1).split())
    for flag, per_cycle, unit in _VECTOR_FLOPS:
        if flag in names and (flag != "avx2" or "fma" in names):
            ghz = float(clock.group(1)) / 1e3
            return (
                threads * ghz * 1e9 * per_cycle,
                f"{threads} core(s) x {ghz:.2f} GHz x {per_cycle} FLOP/cycle ({unit})",
            )
    return None


# --- the profile --------------------------------------------------------------------------------------------


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0-100) of ``values``, linearly interpolated (numpy's default)."""
    ordered = sorted(values)
    position = (len(ordered) - 1) * q / 100
    low = math.floor(position)
    high = min(low + 1, len(ordered) - 1)
    return ordered[low] + (ordered[high] - ordered[low]) * (position - low)


def summarise(scenes: Sequence[dict[str, Any]]) -> dict[str, dict[str, float | None]]:
    """Per numeric scene field: ``median``, ``p99`` and ``max`` over the scenes (``None`` where no scene has it)."""
    summary: dict[str, dict[str, float | None]] = {}
    for name in SCENE_FIELDS[2:]:
        values = [scene[name] for scene in scenes if scene.get(name) is not None]
        if not values:
            summary[name] = dict.fromkeys(SUMMARY_STATISTICS)
            continue
        summary[name] = {"median": percentile(values, 50), "p99": percentile(values, 99), "max": max(values)}
    return summary


def profile_scene(step: TrainingStep, scene: Scene, repeats: int, peak_flops: float | None) -> dict[str, Any]:
    """The record of one scene (:data:`SCENE_FIELDS`): timings first, then the counted and the profiled runs."""
    net, device = step.module.net, step.device
    data = scene.data.to(device)
    forward = _forward(net, data)
    forward_ms = least_ms(forward, repeats, device)
    train_ms = least_ms(lambda: step(data), repeats, device)
    _, forward_ops = count_operations(forward)
    _, train_ops = count_operations(lambda: step(data))
    memory = step_memory(step, data)
    mfu = train_ops.flops / (train_ms / 1e3) / peak_flops if peak_flops else None
    return {
        "split": scene.split,
        "key": scene.key,
        **scene_size(scene.data),
        "flops_forward": forward_ops.flops,
        "flops_train": train_ops.flops,
        "elementwise_forward": forward_ops.elementwise,
        "elementwise_train": train_ops.elementwise,
        "kept_bytes": memory.kept,
        "peak_bytes": memory.peak,
        "forward_ms": forward_ms,
        "train_ms": train_ms,
        "mfu_train": mfu,
    }


def compiled_latency(net: nn.Module, scenes: Sequence[Scene], repeats: int, device: torch.device) -> dict[str, Any]:
    """Forward latency with the Mamba2 layers ``torch.compile``'d (a copy of ``net``): the warm-up over every
    scene's shapes (seconds) and each scene's least time; ``{"error": ...}`` where compiling fails or there is
    nothing to compile."""
    from gamdtp.compile import compile_mamba_layers

    compiled = copy.deepcopy(net)
    if compile_mamba_layers(compiled) == 0:
        return {"error": "the network has no Mamba2 layer to compile"}
    graphs = [scene.data.to(device) for scene in scenes]
    start = time.perf_counter()
    try:
        for data in graphs:
            _forward(compiled, data)()
    except Exception as error:  # noqa: BLE001 - any compiler failure means "not available here", said in one line
        return {"error": f"torch.compile failed: {' '.join(str(error).split())[:300]}"}
    warmup = time.perf_counter() - start
    times = [least_ms(_forward(compiled, data), repeats, device) for data in graphs]
    return {"warmup_s": warmup, "ms": times, **_ms_summary(times)}


def exported_latency(net: nn.Module, scenes: Sequence[Scene], repeats: int, format: str) -> dict[str, Any]:
    """Latency of the network exported as ``format`` (``onnx`` / ``pt2``, :func:`gamdtp.export.export_network`,
    in a temporary folder) on the prepared inputs of each scene (CPU); ``{"error": ...}`` where it cannot be
    exported or run here."""
    from gamdtp.export.formats import ExportedGAMDTP, export_network
    from gamdtp.export.inputs import check_exportable, prepare

    cpu_net = copy.deepcopy(net).cpu().eval()
    try:
        check_exportable(cpu_net.config)
        with tempfile.TemporaryDirectory() as folder:
            start = time.perf_counter()
            path = export_network(cpu_net, format, Path(folder) / f"gamdtp.{format}")
            export_s = time.perf_counter() - start
            runner = ExportedGAMDTP(path, threads=torch.get_num_threads())
            inputs = [prepare(cpu_net.config, scene.data) for scene in scenes]
            times = [least_ms(lambda x=x: runner.run(x), repeats, torch.device("cpu")) for x in inputs]
    except Exception as error:  # noqa: BLE001 - a missing runtime or an unexportable setting: one line
        return {"error": f"{format} export failed: {' '.join(str(error).split())[:300]}"}
    return {"format": format, "export_s": export_s, "ms": times, **_ms_summary(times)}


def _ms_summary(times: Sequence[float]) -> dict[str, float]:
    return {"median": percentile(times, 50), "p99": percentile(times, 99)}


def profile_module(
    module: nn.Module,
    scenes: Sequence[Scene],
    *,
    repeats: int = 1,
    peak_flops: float | None = None,
    compile: bool = False,
    export: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The measurements of ``module`` (a :class:`~gamdtp.model.GAMDTPModule`, on its device) on ``scenes``:
    ``parameters``, ``state_bytes``, ``scenes`` (one record each), ``summary`` and ``latency_ms``; ``progress``
    is called with a line after each scene."""
    step = TrainingStep(module)
    device = step.device
    first = scenes[0].data.to(device)
    step(first)  # warm-up: the allocator, lazy initialisations and the optimiser's state
    _forward(module.net, first)()
    records = []
    for number, scene in enumerate(scenes, 1):
        records.append(profile_scene(step, scene, repeats, peak_flops))
        if progress is not None:
            record = records[-1]
            progress(
                f"scene {number}/{len(scenes)} {scene.split}/{scene.key}: {record['agents']} agents, {record['lanes']} "
                f"lanes, training step {record['train_ms']:.0f} ms, kept {record['kept_bytes'] / 2**20:.0f} MiB"
            )
    eager = [record["forward_ms"] for record in records]
    latency: dict[str, Any] = {"eager": {"ms": eager, **_ms_summary(eager)}, "compiled": None, "exported": None}
    if compile:
        latency["compiled"] = compiled_latency(module.net, scenes, repeats, device)
    if export is not None:
        latency["exported"] = exported_latency(module.net, scenes, repeats, export)
    return {
        "parameters": parameter_counts(module.net),
        "state_bytes": step.state_bytes(),
        "scenes": records,
        "summary": summarise(records),
        "latency_ms": latency,
    }


# --- the command --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gamdtp profile",
        description=__doc__.split("\n\n")[0],
        epilog="Every other option is the config's, as in `gamdtp fit`: --config (repeatable), --data.root, "
        "--data.*, --model.init_args.*.",
    )
    parser.add_argument("--ckpt_path", type=Path, default=None, help="measure this checkpoint's network")
    parser.add_argument("--num-scenes", type=int, default=8, help="scenes to measure (default 8)")
    parser.add_argument("--repeats", type=int, default=1, help="timed calls per scene, the least kept (default 1)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's, the cores)")
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda[:N]")
    parser.add_argument("--compile", action="store_true", help="also the forward with Mamba2 torch.compile'd")
    parser.add_argument("--export", choices=("onnx", "pt2"), default=None, help="also the exported forward")
    parser.add_argument(
        "--peak-tflops", type=float, default=None, help="the device's peak (TFLOP/s) for the FLOP utilisation"
    )
    parser.add_argument(
        "--output", type=Path, default=None, help="the JSON file (default <trainer.default_root_dir>/profile.json)"
    )
    return parser


def _load_checkpoint(module: nn.Module, path: Path) -> nn.Module:
    """``module`` (or, where the checkpoint's network options differ, a module of its class built with them) with
    the checkpoint's weights; a checkpoint of another setup is a one-line error."""
    from gamdtp.checkpoint_io import CheckpointContents, check_state_dict, reconcile_model_options
    from gamdtp.cli import one_line

    contents = CheckpointContents.read(path)
    options = {key: value for key, value in module.hparams.items() if not key.startswith("_")}
    reconciled = reconcile_model_options(contents, type(module), options, "profile")
    for message in reconciled.warnings:
        print(f"gamdtp profile: warning: {one_line(message)}", file=sys.stderr)
    if reconciled.values != options:
        module = type(module)(**reconciled.values)
    check_state_dict(contents, module)
    state = torch.load(path, map_location="cpu", weights_only=True)["state_dict"]
    module.load_state_dict(state)
    return module


def _device_name(device: torch.device) -> str:
    """``cuda:0 (NVIDIA H100 ...)`` or ``cpu (AMD EPYC ...)``."""
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    try:
        name = re.search(r"^model name\s*:\s*(.*)$", Path("/proc/cpuinfo").read_text(), flags=re.M)
    except OSError:
        name = None
    return f"cpu ({name.group(1).strip() if name else platform.machine()})"


def _mib(value: float | None) -> str:
    return "-" if value is None else f"{value / 2**20:.1f}"


_ROWS: tuple[tuple[str, str, Callable[[float | None], str]], ...] = (
    ("agents", "agents", lambda v: "-" if v is None else f"{v:.0f}"),
    ("lanes", "lanes", lambda v: "-" if v is None else f"{v:.0f}"),
    ("lane_edges", "lane-graph edges", lambda v: "-" if v is None else f"{v:.0f}"),
    ("flops_forward", "forward GFLOP (matmul)", lambda v: "-" if v is None else f"{v / 1e9:.2f}"),
    ("flops_train", "training step GFLOP (matmul)", lambda v: "-" if v is None else f"{v / 1e9:.2f}"),
    ("elementwise_train", "training step G elementwise ops", lambda v: "-" if v is None else f"{v / 1e9:.2f}"),
    ("kept_bytes", "kept for backward MiB", _mib),
    ("peak_bytes", "training step peak MiB", _mib),
    ("forward_ms", "forward ms (eager)", lambda v: "-" if v is None else f"{v:.1f}"),
    ("train_ms", "training step ms", lambda v: "-" if v is None else f"{v:.1f}"),
    ("mfu_train", "training step FLOP utilisation %", lambda v: "-" if v is None else f"{100 * v:.2f}"),
)


def format_report(report: dict[str, Any]) -> str:
    """The printed table of a profile (the JSON's ``summary``, ``parameters`` and ``latency_ms``)."""
    params = report["parameters"]
    lines = [
        f"gamdtp profile: {report['model']['class_path']} on {report['dataset']}, {len(report['scenes'])} scene(s) "
        f"({', '.join(f'{split} {n}' for split, n in report['scene_splits'].items())}), {report['device']}, "
        f"{report['threads']} thread(s), torch {report['torch']}",
        f"parameters: {params['total']:,} ("
        + ", ".join(f"{name} {count:,}" for name, count in params["modules"].items())
        + ")",
        f"step state (parameters + AdamW): {_mib(sum(report['state_bytes'].values()))} MiB",
        "",
        f"{'per scene':<34}{'median':>12}{'p99':>12}{'max':>12}",
    ]
    for name, label, fmt in _ROWS:
        stats = report["summary"][name]
        lines.append(f"{label:<34}" + "".join(f"{fmt(stats[s]):>12}" for s in SUMMARY_STATISTICS))
    for kind in ("compiled", "exported"):
        entry = report["latency_ms"][kind]
        if entry is None:
            continue
        if "error" in entry:
            lines.append(f"forward ms ({kind}): not available: {entry['error']}")
            continue
        extra = f", warm-up {entry['warmup_s']:.1f} s" if "warmup_s" in entry else f", export {entry['export_s']:.0f} s"
        lines.append(f"forward ms ({kind}): median {entry['median']:.1f}, p99 {entry['p99']:.1f}{extra}")
    peak = report["utilisation"]
    if peak["peak_flops"]:
        lines.append(f"FLOP utilisation against a peak of {peak['peak_flops'] / 1e12:.3f} TFLOP/s ({peak['source']})")
    for entry in report["skipped"]:
        lines.append(f"skipped {entry['key']}: {entry['reason']}")
    return "\n".join(lines)


def write_json(report: dict[str, Any], path: Path) -> None:
    """Write ``report`` atomically (a temporary file in the target's folder, then renamed)."""
    from datamodules.atomic import atomic_path

    with atomic_path(path, "the profile") as temporary:
        temporary.write_text(json.dumps(report, indent=1) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    from gamdtp.cli import UserError, _option_values, one_line
    from gamdtp.lightning_cli import build
    from gamdtp.model import GAMDTPModule

    args, rest = build_parser().parse_known_args(list(sys.argv[2:] if argv is None else argv))
    if args.num_scenes < 1 or args.repeats < 1:
        raise UserError(f"--num-scenes and --repeats must be >= 1, got {args.num_scenes} and {args.repeats}")
    try:
        device = torch.device(args.device)
    except RuntimeError as error:
        raise UserError(f"--device {args.device!r} is not a device ({one_line(error)}); use cpu or cuda[:N]") from error
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device {args.device}: CUDA is not available here; use --device cpu")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    with warnings.catch_warnings():  # the CLI's arguments are `rest`, not sys.argv: deliberate
        warnings.filterwarnings("ignore", message=r".*LightningCLI's args parameter is intended")
        cli = build(rest)
    module, datamodule = cli.model, cli.datamodule
    if not isinstance(module, GAMDTPModule):
        raise UserError(
            f"gamdtp profile measures a gamdtp.model.GAMDTPModule; the config's model is {type(module).__name__}"
        )
    if args.ckpt_path is not None:
        module = _load_checkpoint(module, args.ckpt_path)
    module = module.to(device)
    scenes, skipped = read_scenes(datamodule, args.num_scenes)
    if not scenes:
        raise UserError(f"none of the {len(skipped)} chosen scenarios could be read: {skipped[0]['reason']}")
    threads = torch.get_num_threads()
    peak, source = (args.peak_tflops * 1e12, "--peak-tflops") if args.peak_tflops else (None, "none given")
    if peak is None and device.type == "cpu":
        estimate = cpu_peak_flops(threads)
        if estimate is not None:
            peak, source = estimate[0], f"estimated: {estimate[1]}"
    measured = profile_module(
        module,
        scenes,
        repeats=args.repeats,
        peak_flops=peak,
        compile=args.compile,
        export=args.export,
        progress=lambda line: print(f"gamdtp profile: {line}", file=sys.stderr, flush=True),
    )
    splits: dict[str, int] = {}
    for scene in scenes:
        splits[scene.split] = splits.get(scene.split, 0) + 1
    report = {
        "schema": SCHEMA,
        "command": ["gamdtp", "profile", *(sys.argv[2:] if argv is None else argv)],
        "config": _option_values(rest, ("--config", "-c")),
        "checkpoint": None if args.ckpt_path is None else str(args.ckpt_path),
        "model": {
            "class_path": f"{type(module).__module__}.{type(module).__name__}",
            "network": asdict(module.net.config),
        },
        "dataset": datamodule.dataset,
        "device": _device_name(device),
        "torch": torch.__version__,
        "threads": threads,
        "scene_splits": splits,
        "skipped": skipped,
        "utilisation": {"peak_flops": peak, "source": source},
        **measured,
    }
    output = args.output if args.output is not None else Path(cli.trainer.default_root_dir) / "profile.json"
    print(format_report(report))
    write_json(report, output)
    print(f"wrote {output}")
    return 0
