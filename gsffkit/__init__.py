"""gsffkit: semantic Gaussian-Splatting RGB-D SLAM (GSFF-SLAM), headless, CPU or CUDA.

Data flows one way: io (readers -> sequence store) -> priors -> engine (SLAM -> run)
-> eval / export. Importing the package is cheap: heavy modules (torch, open3d) are
imported by the stages that need them.
"""

import logging

from gsffkit._version import __version__

logging.getLogger("gsffkit").addHandler(logging.NullHandler())

__all__ = ["__version__"]
