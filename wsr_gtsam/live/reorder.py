"""Late and out-of-order records put back in stamp order within a bounded window."""

from __future__ import annotations

import heapq
import logging

import numpy as np

from wsr_gtsam.config import TopicsConfig
from wsr_gtsam.errors import ConfigError, InputError
from wsr_gtsam.records import Command, Imu, Odometry, Record, Scan, TruePose

log = logging.getLogger(__name__)

# Tie order of equal stamps: the log reader's (and simulator's) order, so a live
# run releases exactly the sequence a batch run reads.
_RANK: dict[type, int] = {Command: 0, Odometry: 1, Imu: 2, Scan: 3, TruePose: 4}


def _topic_of(record: object, topics: TopicsConfig) -> str:
    names = {
        Command: topics.cmd_vel,
        Odometry: topics.odom,
        Imu: topics.imu,
        Scan: topics.scan,
        TruePose: topics.ground_truth,
    }
    return names.get(type(record), type(record).__name__)


class ReorderBuffer:
    """Releases records in stamp order once they are ``window_ns`` older than the newest.

    A record whose stamp lies before the last released one arrived too late to
    be put in order: it is dropped and counted per topic (``dropped``).
    """

    def __init__(self, window_ns: int, topics: TopicsConfig = TopicsConfig()) -> None:  # noqa: B008
        if window_ns < 0:
            raise ConfigError(f"live reorder window must be ≥ 0, got {window_ns} ns")
        self.window_ns = int(window_ns)
        self.topics = topics
        self.dropped: dict[str, int] = {}
        self._heap: list[tuple[int, int, int, Record, float]] = []
        self._seq = 0
        self._newest: int | None = None
        self._released: int | None = None

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, record: Record, due: float) -> list[tuple[Record, float]]:
        """Add one record (``due``: its schedule time, carried along); returns what is released."""
        stamp = record.stamp_ns
        if isinstance(stamp, bool) or not isinstance(stamp, int | np.integer):
            raise InputError(
                f"{_topic_of(record, self.topics)} message: stamp {stamp!r} "
                "is not integer nanoseconds"
            )
        stamp = int(stamp)
        if self._released is not None and stamp < self._released:
            topic = _topic_of(record, self.topics)
            n = self.dropped.get(topic, 0) + 1
            self.dropped[topic] = n
            if n <= 5 or n % 100 == 0:
                log.warning(
                    "%s message at stamp %d ns arrived %.3f s after newer data was processed "
                    "(reorder window %.3f s): dropped (%d so far)",
                    topic,
                    stamp,
                    (self._released - stamp) * 1e-9,
                    self.window_ns * 1e-9,
                    n,
                )
            return []
        heapq.heappush(self._heap, (stamp, _RANK.get(type(record), 9), self._seq, record, due))
        self._seq += 1
        if self._newest is None or stamp > self._newest:
            self._newest = stamp
        upto = self._newest - self.window_ns
        if self._heap[0][0] > upto:  # the common case: nothing old enough yet
            return []
        return self._release(upto)

    def flush(self) -> list[tuple[Record, float]]:
        """Release everything held (end of input, or the source went quiet)."""
        if not self._heap:
            return []
        return self._release(max(h[0] for h in self._heap))

    def _release(self, upto: int) -> list[tuple[Record, float]]:
        out: list[tuple[Record, float]] = []
        while self._heap and self._heap[0][0] <= upto:
            stamp, _, _, rec, due = heapq.heappop(self._heap)
            self._released = stamp
            out.append((rec, due))
        return out
