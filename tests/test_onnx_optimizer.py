"""The ONNX export's optimizer without ``SlicesSplit`` (:mod:`gamdtp.export.onnx_optimizer`).

On a hand-built graph: every slice pair that the exporter's own optimizer rewrites, :func:`halves_slice_pairs`
finds (so an exported graph where it finds none is one the rule would leave alone), ours leaves the pair, restores
onnxscript's rule list and computes the same; on a converted module without such a pair the two optimizers write
byte-identical files. That the whole GAMDTP exports come out byte-identical is measured, not tested (an export with
the rule costs minutes): ``benchmarks/bench_onnx_optimizer.py``; the export tests check the graphs against eager.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from gamdtp.export.onnx_optimizer import halves_slice_pairs, without_slices_split

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxscript")


class _Plain(nn.Module):
    """Layers without such a pair (a cut at a third, a linear layer, a layer norm)."""

    def __init__(self) -> None:
        super().__init__()
        self.linear, self.norm = nn.Linear(9, 6), nn.LayerNorm(6)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(torch.relu(self.linear(x))) + x[..., :3].sum(-1, keepdim=True)


def _converted(module: nn.Module, width: int):
    """``torch.onnx.export`` of ``module`` on a ``[3, 5, width]`` input (first two dimensions dynamic), unoptimised."""
    dims = {0: torch.export.Dim.AUTO, 1: torch.export.Dim.AUTO}
    return torch.onnx.export(
        module.eval(), (torch.randn(3, 5, width),), dynamic_shapes=(dims,), dynamo=True, optimize=False, verbose=False
    )


def _rules() -> tuple:
    from onnxscript import rewriter

    return rewriter._DEFAULT_REWRITE_RULES


def _halves(second_first: bool, steps: bool = False):
    """A hand-built ONNX graph ``y = x[:, :4] * x[:, 4:]`` (``x: [n, 8]``), the two ``Slice`` nodes in the graph's
    order ``second_first`` or not, with a ``steps`` input (as the converter writes most slices) or without."""
    from onnx import TensorProto, helper, numpy_helper

    def constant(name: str, value: list[int]):
        return numpy_helper.from_array(np.array(value, dtype=np.int64), name)

    extra = ["one"] if steps else []
    first = helper.make_node("Slice", ["x", "zero", "half", "axis", *extra], ["a"], name="first")
    second = helper.make_node("Slice", ["x", "half", "end", "axis", *extra], ["b"], name="second")
    product = helper.make_node("Mul", ["a", "b"], ["y"], name="product")
    graph = helper.make_graph(
        [second, first, product] if second_first else [first, second, product],
        "halves",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", 4])],
        [constant(name, value) for name, value in (("zero", [0]), ("half", [4]), ("end", [8]), ("axis", [-1]))]
        + ([constant("one", [1])] if steps else []),
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def _program(model):
    import onnx_ir

    return torch.onnx.ONNXProgram(onnx_ir.serde.deserialize_model(model), None)


def _ops(program) -> list[str]:
    return [node.op_type for node in program.model_proto.graph.node]


def test_the_detector_finds_every_pair_that_the_exporters_optimizer_rewrites() -> None:
    for second_first in (False, True):
        assert halves_slice_pairs(_halves(second_first)) == [("first", "second")]
        assert halves_slice_pairs(_halves(second_first, steps=True)) == []  # not the rule's pattern
    rewritten = _program(_halves(second_first=True))
    rewritten.optimize()  # the exporter's own optimizer: SlicesSplit makes the pair one Split
    assert _ops(rewritten) == ["Split", "Mul"] and halves_slice_pairs(rewritten.model_proto) == []
    for model in (_halves(second_first=False), _halves(second_first=True, steps=True)):
        untouched = _program(model)
        untouched.optimize()  # the rule takes one order, and no slice with steps
        assert _ops(untouched) == ["Slice", "Slice", "Mul"]


def test_ours_leaves_slices_split_out_restores_the_rules_and_computes_the_same() -> None:
    ort = pytest.importorskip("onnxruntime")
    rules = _rules()
    program = _program(_halves(second_first=True))
    with without_slices_split() as left_out:
        program.optimize()
    assert left_out and _rules() is rules
    assert _ops(program) == ["Slice", "Slice", "Mul"]  # the pair stays: the only change the rule would have made
    x = np.random.default_rng(0).normal(size=(3, 8)).astype(np.float32)
    session = ort.InferenceSession(program.model_proto.SerializeToString(), providers=["CPUExecutionProvider"])
    (found,) = session.run(None, {"x": x})
    assert np.allclose(found, x[:, :4] * x[:, 4:], atol=1e-7)


def test_without_such_a_pair_both_optimizers_write_the_same_file(tmp_path: Path) -> None:
    torch.manual_seed(0)
    module = _Plain()
    default, ours = _converted(module, 9), _converted(module, 9)
    assert halves_slice_pairs(default.model_proto) == []
    default.optimize()
    with without_slices_split():
        ours.optimize()
    default.save(str(tmp_path / "default.onnx"))
    ours.save(str(tmp_path / "ours.onnx"))
    assert (tmp_path / "default.onnx").read_bytes() == (tmp_path / "ours.onnx").read_bytes()


def test_a_failing_optimizer_still_restores_the_rules() -> None:
    rules = _rules()
    with pytest.raises(RuntimeError, match="broken"), without_slices_split():
        assert _rules() is not rules and len(_flat(_rules())) == len(_flat(rules)) - 1
        raise RuntimeError("broken")
    assert _rules() is rules


def _flat(rules) -> list:
    from onnxscript.rewriter import pattern

    return [rule for entry in rules for rule in (entry.rules if isinstance(entry, pattern.RewriteRuleSet) else [entry])]
