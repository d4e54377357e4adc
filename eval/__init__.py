"""eval: the seed paper's metrics, alignment, suites, regression checks and reports."""

__all__: list[str] = []
