"""The doors into the inference core (:mod:`xil_server.serving.core`): xil.v1, openpi's websocket
protocol, the Open Inference Protocol. Each translates its wire to core calls and back; none
imports another."""
