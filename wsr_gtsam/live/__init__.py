"""Live: the one incremental estimator fed as messages arrive, streamed to a sink.

``sources.py`` where records come from (a list, a replayed log, the robot);
``reorder.py`` late records put back in stamp order; ``runner.py`` the loop, its
threads and the frame-aware refreshes; ``results.py`` what a run produced.
"""

from wsr_gtsam.live.reorder import ReorderBuffer
from wsr_gtsam.live.results import LIVE_STATS_FILE, LatencyStats, LiveResult, write_live_result
from wsr_gtsam.live.runner import (
    DOTS_TOPIC,
    DOTS_TYPE,
    PATH_TOPIC,
    PATH_TYPE,
    WINDOW_PATH_TOPIC,
    WINDOW_TOPIC,
    WINDOW_TYPE,
    LiveOptions,
    LiveRunner,
    LiveSink,
    run_live,
)
from wsr_gtsam.live.sources import HardwareSource, RecordsSource, ReplaySource, Source

__all__ = [
    "DOTS_TOPIC",
    "DOTS_TYPE",
    "LIVE_STATS_FILE",
    "PATH_TOPIC",
    "PATH_TYPE",
    "WINDOW_PATH_TOPIC",
    "WINDOW_TOPIC",
    "WINDOW_TYPE",
    "HardwareSource",
    "LatencyStats",
    "LiveOptions",
    "LiveResult",
    "LiveRunner",
    "LiveSink",
    "RecordsSource",
    "ReorderBuffer",
    "ReplaySource",
    "Source",
    "run_live",
    "write_live_result",
]
