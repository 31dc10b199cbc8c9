"""Export: ONNX bundles and their int8 graphs (serving reads what these write)."""
