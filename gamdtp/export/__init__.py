"""Export a trained GAMDTP for inference outside the training code (ONNX, PT2 / AOTInductor).

``prepare(network, data)`` turns a scene into plain tensors (the data-dependent graph construction),
:class:`GAMDTPProgram` is the network as a function of them (what is exported).
"""

from gamdtp.export.inputs import EXPORT_ORDERS, OUTPUTS, prepare
from gamdtp.export.program import GAMDTPProgram

__all__ = ["EXPORT_ORDERS", "OUTPUTS", "GAMDTPProgram", "prepare"]
