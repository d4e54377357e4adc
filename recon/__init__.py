"""recon: single-view occlusal-surface reconstruction (the seed paper's method), baselines, ablations."""

__all__: list[str] = []
