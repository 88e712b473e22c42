"""Export a trained GAMDTP for onboard inference: ONNX (onnxruntime) and PT2 (torch.export + AOTInductor).

* :func:`~gamdtp.export.prepare.prepare`: one scene -> plain tensors (the data-dependent graph layout);
* :class:`~gamdtp.export.graph.SceneGraph`: the network on those tensors (what is exported);
* :mod:`gamdtp.export.exporter`: export to a file, load it back, run it.
"""
