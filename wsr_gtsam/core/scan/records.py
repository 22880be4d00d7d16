"""Records of the frame-face extraction: a scan's base_link points, the face points kept."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from wsr_gtsam.types import FloatArray, IntArray

INVALID_REASONS: tuple[str, ...] = ("nan", "inf", "nonpositive", "below_min", "above_max")
"""Why a ray is dropped, in the order the tests are applied (a ray counts once)."""

LEFT, RIGHT = 1, -1
_MIN_FACE_TOL_M = 2e-4  # floor of the adaptive face tolerance (float32 ranges, ray timing)
# A return farther than this below the glass plane went through the glass: its
# range is lengthened and bent by the pane, so it is not the face above it.
_GLASS_TOL_M = 0.002


@dataclass(frozen=True)
class ScanPoints:
    """The valid rays of one scan as base_link 3D points (m) with their instants (ns)."""

    xyz: FloatArray  # (N, 3) base_link
    stamps_ns: IntArray  # (N,) instant of each ray
    ray_index: IntArray  # (N,) index of the ray in the scan
    scan_stamp_ns: int
    n_rays: int
    invalid: dict[str, int] = field(default_factory=dict)  # reason → count
    # the laser's position in base_link (m) and its angular ray step (rad); None/NaN:
    # unknown (no ray geometry)
    origin_m: FloatArray | None = None
    angle_step_rad: float = float("nan")

    @property
    def n_valid(self) -> int:
        return len(self.xyz)


@dataclass(frozen=True)
class FacePoints:
    """Points of the frame's inner face seen in one scan, in base_link (m).

    ``side`` is +1 for the left (base_link +y) and −1 for the right. ``face_y_m``
    gives, per side, the lateral distance ``|y|`` of the face (NaN if not seen).
    ``sigma_m`` is each point's lateral σ from its own ray (range noise), and
    ``bias_m`` the bound of its profile bias: a far point up to ``bias_m``
    outward (> 0, a bevelled top edge) or ``|bias_m|`` inward (< 0, a bead in
    the glass corner) of the face; 0 where the dense face resolves the profile.
    ``top_z_m`` is the frame's top height this scan's dense face showed (NaN if none).
    ``bead_samples_m`` are the offsets (+ outward) of its near face's bead-zone
    points from the face's plain part above them (``rules._bead_samples``):
    what the bead state across scans is learned from.
    """

    xyz: FloatArray  # (K, 3) base_link
    side: npt.NDArray[np.int8]  # (K,)
    stamps_ns: IntArray  # (K,)
    ray_index: IntArray  # (K,)
    scan_stamp_ns: int
    n_band: int  # valid points inside the frame band (both sides)
    face_y_m: dict[int, float] = field(default_factory=dict)
    sigma_m: FloatArray | None = None  # (K,) m; None: not known (graph's default)
    bias_m: FloatArray | None = None  # (K,) m, signed
    top_z_m: float = float("nan")
    bead_samples_m: tuple[float, ...] = ()

    @property
    def y(self) -> FloatArray:
        return self.xyz[:, 1]

    @property
    def z(self) -> FloatArray:
        return self.xyz[:, 2]

    @property
    def xy(self) -> FloatArray:
        """Position in the base_link x–y plane (the glass), m."""
        return self.xyz[:, :2]

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass(frozen=True)
class FaceArrays:
    """The face points of many scans, concatenated in arrival order (base_link, m)."""

    stamps_ns: IntArray  # (K,) ray instants
    xyz: FloatArray  # (K, 3)
    side: npt.NDArray[np.int8]  # (K,) +1 left, −1 right
    sigma_m: FloatArray | None = None  # (K,) lateral σ of each point (NaN: not known)
    bias_m: FloatArray | None = None  # (K,) signed profile-bias bound (FacePoints.bias_m)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @classmethod
    def of(cls, faces: Iterable[FacePoints]) -> FaceArrays:
        faces = [f for f in faces if len(f)]
        if not faces:
            return cls(
                np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int8),
                np.zeros(0), np.zeros(0),
            )  # fmt: skip
        return cls(
            np.concatenate([f.stamps_ns for f in faces]).astype(np.int64),
            np.concatenate([f.xyz for f in faces]),
            np.concatenate([f.side for f in faces]).astype(np.int8),
            np.concatenate([face_sigma(f) for f in faces]),
            np.concatenate([face_bias(f) for f in faces]),
        )


def face_sigma(face: FacePoints) -> FloatArray:
    """``face.sigma_m``, NaN for each point when the face carries none."""
    return np.full(len(face), np.nan) if face.sigma_m is None else face.sigma_m


def face_bias(face: FacePoints) -> FloatArray:
    """``face.bias_m``, zeros when the face carries none."""
    return np.zeros(len(face)) if face.bias_m is None else face.bias_m
