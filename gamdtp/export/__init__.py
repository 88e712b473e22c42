"""Export a trained GAMDTP for inference outside the training code (ONNX, PT2 / AOTInductor).

``prepare(network, data)`` turns a scene into plain tensors (the data-dependent graph construction),
:class:`GAMDTPProgram` is the network as a function of them (what is exported). The streaming step
is exported the same way (:mod:`gamdtp.export.streaming`: :class:`StreamingProgram`, its caches as
named inputs and outputs, and the bookkeeping of :class:`ProgramStreamingPredictor`).
"""

from gamdtp.export.inputs import EXPORT_ORDERS, OUTPUTS, prepare
from gamdtp.export.program import GAMDTPProgram
from gamdtp.export.streaming import MapProgram, ProgramStreamingPredictor, StreamingProgram, StreamingSpec

__all__ = [
    "EXPORT_ORDERS",
    "OUTPUTS",
    "GAMDTPProgram",
    "MapProgram",
    "ProgramStreamingPredictor",
    "StreamingProgram",
    "StreamingSpec",
    "prepare",
]
