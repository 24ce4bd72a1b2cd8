"""X-IL policy library and action service.

Importing this package (and its config, normalization, samplers, checkpoint and ONNX
runtime modules) needs no torch; the four axes, training and the torch runtime do.
"""

__version__ = "0.1.0"
