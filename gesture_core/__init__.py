"""Speech Gestures core: motion, audio, models, diffusion and generation (pure PyTorch + NumPy)."""

__version__ = "0.1.0"
