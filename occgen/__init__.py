"""occgen: training and evaluation data for active perception in face recognition under occlusion."""

import os as _os

# The data path's matrix products are small (a 112-pixel face crop); OpenBLAS's threads only slow
# them down (about 2x on 2 cores) and fight with the worker processes.  Set before NumPy loads;
# an explicit setting in the environment wins.
_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
