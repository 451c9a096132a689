"""The ``mcloc bench`` analyses (accuracy, convergence, basin, ablations, cost), plots and report.

``scene``: scene preparation (synthetic street / room, SUN3D, a folder); ``analyses``: the
experiments, returning plain JSON-able dicts; ``plots``: PNGs from those dicts (matplotlib
Agg); ``report``: the markdown report from the same dicts.
"""

__all__ = ["scene", "analyses", "plots", "report"]
