"""Training: dataset preparation, windows, losses, the training loop, synthetic corpus."""
