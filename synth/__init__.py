"""synth: tooth sources, scenes and Mitsuba rendering of ground-truth image-mesh datasets."""

__version__ = "0.1.0"

__all__ = ["__version__"]
