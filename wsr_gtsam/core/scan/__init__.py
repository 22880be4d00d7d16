"""Vertical scans → frame-face points in base_link (docs/design.md, "Frame dots").

A scan's valid rays are moved from the ``laser`` frame into ``base_link`` in 3D
through the :class:`~wsr_gtsam.records.Mount`; ray ``i`` carries its own instant
``stamp + i·time_increment`` because a revolution takes ~0.1 s while the robot
moves. Points whose base_link height ``z`` lies in the frame band are frame
candidates; on each side of the robot (+y left, −y right) the nearest cluster in
``|y|`` holds the frame. The frame's inner face is vertical and the scan plane is
vertical, so the face shows up in the cluster as a vertical line (one ``|y|``,
many ``z``) — unlike the frame's top (one ``z``, many ``|y|``) that follows it in
the same cluster. Only the face points are kept: they are what the window's inner
outline is made of.

A far face gets a handful of rays. Its few in-band points are taken as face
only where the ray geometry says they are: below the frame's top (its height
learned from the near side's dense cluster), and not behind a top that the
neighbouring steeper ray hit nearer (a mixed pixel at the frame's outer edge,
or something beyond the frame). When the rays see only the top, the face was
missed between two rays; the steeper neighbour's return just below the band,
within a frame width inward, is then the face; and where a far point's steeper
neighbour returned just below the band, nearer than the point by more than the
pair's noise, the point landed on the top (its height shifted by a bracket's
roll) and the neighbour is the face. Every kept point carries a σ
from its own ray (range noise projected on the lateral direction) and a
profile bias bound: how far from the face a far point can lie on a bevelled top
edge or a bead in the glass corner (docs/design.md, Frame dots). A bead that one
scan's one or two near rays cannot show is learned across scans (``FrameTop``):
once seen, near faces are read past it.
"""

from __future__ import annotations

from wsr_gtsam.core.scan.fast import (
    ExtractionStats,
    FrameTop,
    extract_faces,
    frame_face_points,
    scan_points_base,
)
from wsr_gtsam.core.scan.records import (
    INVALID_REASONS,
    LEFT,
    RIGHT,
    FaceArrays,
    FacePoints,
    ScanPoints,
    face_bias,
    face_sigma,
)
from wsr_gtsam.core.scan.reference import frame_face_points_reference, scan_points_base_reference

__all__ = [
    "INVALID_REASONS",
    "LEFT",
    "RIGHT",
    "ExtractionStats",
    "FaceArrays",
    "FacePoints",
    "FrameTop",
    "ScanPoints",
    "extract_faces",
    "face_bias",
    "face_sigma",
    "frame_face_points",
    "frame_face_points_reference",
    "scan_points_base",
    "scan_points_base_reference",
]
