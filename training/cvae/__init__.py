"""Convolutional variational autoencoder: model, loss, metrics, training, ONNX export and plots (thesis 3.5)."""
