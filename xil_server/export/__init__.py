"""ONNX export of a checkpoint into a torch-free model directory."""
