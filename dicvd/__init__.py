"""dicvd: vehicle-dynamics measurements from machine-vision cameras.

The library layer: pure algorithms on numpy/pandas, no Prefect, no store paths.
"""
from dicvd.errors import DicvdError

__all__ = ["DicvdError"]
__version__ = "0.1.0"
