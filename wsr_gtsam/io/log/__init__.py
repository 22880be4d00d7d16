"""Logs: MCAP files with ROS 2 messages (``cdr`` encoding, ``ros2msg`` schemas), in and out.

:class:`LogWriter` writes what the simulator and the drivers produce; :class:`LogReader`
reads those, a bare ``.mcap`` from any ROS 2 tool, or a rosbag2 directory
(``metadata.yaml`` + ``.mcap`` files, or ``.db3`` via rosbags). Topics are those of
:class:`~wsr_gtsam.config.TopicsConfig` (remappable); types as in docs/design.md,
"Topics and log format".

Reading makes one non-seeking pass over each file (the summary section is never
needed), so a file cut off mid-recording still yields every complete chunk, plus the
complete messages at the start of the cut chunk. Damage is recovered as ``mcap
recover`` does: chunks are CRC-checked as the ``mcap`` package checks them, a damaged
one is skipped and its messages counted as lost, broken framing is crossed by a linear
scan for the next intact chunk (:mod:`.mcap_parse`); :meth:`LogReader.summary`
reports what was lost. Content is checked at the scan against ``input`` limits
(:class:`~wsr_gtsam.config.InputConfig`): wrapped or jumping stamps, inconsistent scan
geometry and bad tf rotations are errors; quaternions off norm 1 and misplaced stamps
are dropped and counted. :func:`repair_log` writes a whole MCAP of what is left.
Messages are decoded with the ``rosbags`` CDR deserialiser only when
:meth:`LogReader.records` yields them; sorting uses the header stamp read straight
from the CDR bytes.

**Ground truth metadata.** A simulated log carries the true window as the MCAP
metadata record named ``wsr.ground_truth``. MCAP metadata is a map of strings; its keys:

- ``format``: ``"wsr.ground_truth/1"``
- ``corners``: JSON array of ``[x, y]`` pairs, metres, ``odom`` frame, counter-clockwise
  (inner outline of the frame), e.g. ``"[[0.0, 0.0], [0.9, 0.0], [0.9, 1.8], [0.0, 1.8]]"``
- ``frame_height_m``: JSON number, metres
- ``extra``: JSON object of string → string (free-form notes; may be ``"{}"``)
"""

from wsr_gtsam.io.log.reader import LogReader, LogSummary, TopicSummary, paused_collector
from wsr_gtsam.io.log.repair import RepairResult, repair_log
from wsr_gtsam.io.log.truth import GROUND_TRUTH_METADATA
from wsr_gtsam.io.log.writer import LogWriter
from wsr_gtsam.io.ros_types import path_msg, pointcloud_msg, polygon_msg

__all__ = [
    "GROUND_TRUTH_METADATA",
    "LogReader",
    "LogSummary",
    "LogWriter",
    "RepairResult",
    "TopicSummary",
    "path_msg",
    "paused_collector",
    "pointcloud_msg",
    "polygon_msg",
    "repair_log",
]
