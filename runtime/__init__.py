"""The onboard runtime: the observation graph (the contract), missions, the ONNX actor, safety, the tick loop.

Depends on numpy, onnxruntime and eclipse-zenoh only.
"""
