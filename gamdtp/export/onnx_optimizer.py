"""The ONNX graph optimisation of ``torch.onnx.export``, without its one rule that costs most and finds nothing here.

``torch.onnx.export(..., optimize=True)`` runs onnxscript's optimizer on the converted graph: constant folding and
the default pattern rewrite rules, twice, then the clean-up passes and the fusions. On GAMDTP's graphs one of those
rules, ``SlicesSplit`` (two ``Slice`` nodes of one input that cut its last axis in halves become one ``Split``), is
about nine tenths of the optimizer's time: it matches a two-output pattern against every pair of nodes, and on our
graphs it rewrites nothing (the converter writes most slices with a ``steps`` input, which the rule's pattern lacks;
the scene and streaming graphs keep four halves pairs of the others, which the default export keeps too).
Measured on the test network's scene graph (9060 converted nodes): the optimizer 79.7 s of CPU with the rule, 7.8 s
without, the two optimised graphs byte-identical (3128 nodes); ``benchmarks/bench_onnx_optimizer.py`` compares whole
exports.

:func:`without_slices_split` makes the exporter run the same optimizer with the same rules minus that one while
it is active (the export in :mod:`gamdtp.export.formats` runs inside it); where this onnxscript has no such rule
list or rule (a later version), the optimizer runs unchanged. :func:`halves_slice_pairs` lists
the slice pairs that ``SlicesSplit`` can rewrite (the benchmark counts them in both exports).
"""

from __future__ import annotations

import contextlib
from collections import defaultdict
from collections.abc import Iterator
from typing import Any

__all__ = ["halves_slice_pairs", "without_slices_split"]


@contextlib.contextmanager
def without_slices_split() -> Iterator[bool]:
    """While the block runs, onnxscript's default rewrite rules (what ``torch.onnx.export(..., optimize=True)`` and
    ``ONNXProgram.optimize`` apply) are the same rules without ``SlicesSplit``; yields whether the rule was left
    out (``False``: this onnxscript has no such rule list or rule, and the block runs the optimizer unchanged)."""
    try:
        from onnxscript import rewriter
        from onnxscript.rewriter import pattern
        from onnxscript.rewriter.rules.common import _basic_rules

        saved = rewriter._DEFAULT_REWRITE_RULES
        left_out = _basic_rules.slice_split_rule
    except (ImportError, AttributeError):
        yield False
        return
    rules = []
    for entry in saved:
        rules.extend(entry.rules if isinstance(entry, pattern.RewriteRuleSet) else [entry])
    if left_out not in rules:
        yield False
        return
    rewriter._DEFAULT_REWRITE_RULES = tuple(rule for rule in rules if rule is not left_out)
    try:
        yield True
    finally:
        rewriter._DEFAULT_REWRITE_RULES = saved


def halves_slice_pairs(model: Any) -> list[tuple[str, str]]:
    """The pairs of ``Slice`` nodes of an ONNX ``ModelProto``'s graph that ``SlicesSplit`` can rewrite: four
    inputs each (no ``steps``: the rule's pattern), the same input of known rank and static last size ``d``, one
    axis (the last) given as a constant, the first slice ``[0, d // 2)`` and the second ``[d // 2, d)``, in either
    order in the graph (the rule itself takes them in one order only). Returns their node names."""
    from onnx import numpy_helper

    graph = model.graph
    constants = {init.name: numpy_helper.to_array(init).tolist() for init in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            constants[node.output[0]] = numpy_helper.to_array(node.attribute[0].t).tolist()
    shapes = {}
    for info in [*graph.input, *graph.value_info, *graph.output]:
        dims = info.type.tensor_type.shape.dim
        shapes[info.name] = [dim.dim_value if dim.HasField("dim_value") else None for dim in dims]
    by_input: dict[str, list[Any]] = defaultdict(list)
    for node in graph.node:
        if node.op_type == "Slice" and len(node.input) == 4:
            by_input[node.input[0]].append(node)
    pairs = []
    for name, slices in by_input.items():
        shape = shapes.get(name)
        if len(slices) < 2 or not shape or shape[-1] is None:
            continue
        last, rank = shape[-1], len(shape)
        cut = {}
        for node in slices:
            begin, end, axes = (constants.get(node.input[i]) for i in (1, 2, 3))
            if axes in ([-1], [rank - 1]) and begin is not None and end is not None:
                cut[node.name] = (begin, end)
        for first, (begin0, end0) in cut.items():
            for second, (begin1, end1) in cut.items():
                if begin0 == [0] and end0 == begin1 == [last // 2] and end1 == [last]:
                    pairs.append((first, second))
    return pairs
