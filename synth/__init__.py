"""synth: tooth sources, scenes and Mitsuba rendering of ground-truth image-mesh datasets.

Reading a dataset from Python: ``from synth import Dataset`` (`synth.core.reader`).
"""

__version__ = "0.1.0"

from synth.core.reader import Dataset, Sample  # noqa: E402  (after __version__, which synth.core reads)

__all__ = ["__version__", "Dataset", "Sample"]
