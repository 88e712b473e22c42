"""Write the exported graph (ONNX or PT2 / AOTInductor) and run it again without the model code.

``export_network(network, "onnx" | "pt2", path)`` traces :class:`~gamdtp.export.program.GAMDTPProgram`
once with ``torch.export`` (every size dynamic, from :func:`~gamdtp.export.example.example_scene`) and then

* ``onnx``: converts the traced program with the dynamo-based ``torch.onnx.export`` (for onnxruntime) and
  the exporter's optimizer, less one costly rule that finds nothing here
  (:mod:`gamdtp.export.onnx_optimizer`);
* ``pt2``: compiles it with AOTInductor into a package (``torch._inductor.aoti_compile_and_package``)
  that ``torch._inductor.aoti_load_package`` runs with no Python model code.

Next to the file, ``<path>.json`` holds the format, the input and output names and the network's
config; :class:`ExportedGAMDTP` reads both and runs a :class:`~datamodules.graph.ScenarioData` through
:func:`~gamdtp.export.inputs.prepare` and the graph.

``export_network(..., streaming=True)`` exports the streaming step instead
(:mod:`gamdtp.export.streaming`: the step graph at ``path``, the map encoder's graph at
``<stem>.map<suffix>``, the cache keys in the ``.json``); :class:`ExportedStreaming` runs it frame by
frame. An :class:`ExportTraces` passed to several exports of one network (formats) keeps its traced
programs, so each is traced once.

Tracing and converting run with Python's cyclic garbage collector paused (:func:`collection_paused`): they
allocate millions of short-lived objects, and the collections walking them were about a sixth of an export.

A failure of the exporter is re-raised as :class:`ExportError`, naming the sub-module (its path in the
network and its class) and the operator where it happened, not as the exporter's traceback.
"""

from __future__ import annotations

import contextlib
import gc
import json
import re
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.data import Batch, HeteroData

from datamodules._optional import require
from gamdtp.export import onnx_optimizer
from gamdtp.export.example import example_scene
from gamdtp.export.inputs import prepare
from gamdtp.export.program import GAMDTPProgram
from gamdtp.export.streaming import (
    MapProgram,
    ProgramStreamingPredictor,
    StreamingProgram,
    StreamingSpec,
    example_step_inputs,
)
from gamdtp.network import GAMDTP, GAMDTPConfig

FORMATS: tuple[str, ...] = ("onnx", "pt2")


class ExportError(RuntimeError):
    """The exporter could not carry a part of the network; the message names the module and operator."""


def example_inputs(config: GAMDTPConfig) -> dict[str, Tensor]:
    """The prepared tensors of a batch of two :func:`~gamdtp.export.example.example_scene` scenes (every
    dynamic size at least 2, so that ``torch.export`` specialises none)."""
    scenes = [example_scene(config.num_historical_steps, config.num_future_steps, seed) for seed in (0, 1)]
    # copies, not views: torch.export would otherwise guard on the sizes of the tensors they view
    return {name: value.clone() for name, value in prepare(config, Batch.from_data_list(scenes)).items()}


class ExportTraces:
    """The ``torch.export`` programs of one network's exports, traced on first use and kept by name
    (``"network"``; ``"map"`` and ``"step"`` for a streaming export).

    Every format converts the same traced program, so exporting one network to several formats (or
    also running a traced program as a module, :meth:`module`) traces each program once: pass one
    ``ExportTraces`` to each :func:`export_network` call."""

    def __init__(self, network: GAMDTP) -> None:
        self.network = network
        self._programs: dict[str, torch.export.ExportedProgram] = {}

    def __contains__(self, name: str) -> bool:
        return name in self._programs

    def get(
        self,
        name: str,
        program: nn.Module,
        inputs: dict[str, Tensor],
        say: Callable[[str], None] = lambda _: None,
        what: str = "the program",
    ) -> torch.export.ExportedProgram:
        """The program kept as ``name``, or ``program`` traced on ``inputs`` (:func:`trace`) and kept."""
        if name not in self._programs:
            say(f"tracing {what} with torch.export (every size dynamic)")
            self._programs[name] = trace(program, inputs)
        return self._programs[name]

    def module(self, name: str) -> nn.Module:
        """The traced program ``name`` as a module (what AOTInductor compiles), run without the model code."""
        return self._programs[name].module()


def export_network(
    network: GAMDTP,
    format: str,
    path: str | Path,
    streaming: bool = False,
    progress: Callable[[str], None] | None = None,
    traces: ExportTraces | None = None,
) -> Path:
    """Export ``network`` (float32, eval mode) to ``path`` in ``format`` and write ``<path>.json``.

    ``streaming``: the streaming step (:class:`~gamdtp.export.streaming.StreamingProgram`) at ``path``
    and the map encoder (:class:`~gamdtp.export.streaming.MapProgram`) next to it, at
    ``<stem>.map<suffix>``, instead of the whole network on whole scenes.

    ``progress``: called with a short line as each phase starts (``gamdtp export`` prints them).

    ``traces``: the traced programs of earlier exports of ``network`` (:class:`ExportTraces`): those it
    holds are converted without tracing again, the others are traced and added to it."""
    if format not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
    if traces is not None and traces.network is not network:
        raise ValueError("export_network: traces holds the programs of another network")
    say = progress or (lambda _: None)
    path = Path(path)
    traces = ExportTraces(network) if traces is None else traces
    network = network.float().eval()
    meta: dict[str, Any] = {"format": format, "program": "streaming" if streaming else "scene"}
    if streaming:
        say("running one eager streaming step on the example scene (finds the cache keys)")
        spec, map_inputs, inputs = example_step_inputs(network)
        program: nn.Module = StreamingProgram(network, spec, list(inputs)).eval()
        map_program = MapProgram(network).eval()
        exported = traces.get("map", map_program, map_inputs, say, "the map encoder")
        _write_graph(exported, map_program, format, _map_path(path), say, "the map encoder")
        meta["map"] = {
            "file": _map_path(path).name,
            "inputs": list(map_program.input_names),
            "outputs": list(map_program.output_names),
        }
        meta["spec"] = spec.to_json()
    else:
        say("preparing the example inputs (two synthetic scenes)")
        inputs = example_inputs(network.config)
        program = GAMDTPProgram(network, list(inputs)).eval()
    what = "the streaming step" if streaming else "the network"
    _write_graph(
        traces.get("step" if streaming else "network", program, inputs, say, what), program, format, path, say, what
    )
    meta.update(
        {
            "inputs": list(inputs),
            "outputs": list(program.output_names),
            "config": asdict(network.config),
            "torch": torch.__version__,
        }
    )
    _metadata_path(path).write_text(json.dumps(meta, indent=2))
    return path


def _write_graph(
    exported: torch.export.ExportedProgram,
    program: nn.Module,
    format: str,
    path: Path,
    say: Callable[[str], None] = lambda _: None,
    what: str = "the program",
) -> None:
    """``exported`` (the trace of ``program``, named by its ``input_names`` and ``output_names``) written to
    ``path`` in ``format``; ``say`` is told of each phase (``what``: the program's name in those lines)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if format == "pt2":
        say(f"compiling {what} with AOTInductor (a C++ compilation: the longest step) -> {path}")
        with _exporter_errors("AOTInductor", exported), collection_paused():
            torch._inductor.aoti_compile_and_package(exported, package_path=str(path))
        return
    for module in ("onnx", "onnxscript"):
        require(module, "ONNX export")
    say(f"converting {what} to ONNX (decompositions, translation, the optimizer: the longest step)")
    with (
        _exporter_errors("the ONNX exporter", exported),
        _size_oblivious(),
        onnx_optimizer.without_slices_split(),
        collection_paused(),
    ):
        onnx_program = torch.onnx.export(
            exported,
            input_names=list(program.input_names),
            output_names=list(program.output_names),
            dynamo=True,
            verbose=False,
        )
    say(f"writing {path}")
    onnx_program.save(str(path))


def trace(program: nn.Module, inputs: dict[str, Tensor]) -> torch.export.ExportedProgram:
    """``torch.export`` of ``program`` on ``inputs`` with every dimension dynamic (:class:`ExportError`
    naming the innermost module being traced when it fails)."""
    with _ModuleStack(program) as stack, torch.no_grad(), _size_oblivious(), collection_paused():
        try:
            return torch.export.export(
                program, tuple(inputs.values()), dynamic_shapes=(_dynamic(inputs),), strict=False
            )
        except Exception as error:
            raise _trace_error(stack, error) from error


@contextlib.contextmanager
def collection_paused() -> Iterator[None]:
    """Python's cyclic garbage collector paused while the block runs (as it was after it, also on an error).

    Tracing and converting allocate millions of short-lived objects (graph nodes, fake tensors, symbolic
    sizes) in reference cycles, and the collector walked them over and over. Measured on the test network
    (``tests.test_network.TINY``), one ONNX scene export per new process: 55.0 s with the collector, 47.3 s
    without (trace 16.8 -> 13.6 s, conversion 38.2 -> 33.7 s), peak memory 959 -> 1032 MB;
    ``benchmarks/bench_export_gc.py`` (each export in a child forked before any export, as a new ``gamdtp
    export`` process starts): median 66.6 s collecting, 53.6 s paused (ratio 0.805). The cycles are collected
    after the block by the collector's next run.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _size_oblivious() -> contextlib.AbstractContextManager:
    """Trace without assuming away sizes 0 and 1 (no guard that a size is at least 2): a frame's first
    step has no historical edges, a scene may have one agent or no lane."""
    import torch.fx.experimental._config as fx_config

    return fx_config.patch(backed_size_oblivious=True)


def _trace_error(stack: _ModuleStack, error: BaseException) -> ExportError:
    """A failure of ``torch.export`` named by the innermost module being traced."""
    return ExportError(f"torch.export cannot trace {stack.where()}: {_first_line(error)}")


def _dynamic(inputs: dict[str, Tensor]) -> tuple[dict[int, Any], ...]:
    """Every dimension of every input dynamic (``Dim.AUTO``: constant where the graph needs it)."""
    return tuple({dim: torch.export.Dim.AUTO for dim in range(value.dim())} for value in inputs.values())


class _Graph:
    """One exported graph (``.onnx`` in onnxruntime with ``threads`` intra-op threads, or a ``.pt2``
    AOTInductor package), run on named tensors."""

    def __init__(self, path: Path, format: str, input_names: list[str], output_names: list[str], threads: int) -> None:
        self.path, self.format, self.input_names, self.output_names = path, format, input_names, output_names
        if format == "pt2":
            self._runner: Any = torch._inductor.aoti_load_package(str(path))
        else:
            ort = require("onnxruntime", "running an ONNX export")
            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            self._runner = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def run(self, inputs: dict[str, Tensor]) -> dict[str, Tensor]:
        missing = [name for name in self.input_names if name not in inputs]
        if missing:
            raise ValueError(f"{self.path.name}: inputs missing {missing}")
        tensors = [inputs[name] for name in self.input_names]
        if self.format == "pt2":
            outputs = self._runner(*tensors)
        else:
            feeds = {name: tensor.detach().cpu().numpy() for name, tensor in zip(self.input_names, tensors)}
            outputs = [torch.from_numpy(value) for value in self._runner.run(self.output_names, feeds)]
        return dict(zip(self.output_names, outputs))


def _read_metadata(path: Path, program: str) -> dict[str, Any]:
    """The ``.json`` of an export of ``program`` ("scene" or "streaming")."""
    meta_path = _metadata_path(path)
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path} is missing: export writes it next to {path.name}")
    meta = json.loads(meta_path.read_text())
    found = meta.get("program", "scene")
    if found != program:
        loader = {"scene": "ExportedGAMDTP", "streaming": "ExportedStreaming"}[found]
        raise ValueError(f"{path} is a {found} export (load it with gamdtp.export.{loader})")
    return meta


class ExportedGAMDTP:
    """An exported GAMDTP (``.onnx`` or ``.pt2`` with its ``.json``), run on scenes.

    ``threads``: intra-op threads of onnxruntime (the pt2 runner uses torch's setting)."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        self.path = Path(path)
        meta = _read_metadata(self.path, "scene")
        self.format, self.input_names, self.output_names = meta["format"], meta["inputs"], meta["outputs"]
        self.config = GAMDTPConfig(**meta["config"])
        self._graph = _Graph(self.path, self.format, self.input_names, self.output_names, threads)

    def prepare(self, data: HeteroData) -> dict[str, Tensor]:
        """The graph's inputs for ``data`` (see :func:`~gamdtp.export.inputs.prepare`)."""
        return prepare(self.config, data)

    def run(self, inputs: dict[str, Tensor]) -> dict[str, Tensor]:
        """The outputs (:data:`~gamdtp.export.inputs.OUTPUTS`) for prepared ``inputs``."""
        return self._graph.run(inputs)

    def __call__(self, data: HeteroData) -> dict[str, Tensor]:
        return self.run(self.prepare(data))


class ExportedStreaming:
    """An exported streaming step (``gamdtp export --streaming``: the step graph, its map graph and the
    ``.json``), run frame by frame: :meth:`predictor` gives a
    :class:`~gamdtp.export.streaming.ProgramStreamingPredictor` of one scene."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        self.path = Path(path)
        meta = _read_metadata(self.path, "streaming")
        self.format, self.config = meta["format"], GAMDTPConfig(**meta["config"])
        self.spec = StreamingSpec.from_json(meta["spec"])
        self.step_graph = _Graph(self.path, self.format, meta["inputs"], meta["outputs"], threads)
        map_meta = meta["map"]
        map_path = self.path.with_name(map_meta["file"])
        self.map_graph = _Graph(map_path, self.format, map_meta["inputs"], map_meta["outputs"], threads)

    def predictor(self, scene: HeteroData) -> ProgramStreamingPredictor:
        """A streaming predictor of the one-scene ``scene`` (as :class:`~gamdtp.streaming.StreamingPredictor`)."""
        return ProgramStreamingPredictor(self.config, self.spec, scene, self.map_graph.run, self.step_graph.run)


class _ModuleStack:
    """Which sub-modules are being traced (forward hooks on every module of ``root``)."""

    def __init__(self, root: nn.Module) -> None:
        self.root, self.stack, self.handles = root, [], []

    def __enter__(self) -> _ModuleStack:
        for name, module in self.root.named_modules():
            self.handles.append(module.register_forward_pre_hook(self._enter(name, module)))
            self.handles.append(module.register_forward_hook(self._leave))
        return self

    def __exit__(self, *exc: object) -> None:
        for handle in self.handles:
            handle.remove()

    def _enter(self, name: str, module: nn.Module) -> Any:
        def hook(*_: Any) -> None:
            self.stack.append(f"{name or 'program'} ({type(module).__name__})")

        return hook

    def _leave(self, *_: Any) -> None:
        self.stack.pop()

    def where(self) -> str:
        return f"module {self.stack[-1]}" if self.stack else "the program"


@contextlib.contextmanager
def _exporter_errors(exporter: str, traced: torch.export.ExportedProgram) -> Iterator[None]:
    """Re-raise a failure of ``exporter`` as :class:`ExportError` naming the module that holds the graph
    node it names (``nn_module_stack`` of that node in ``traced``, the program it converts)."""
    try:
        yield
    except ExportError:
        raise
    except Exception as error:
        text = " ".join(str(part) for part in _chain(error))
        node = re.search(r"node %(\w+)", text)
        where, operator = "the program", ""
        if node is not None:
            found = [n for n in traced.graph.nodes if n.name == node.group(1)]
            if found:
                operator = f" at {found[0].target}"
                stack = found[0].meta.get("nn_module_stack") or {}
                if stack:
                    path, cls = list(stack.values())[-1]
                    where = f"module {path or 'program'} ({getattr(cls, '__name__', str(cls).rsplit('.', 1)[-1])})"
        raise ExportError(f"{exporter} cannot convert {where}{operator}: {_first_line(_chain(error)[-1])}") from error


def _chain(error: BaseException) -> list[BaseException]:
    """``error`` and its causes, outermost first."""
    chain = [error]
    while chain[-1].__cause__ is not None and len(chain) < 20:
        chain.append(chain[-1].__cause__)
    return chain


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"


def _map_path(path: Path) -> Path:
    """Where a streaming export's map graph goes: ``<stem>.map<suffix>`` next to ``path``."""
    return path.with_name(f"{path.stem}.map{path.suffix}")


def _metadata_path(path: Path) -> Path:
    return path.with_name(path.name + ".json")
