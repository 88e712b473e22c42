"""``torch.compile`` for the Mamba2 layers of a network (``GAMDTPModule(compile_mamba=True)``).

The GAM layers, the Mamba block and the quality score run :class:`~gamdtp.layers.mamba2.Mamba2` on
``[rows, length, D]`` tensors whose sizes change with every batch; the rest of the network builds its
graphs from the data (radius searches, ``nonzero``, sequence layouts), which ``torch.compile`` would
break into many small graphs. So only the Mamba2 layers are compiled, each in place
(:meth:`torch.nn.Module.compile`: parameter names and checkpoints are unchanged) with
``dynamic=True``: all layers share one code object, parameters are graph inputs, and sizes are
symbolic, so a new scene size reuses the compiled graphs. What still compiles anew is each number of
SSD chunks (``ceil(length / chunk_size)``, a Python loop in :func:`gamdtp.layers.ssd.ssd_scan`) and the
length-1 rows that ``torch.compile`` specialises; with the default ``chunk_size`` (64) every GAMDTP
sequence is one chunk, so a training settles after a handful of graphs. The warm-up costs minutes on a
CPU (the inductor backend generates and compiles C++), so it pays only in long trainings; measured in
``benchmarks/bench_model.py --compile``.
"""

from __future__ import annotations

from torch import nn

from gamdtp.layers.mamba2 import Mamba2


def compile_mamba_layers(module: nn.Module, backend: str = "inductor", dynamic: bool = True) -> int:
    """Compile every :class:`Mamba2` layer of ``module`` in place; returns how many were compiled.

    ``backend``: a ``torch.compile`` backend (``"inductor"`` generates fused kernels; ``"aot_eager"``
    only traces, which checks a model compiles without the code generation)."""
    layers = [layer for layer in module.modules() if isinstance(layer, Mamba2)]
    for layer in layers:
        layer.compile(backend=backend, dynamic=dynamic)
    return len(layers)
