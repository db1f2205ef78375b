"""fieldeval: offline replay and field evaluation of camera-guided spot sprayers."""

__version__ = "0.1.0"
