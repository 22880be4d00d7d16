"""Array type aliases shared by the whole package (numpy's typing, named once)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
SideArray = npt.NDArray[np.int8]  # +1 left, −1 right of the robot

__all__ = ["BoolArray", "FloatArray", "IntArray", "SideArray"]
