"""Offline training: datasets, CVAE, expert, DAgger, PPO, evaluation and ONNX export."""
