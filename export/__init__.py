"""Export of trained checkpoints to ONNX for the pnpgap_infer runtime."""
