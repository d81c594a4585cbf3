"""UMat-AL, the science: maps, image I/O, renderer, model, losses, uncertainty, metrics,
strategies, synthetic textiles.  Pure: nothing here touches the catalog.

Importing this package is cheap (no torch); submodules import what they need.
"""

__version__ = "0.1.0"
