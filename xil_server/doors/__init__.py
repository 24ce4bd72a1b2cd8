"""Other front doors onto the same inference core as ``xil.v1``
(:meth:`xil_server.serving.service.PolicyServicer.infer`): each is a thin adapter, with the
same checks, limits, batching, drain and metrics."""
