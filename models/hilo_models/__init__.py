"""hilo_models: the command-conditioned Wayformer (and its passive variant) of hilo,
its ONNX export with the `hilo.features.v1` contract, and torch/ONNX parity checks."""
