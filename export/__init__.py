"""Distil a student, export ONNX with its contract, prove parity."""
