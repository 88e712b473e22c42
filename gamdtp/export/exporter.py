"""Export :class:`~gamdtp.export.graph.SceneGraph` to a file, load it back and run it.

* ``onnx``: ``torch.onnx.export(..., dynamo=True)`` of the ``torch.export`` program, run in onnxruntime;
* ``pt2``: the ``torch.export`` program compiled by AOTInductor (``aoti_compile_and_package``), loaded
  with ``torch._inductor.aoti_load_package`` alone (no gamdtp code needed to run it).

Both take the inputs of :func:`~gamdtp.export.prepare.prepare` in the order of ``INPUT_NAMES`` (kept
in the file: ONNX input names, the PT2 package's metadata) with dynamic numbers of agents, pairs,
lanes, pieces, edges and sequences. A failure of an exporter is raised as :class:`ExportError`
naming the module of the network it failed in.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from gamdtp._optional import require
from gamdtp.export.graph import SceneGraph, output_names
from gamdtp.export.prepare import INPUT_NAMES

FORMATS = ("onnx", "pt2")


class ExportError(RuntimeError):
    """The network (or one of its modules, named in the message) cannot be exported."""


def dynamic_axes(name: str, value: Tensor) -> tuple[int, ...]:
    """The axes of input ``name`` whose size changes from scene to scene (all but ``H``, ``2`` and the
    fixed leading ``2`` of edge lists)."""
    if name == "timestamps":
        return ()
    if name.endswith("_edges"):
        return (1,)
    if name == "agent_sequences":
        return (0, 1)
    return (0,) if value.dim() else ()


def export_program(model: nn.Module, inputs: dict[str, Tensor]) -> torch.export.ExportedProgram:
    """``torch.export`` of the network on the example ``inputs`` (one scene from ``prepare``)."""
    graph = SceneGraph(model).eval()
    args = tuple(inputs[name] for name in INPUT_NAMES)
    dims = tuple({axis: torch.export.Dim.DYNAMIC for axis in dynamic_axes(name, inputs[name])} for name in INPUT_NAMES)
    import torch.fx.experimental._config as fx_config

    # backed_size_oblivious: sizes 0 and 1 (one agent, no lane, no edge) are not specialised away
    with (
        _naming_failures(graph, "torch.export"),
        torch.no_grad(),
        fx_config.patch(backed_size_oblivious=True),
    ):
        return torch.export.export(graph, args, dynamic_shapes={"inputs": dims}, strict=False)


def save(program: torch.export.ExportedProgram, model: nn.Module, path: str | Path, fmt: str) -> Path:
    """Write ``program`` as ``fmt`` to ``path`` (atomically: a failed export leaves no file)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    path = Path(path)
    names = output_names(model)
    with _atomic(path) as tmp:
        if fmt == "onnx":
            require("onnxscript", "ONNX export")
            require("onnx", "ONNX export")
            with _naming_failures(program, "the ONNX exporter"):
                # optimize=False: onnxscript's constant folding fails on the SplitToSequence of the
                # Mamba2 projections; onnxruntime optimises the graph itself when it loads it
                torch.onnx.export(
                    program,
                    f=str(tmp),
                    dynamo=True,
                    optimize=False,
                    input_names=list(INPUT_NAMES),
                    output_names=list(names),
                )
        else:
            metadata = {"inputs": json.dumps(INPUT_NAMES), "outputs": json.dumps(names)}
            with _naming_failures(program, "AOTInductor"):
                torch._inductor.aoti_compile_and_package(
                    program,
                    package_path=str(tmp),
                    inductor_configs={"aot_inductor.metadata": metadata},
                )
    return path


def export(model: nn.Module, inputs: dict[str, Tensor], path: str | Path, fmt: str) -> Path:
    """:func:`export_program` then :func:`save`."""
    return save(export_program(model, inputs), model, path, fmt)


class Runner:
    """An exported file loaded for inference: ``runner(inputs) -> {output name: tensor}``.

    ``threads``: intra-op threads (onnxruntime's session option; PT2: ``torch.set_num_threads``).
    """

    def __init__(self, path: str | Path, threads: int | None = None) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"exported model {path} does not exist")
        self.path = path
        self.format = "onnx" if path.suffix == ".onnx" else "pt2"
        self._run: Callable[[dict[str, Tensor]], list[Any]]
        if self.format == "onnx":
            ort = require("onnxruntime", "running an ONNX export")
            options = ort.SessionOptions()
            if threads is not None:
                options.intra_op_num_threads = options.inter_op_num_threads = threads
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            self.input_names = tuple(i.name for i in session.get_inputs())
            self.output_names = tuple(o.name for o in session.get_outputs())
            self._run = lambda x: [torch.from_numpy(v) for v in session.run(None, _numpy_inputs(x, self.input_names))]
        else:
            if threads is not None:
                torch.set_num_threads(threads)
            package = torch._inductor.aoti_load_package(str(path))
            metadata = package.get_metadata()
            self.input_names = tuple(json.loads(metadata["inputs"]))
            self.output_names = tuple(json.loads(metadata["outputs"]))
            self._run = lambda x: package(*(x[name].contiguous() for name in self.input_names))

    def __call__(self, inputs: dict[str, Tensor]) -> dict[str, Tensor]:
        return dict(zip(self.output_names, self._run(inputs), strict=True))


def _numpy_inputs(inputs: dict[str, Tensor], names: tuple[str, ...]) -> dict[str, Any]:
    """The ONNX graph keeps only the inputs it reads (an unused one is dropped)."""
    return {name: inputs[name].contiguous().numpy() for name in names}


@contextlib.contextmanager
def _atomic(path: Path) -> Iterator[Path]:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


@contextlib.contextmanager
def _naming_failures(where: nn.Module | torch.export.ExportedProgram, tool: str) -> Iterator[None]:
    """Turn an exporter's exception into an :class:`ExportError` naming the network module it failed in."""
    try:
        yield
    except ExportError:
        raise
    except Exception as error:
        module = _failing_module(where, error)
        root = error
        while root.__cause__ is not None:  # the exporters chain their errors: the first one says what failed
            root = root.__cause__
        first = next((line.strip() for line in str(root).splitlines() if line.strip()), "")
        where_text = f"module {module}" if module else "the network (no module could be singled out)"
        raise ExportError(f"{tool} cannot export {where_text}: {type(root).__name__}: {first[:500]}") from error


def _failing_module(where: nn.Module | torch.export.ExportedProgram, error: BaseException) -> str | None:
    """The qualified name (and class) of the innermost module of the network where ``error`` arose.

    Tracing runs the modules' Python code, so their frames are on the traceback; after tracing, the
    exported program's nodes record the module stack they came from, and the failing operator is
    named in the message."""
    if isinstance(where, nn.Module):
        names = {id(module): name for name, module in where.named_modules()}
        found = None
        for frame, _ in traceback.walk_tb(error.__traceback__):
            owner = frame.f_locals.get("self")
            if id(owner) in names and names[id(owner)]:
                found = f"{_strip(names[id(owner)])} ({type(owner).__name__})"
        return found
    failed = re.search(
        r"call_function\[target=(?:torch\.ops\.)?([\w.]+)\]",
        "".join(traceback.format_exception(error)),
    )
    if failed is None:
        return None
    # the ONNX exporter decomposes the program first: look for the operator before and after that
    for program in (where, lambda: where.run_decompositions()):
        graph = (program if isinstance(program, torch.export.ExportedProgram) else program()).graph
        for node in graph.nodes:
            stack = node.meta.get("nn_module_stack") or {}
            if node.op == "call_function" and str(node.target) == failed.group(1) and stack:
                path, kind = list(stack.values())[-1]
                return f"{_strip(path)} ({str(kind).rsplit('.', 1)[-1]}), operator {failed.group(1)}"
    return None


def _strip(path: str) -> str:
    """``model.proposal.backbone`` (SceneGraph's attribute) -> ``proposal.backbone``, the network's name."""
    return re.sub(r"^(L\['self'\]\.)?(model\.)?", "", path)
