"""The shipped ONNX segmenter and its metadata (package data of ``retinject.models.onnx``)."""
