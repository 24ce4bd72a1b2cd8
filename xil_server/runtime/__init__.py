"""Runtimes execute the two network phases; :class:`PolicyEngine` does everything else
(normalization, sampling plan, clipping) in numpy, identically for every runtime."""

from xil_server.runtime.engine import PolicyEngine, Runtime, load_engine

__all__ = ["PolicyEngine", "Runtime", "load_engine"]
