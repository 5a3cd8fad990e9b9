"""fmapflow: consistent functional map networks for large heterogeneous shape collections.

Implements Huang, Wang, Guibas 2014, *Functional Map Networks for Analyzing and Exploring
Large Shape Collections* (ACM TOG 33(4)).
"""

from .config import Config
from .errors import FmapflowError, InputError, ShapeError, SolverError

__version__ = "0.1.0"

__all__ = ["Config", "FmapflowError", "InputError", "ShapeError", "SolverError", "__version__"]
