"""The shipped models (package data, found through importlib.resources; see models/onnx/README.md)."""
