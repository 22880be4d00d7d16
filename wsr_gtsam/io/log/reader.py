"""Reading logs: :class:`LogReader` over MCAP files and rosbag2 folders, with its checks.

Reading makes one non-seeking pass over each file (:mod:`.mcap_parse`); content is
checked against ``input`` limits (:class:`~wsr_gtsam.config.InputConfig`) at the scan,
and messages are decoded with the ``rosbags`` CDR deserialiser only when
:meth:`LogReader.records` yields them.

About 650 lines, one class: the checks share the reader's limits, topics and streams,
and splitting them out would pass that state around instead.
"""

from __future__ import annotations

import contextlib
import difflib
import gc
import logging
import math
import struct
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wsr_gtsam.config import InputConfig, TopicsConfig
from wsr_gtsam.errors import ConfigError, LogError
from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.io.log.columns import BLOCK, Columns, columns
from wsr_gtsam.io.log.mcap_parse import _Conn, _damage_report, _FileContents, _McapParser
from wsr_gtsam.io.log.rosbag2 import _log_files, _read_sqlite
from wsr_gtsam.io.log.truth import GROUND_TRUTH_METADATA, _truth_from_metadata
from wsr_gtsam.records import Mount, Record, WindowTruth

log = logging.getLogger(__package__)  # the package's one logger, "wsr_gtsam.io.log"

# Roles are TopicsConfig field names; each accepts these message types.
_ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "cmd_vel": (rt.TWIST, rt.TWIST_STAMPED),
    "odom": (rt.ODOMETRY,),
    "imu": (rt.IMU,),
    "scan": (rt.LASER_SCAN,),
    "tf_static": (rt.TF_MESSAGE,),
    "ground_truth": (rt.ODOMETRY,),
}
_STREAM_ROLES = ("cmd_vel", "odom", "imu", "scan", "ground_truth")


def _remap_hint(
    role: str, topics: Mapping[str, Any], counts: Mapping[str, int], config: TopicsConfig
) -> str:
    """``; remap with --topic odom=/wheel/odom``: the present topics of the role's type.

    Topics another role is configured to read come last (``/ground_truth`` is an
    Odometry too), then the name most like the missing one first.
    """
    want = _ROLE_TYPES[role]
    taken = {getattr(config, r) for r in _ROLE_TYPES if r != role}
    missing = getattr(config, role)
    match = sorted(
        (t for t, s in topics.items() if counts.get(t) and any(w in s.msgtype for w in want)),
        key=lambda t: (t in taken, -difflib.SequenceMatcher(None, t, missing).ratio(), t),
    )
    if not match:
        return f"; remap with --topic {role}=TOPIC (or [topics] {role} in the configuration)"
    return f"; remap with --topic {role}={match[0]}" + (
        f" (also of its type: {', '.join(match[1:])})" if len(match) > 1 else ""
    )


# (type, role) → message converter of the reference decode path (None: Twist, log stamp)
_FROM_MSG: dict[tuple[str, str], Callable[[Any], Record] | None] = {
    (rt.TWIST, "cmd_vel"): None,
    (rt.TWIST_STAMPED, "cmd_vel"): rt.command_from_twist_stamped,
    (rt.ODOMETRY, "odom"): rt.odometry_from_msg,
    (rt.IMU, "imu"): rt.imu_from_msg,
    (rt.LASER_SCAN, "scan"): rt.scan_from_msg,
    (rt.ODOMETRY, "ground_truth"): rt.true_pose_from_msg,
}


@contextlib.contextmanager
def paused_collector() -> Iterator[None]:
    """Python's cyclic garbage collector off for the block (restored after).

    Reading a log allocates a few small objects per message (a tuple and a slice of
    the file for each), hundreds of thousands of them, which live until the log is
    closed; the collector would walk all of them again and again as they accumulate,
    for nothing: they hold no reference cycles. Reference counting still frees
    everything as usual.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a log: type, message count, first/last stamp (ns; header stamp or log time)."""

    topic: str
    msgtype: str
    count: int
    start_ns: int | None
    end_ns: int | None
    backwards: int = 0  # messages whose stamp is earlier than the one before on this topic


@dataclass(frozen=True)
class LogSummary:
    """What a log holds and what was lost reading it."""

    path: str
    files: tuple[str, ...]
    topics: dict[str, TopicSummary]  # every topic in the log, used or not
    roles: dict[str, str]  # TopicsConfig key → topic name, for the topics present
    message_count: int  # messages on the topics the reader yields
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    command_type: str | None  # Twist / TwistStamped, None when the log has no command
    has_mount: bool
    has_window_truth: bool
    truncated: bool
    lost_bytes: int  # bytes of the last, incomplete record(s) that could not be read
    lost_messages_estimate: int  # from the cut chunk's size; 0 if nothing was cut
    recovered_from_partial_chunk: int
    lost_span_ns: tuple[int, int] | None  # log-time span of the cut chunk not recovered
    warnings: tuple[str, ...]
    damaged_chunks: int = 0  # chunks skipped (CRC, compression, broken records)
    damaged_bytes: int = 0  # bytes skipped by resynchronising over broken framing
    lost_messages_damaged: int = 0  # messages lost with them (counted or estimated)

    def counts(self) -> dict[str, int]:
        """Message count per topic name."""
        return {t: s.count for t, s in self.topics.items()}


class LogReader:
    """Reads a log (bare ``.mcap`` or rosbag2 directory) into typed records.

    The file is scanned when the reader is made (cheap: no message is decoded except
    ``tf_static`` and one odometry/scan message for frame names); :meth:`records`
    decodes while it yields. ``require`` names TopicsConfig keys that must have messages.

    Attributes: ``mount`` (base → laser from ``tf_static``, composed through any
    intermediate frames; the base frame is the odometry ``child_frame_id``, the laser
    frame the scans' ``frame_id``; None if absent) and ``window_truth`` (None if absent).
    """

    def __init__(
        self,
        path: str | Path,
        topics: TopicsConfig = TopicsConfig(),  # noqa: B008 - frozen, so sharing is safe
        *,
        require: tuple[str, ...] = ("odom",),
        limits: InputConfig = InputConfig(),  # noqa: B008 - frozen, so sharing is safe
    ) -> None:
        self.path = Path(path)
        self.topics = topics
        self.limits = limits
        for r in require:
            if r not in _ROLE_TYPES:
                raise ConfigError(f"require: unknown topic key {r!r} (one of {list(_ROLE_TYPES)})")
        files, storage = _log_files(self.path)
        with paused_collector():
            self._open(files, storage, require)

    def _open(self, files: list[Path], storage: str, require: tuple[str, ...]) -> None:
        """Parse every file of the log and index its streams."""
        contents: list[_FileContents] = []
        for f in files:
            if storage == "sqlite3":
                contents.append(_read_sqlite(f))
                continue
            try:
                data = f.read_bytes()
            except OSError as e:
                raise LogError(f"{f}: cannot read: {e.strerror}") from None
            contents.append(_McapParser(str(f)).parse(data))
        self._files = tuple(str(f) for f in files)
        self._contents = contents
        self._index(contents, require)

    # The scan: route channels to roles, check types, sort by stamp.
    def _index(self, contents: list[_FileContents], require: tuple[str, ...]) -> None:
        name = str(self.path)
        by_topic: dict[str, list[_Conn]] = {}
        for fc in contents:
            for c in fc.conns:
                by_topic.setdefault(c.topic, []).append(c)
        warnings: list[str] = []
        stamps: list[np.ndarray] = []
        self._streams: list[tuple[str, str, str, list[memoryview | bytes], list[int]]] = []
        self._columns: dict[str, Columns] = {}  # topic → its fields, for one-layout streams
        tf_msgs: list[Any] = []
        topic_summaries = self._index_topics(name, by_topic, warnings, tf_msgs)

        counts = {t: s.count for t, s in topic_summaries.items()}
        present = ", ".join(sorted(t for t, c in counts.items() if c)) or "none"
        for r in require:
            topic = getattr(self.topics, r)
            if not counts.get(topic):
                cut = "; the file is truncated" if any(fc.truncated for fc in contents) else ""
                if any(fc.losses or fc.damaged_spans for fc in contents):
                    cut += "; the file is damaged (what could be read was used)"
                hint = _remap_hint(r, topic_summaries, counts, self.topics)
                raise LogError(
                    f"{name}: no messages on {topic} (topics present: {present}){cut}{hint}"
                )

        self._check_clocks()
        if any(fc.losses or fc.damaged_spans for fc in contents):
            self._check_damage_hole()
        # Merge all streams by a stable sort: equal stamps keep the role order of
        # _STREAM_ROLES (the simulator's record order), then the order stored in the log.
        self._streams.sort(key=lambda x: _STREAM_ROLES.index(x[0]))
        stamps = [np.asarray(x[4], dtype=np.int64) for x in self._streams]
        self._order: np.ndarray
        start: int | None = None
        end: int | None = None
        if stamps:
            all_st = np.concatenate(stamps)
            self._order = np.argsort(all_st, kind="stable")
            self._starts = np.cumsum([0] + [len(s) for s in stamps])
            start, end = int(all_st.min()), int(all_st.max())
        else:
            self._order = np.zeros(0, dtype=np.int64)
            self._starts = np.zeros(1, dtype=np.int64)

        roles_present = {r: getattr(self.topics, r) for r in _ROLE_TYPES}
        roles_present = {r: t for r, t in roles_present.items() if counts.get(t)}
        cmd_type = (
            topic_summaries[self.topics.cmd_vel].msgtype if "cmd_vel" in roles_present else None
        )
        if cmd_type is None:
            warnings.append(
                f"no messages on {self.topics.cmd_vel}:"
                " the estimator falls back to the odometry twist"
            )
        if "imu" not in roles_present:
            warnings.append(
                f"no messages on {self.topics.imu}: no gyro, so the EKF takes the yaw rate"
                " from the command and the window graph estimates no gyro bias"
            )

        self.mount = self._mount(tf_msgs, warnings)
        self.window_truth: WindowTruth | None = None
        for fc in contents:
            for mname, meta in fc.metadata:
                if mname == GROUND_TRUTH_METADATA:
                    self.window_truth = _truth_from_metadata(name, meta)

        self._summary = self._summarise(
            name, contents, topic_summaries, roles_present, cmd_type, warnings, start, end
        )

    def _index_topics(
        self, name: str, by_topic: dict[str, list[_Conn]], warnings: list[str], tf_msgs: list[Any]
    ) -> dict[str, TopicSummary]:
        """Check, stamp and summarise every topic; the role topics become ``self._streams``."""
        role_of = {getattr(self.topics, r): r for r in _ROLE_TYPES}
        topic_summaries: dict[str, TopicSummary] = {}
        for topic, conns in by_topic.items():
            types = {c.msgtype for c in conns}
            role = role_of.get(topic)
            msgs = [m for c in conns for m in c.messages]
            if role is not None and msgs:
                msgtype = conns[0].msgtype
                if len(types) > 1:
                    raise LogError(f"{name}: {topic} carries several types {sorted(types)}")
                if msgtype not in _ROLE_TYPES[role]:
                    want = " or ".join(_ROLE_TYPES[role])
                    raise LogError(f"{name}: {topic} has type {msgtype!r}; expected {want}")
                if conns[0].encoding != "cdr":
                    raise LogError(
                        f"{name}: {topic} uses message encoding {conns[0].encoding!r}; expected cdr"
                    )
                if not rt.ensure_type(msgtype, conns[0].schema):
                    raise LogError(f"{name}: unknown message type {msgtype!r} on {topic}")
                if role == "tf_static":
                    tf_msgs.extend(self._decode(topic, msgtype, raw, t) for t, raw in msgs)
                    st = [t for t, _ in msgs]
                else:
                    # one layout for the whole stream: stamps and checks as columns
                    cols = columns(role, msgtype, [raw for _, raw in msgs])
                    try:
                        st = (
                            cols.stamps_ns.tolist()
                            if cols is not None
                            else [rt.header_stamp_ns(raw) for _, raw in msgs]
                            if msgtype in rt.HEADER_TYPES
                            else [t for t, _ in msgs]
                        )
                    except (struct.error, IndexError):
                        raise LogError(f"{name}: corrupt {msgtype} message on {topic}") from None
                    arr = np.asarray(st, dtype=np.int64)
                    self._check_stamps(topic, arr)
                    keep = self._check_skew(topic, msgs, arr, warnings)
                    if keep is not None:
                        msgs = [m for m, k in zip(msgs, keep, strict=True) if k]
                        arr = arr[keep]
                        st = arr.tolist()
                        cols = cols.take(keep) if cols is not None else None
                    keep = self._check_content(role, topic, msgtype, msgs, arr, warnings, cols)
                    if keep is not None:
                        msgs = [m for m, k in zip(msgs, keep, strict=True) if k]
                        arr = arr[keep]
                        st = arr.tolist()
                        cols = cols.take(keep) if cols is not None else None
                    if cols is not None:
                        self._columns[topic] = cols
                    back = int(np.count_nonzero(np.diff(arr) < 0)) if len(arr) > 1 else 0
                    if back:
                        warnings.append(f"{topic}: stamps go backwards {back} times (re-sorted)")
                    self._streams.append((role, topic, msgtype, [raw for _, raw in msgs], st))
            else:
                st = [t for c in conns for t, _ in c.messages]
                back = 0
            topic_summaries[topic] = TopicSummary(
                topic=topic,
                msgtype=", ".join(sorted(types)),
                count=len(msgs),
                start_ns=min(st) if st else None,
                end_ns=max(st) if st else None,
                backwards=back if role not in (None, "tf_static") else 0,
            )
        return topic_summaries

    def _summarise(
        self,
        name: str,
        contents: list[_FileContents],
        topic_summaries: dict[str, TopicSummary],
        roles_present: dict[str, str],
        cmd_type: str | None,
        warnings: list[str],
        start: int | None,
        end: int | None,
    ) -> LogSummary:
        """The summary of an indexed log; logs the truncation and damage, and refuses a log
        that lost more than ``input.max_damage_lost_fraction`` of its messages."""
        truncated = any(fc.truncated for fc in contents)
        lost = sum(fc.lost_bytes for fc in contents)
        lost_est = sum(fc.lost_messages_estimate for fc in contents)
        recovered = sum(fc.recovered_partial for fc in contents)
        span = next((fc.lost_span_ns for fc in contents if fc.lost_span_ns), None)
        if truncated:
            msg = (
                f"{name}: truncated (no MCAP footer): {lost} B of an incomplete record lost"
                + (f", about {lost_est} message(s)" if lost_est else "")
                + (f"; {recovered} messages recovered from the cut chunk" if recovered else "")
            )
            warnings.insert(0, msg)
            log.warning(msg)
        for w in warnings[1 if truncated else 0 :]:
            log.info("%s: %s", name, w)
        damage = [_damage_report(fc) for fc in contents]
        lost_n = sum(d[3] for d in damage)
        kept_n = sum(len(c.messages) for fc in contents for c in fc.conns)
        frac = lost_n / (lost_n + kept_n) if lost_n else 0.0
        if frac > self.limits.max_damage_lost_fraction:
            raise LogError(
                f"{name}: damaged: {lost_n} of {lost_n + kept_n} messages lost ({frac:.0%};"
                f" more than input.max_damage_lost_fraction ="
                f" {self.limits.max_damage_lost_fraction:g}): too little left to estimate"
            )
        for text, *_ in damage:
            if text:
                warnings.insert(0, text)
                log.warning("%s", text)

        return LogSummary(
            path=name,
            files=self._files,
            topics=topic_summaries,
            roles=roles_present,
            message_count=len(self._order),
            start_ns=start,
            end_ns=end,
            duration_s=(end - start) / 1e9 if start is not None and end is not None else 0.0,
            command_type=cmd_type,
            has_mount=self.mount is not None,
            has_window_truth=self.window_truth is not None,
            truncated=truncated,
            lost_bytes=lost,
            lost_messages_estimate=lost_est,
            recovered_from_partial_chunk=recovered,
            lost_span_ns=span,
            warnings=tuple(warnings),
            damaged_chunks=sum(d[1] for d in damage),
            damaged_bytes=sum(d[2] for d in damage),
            lost_messages_damaged=sum(d[3] for d in damage),
        )

    # Content checks at the scan: a log that would give a wrong answer is refused (or
    # its impossible messages dropped and counted) before any estimation starts.
    def _check_stamps(self, topic: str, arr: np.ndarray) -> None:
        """Negative stamps (a wrapped int32 seconds field) or a jump past the gap limit."""
        name, lim = str(self.path), self.limits
        if not len(arr):
            return
        neg = np.flatnonzero(arr < 0)
        if len(neg):
            i = int(neg[0])
            raise LogError(
                f"{name}: {topic}: header stamp {int(arr[i])} ns of message {i} is negative"
                " (its int32 seconds wrapped, or the clock is unset)"
            )
        if len(arr) > 1:
            d = np.diff(arr)
            big = np.flatnonzero(np.abs(d) > lim.max_gap_s * 1e9)
            if len(big):
                i = int(big[0])
                raise LogError(
                    f"{name}: {topic} at stamp {int(arr[i + 1])} ns: the stamp jumps by"
                    f" {d[i] / 1e9:+.6g} s from the message before (more than"
                    f" input.max_gap_s = {lim.max_gap_s:g} s)"
                )

    def _check_skew(
        self,
        topic: str,
        msgs: list[tuple[int, memoryview | bytes]],
        arr: np.ndarray,
        warnings: list[str],
    ) -> np.ndarray | None:
        """Drop messages whose header stamp is far off their recording time (log time).

        Used only where the log times are usable: non-decreasing in file order,
        spanning time, and at the stamps' rate. The usual offset (the topic's median
        of stamp − log time) may be anything (a sensor clock); a message beyond
        ``max_stamp_skew_s`` of it is misplaced in time — re-sorting it would put its
        data at the wrong pose.
        """
        if len(msgs) < 3:
            return None
        logt = np.fromiter((t for t, _ in msgs), dtype=np.int64, count=len(msgs))
        if np.any(np.diff(logt) < 0) or logt[-1] == logt[0]:
            return None
        off = arr - logt
        # The usual offset: a median that occurs, and on a tie the later stamps — a
        # message is received after it is stamped, so extra delay is what misplaces.
        med = int(np.percentile(off, 50, method="higher"))
        bad = np.abs(off - med) > self.limits.max_stamp_skew_s * 1e9
        n = int(np.count_nonzero(bad))
        if not n:
            return None
        # Stamps on a clock running at another rate than the recorder's (simulated time
        # faster than real time) drift from the log times by design: no check then.
        kt, ka = logt[~bad], arr[~bad]
        if len(kt) < 2 or kt[-1] == kt[0] or abs((ka[-1] - ka[0]) / (kt[-1] - kt[0]) - 1) > 0.05:
            return None
        i = int(np.flatnonzero(bad)[0])
        warnings.append(
            f"{topic}: {n} of {len(msgs)} messages dropped: header stamp more than"
            f" input.max_stamp_skew_s = {self.limits.max_stamp_skew_s:g} s off their recording"
            f" time (first at stamp {int(arr[i])} ns, {(off[i] - med) / 1e9:+.6g} s)"
        )
        return np.asarray(~bad)

    def _check_damage_hole(self) -> None:
        """After damage: the longest stretch without odometry must stay estimable."""
        lim = self.limits
        for role, topic, _, _, st in self._streams:
            if role != "odom" or len(st) < 2:
                continue
            arr = np.sort(np.asarray(st, dtype=np.int64))
            d = np.diff(arr)
            i = int(np.argmax(d))
            if d[i] > lim.max_damage_hole_s * 1e9:
                raise LogError(
                    f"{self.path}: damaged: {topic} has a hole of {d[i] / 1e9:.3g} s after stamp"
                    f" {int(arr[i])} ns where data were lost (more than input.max_damage_hole_s"
                    f" = {lim.max_damage_hole_s:g} s): too little left to place the window"
                )

    def _check_clocks(self) -> None:
        """Streams on clocks too far apart to be one recording (the merged stamps' gaps)."""
        name, lim = str(self.path), self.limits
        spans = sorted((st[0], st[-1], topic) for _, topic, _, _, st in self._streams if st)
        end = None
        for lo, hi, topic in spans:
            if end is not None and lo - end[0] > lim.max_gap_s * 1e9:
                raise LogError(
                    f"{name}: {topic} at stamp {lo} ns starts {(lo - end[0]) / 1e9:.6g} s after"
                    f" {end[1]} ends (more than input.max_gap_s = {lim.max_gap_s:g} s):"
                    " the topics are on different clocks"
                )
            if end is None or hi > end[0]:
                end = (hi, topic)

    def _check_content(
        self,
        role: str,
        topic: str,
        msgtype: str,
        msgs: list[tuple[int, memoryview | bytes]],
        stamps: np.ndarray,
        warnings: list[str],
        cols: Columns | None = None,
    ) -> np.ndarray | None:
        """Scan geometry (an error) and quaternion norms (a drop); the mask of kept messages."""
        name, lim = str(self.path), self.limits
        if role == "scan":
            for (t, raw), stamp in zip(msgs, stamps.tolist(), strict=True):
                self._check_scan(topic, msgtype, raw, t, stamp)
            return None
        if role not in ("odom", "ground_truth", "imu"):
            return None
        bad: list[tuple[int, float]] = []
        if cols is not None:
            norms = cols.quaternion_norms()
            off = cols.has_quat & ~(np.abs(norms - 1.0) <= lim.quaternion_tolerance)
            keep = ~off
            at = np.flatnonzero(off)
            bad = list(zip(stamps[at].tolist(), norms[at].tolist(), strict=True))
        else:
            keep = np.ones(len(msgs), dtype=bool)
            for i, ((t, raw), stamp) in enumerate(zip(msgs, stamps.tolist(), strict=True)):
                norm = self._quaternion_norm(role, topic, msgtype, raw, t)
                if norm is not None and not abs(norm - 1.0) <= lim.quaternion_tolerance:
                    keep[i] = False
                    bad.append((stamp, norm))
        if not bad:
            return None
        what = "pose orientation" if role != "imu" else "orientation"
        if not keep.any():
            raise LogError(
                f"{name}: {topic} at stamp {bad[0][0]} ns: every message's {what} quaternion"
                f" has a norm off 1 by more than {lim.quaternion_tolerance:g}"
                f" (first: {bad[0][1]:.6g})"
            )
        warnings.append(
            f"{topic}: {len(bad)} of {len(msgs)} messages dropped: {what} quaternion norm off 1"
            f" by more than {lim.quaternion_tolerance:g} (first at stamp {bad[0][0]} ns:"
            f" {bad[0][1]:.6g})"
        )
        return keep

    def _quaternion_norm(
        self, role: str, topic: str, msgtype: str, raw: memoryview | bytes, t: int
    ) -> float | None:
        """The norm of a message's quaternion; None where it carries none (IMU cov[0] = −1)."""
        try:
            if rt.is_cdr_le(raw):
                if role == "imu":
                    q, cov0 = rt.imu_orientation(raw)
                    if cov0 == -1.0:
                        return None
                else:
                    q = rt.odometry_quaternion(raw)
            else:
                msg = self._decode(topic, msgtype, raw, t)
                o = msg.orientation if role == "imu" else msg.pose.pose.orientation
                if role == "imu" and float(msg.orientation_covariance[0]) == -1.0:
                    return None
                q = (o.x, o.y, o.z, o.w)
        except (struct.error, ValueError, IndexError):
            return None  # a payload too short: the decoder reports it when it gets there
        return math.sqrt(sum(v * v for v in q)) if all(math.isfinite(v) for v in q) else math.nan

    def _check_scan(
        self, topic: str, msgtype: str, raw: memoryview | bytes, t: int, stamp: int
    ) -> None:
        """angle_increment non-zero and finite; angle_max that of the last ray."""
        name, lim = str(self.path), self.limits
        try:
            if rt.is_cdr_le(raw):
                a_min, a_max, inc, n = rt.scan_geometry(raw)
            else:
                msg = self._decode(topic, msgtype, raw, t)
                a_min, a_max = float(msg.angle_min), float(msg.angle_max)
                inc, n = float(msg.angle_increment), len(msg.ranges)
        except (struct.error, ValueError, IndexError):
            return  # a payload too short: the decoder reports it when it gets there
        where = f"{name}: {topic} at stamp {stamp} ns"
        for field_name, v in (("angle_min", a_min), ("angle_max", a_max)):
            if not math.isfinite(v):
                raise LogError(f"{where}: {field_name} is {v}")
        if n < 2:
            return
        # A clockwise scanner (the RPLIDAR driver) writes a negative increment with
        # angle_max below angle_min: consistent, so fine; zero or non-finite is not.
        if not (math.isfinite(inc) and inc != 0):
            raise LogError(f"{where}: angle_increment is {inc:.6g} (must be non-zero and finite)")
        last = a_min + (n - 1) * inc
        if not abs(last - a_max) <= abs(inc) + lim.scan_angle_tolerance_rad:
            raise LogError(
                f"{where}: angle_max is {a_max:.6g} rad but angle_min + (n−1)·angle_increment"
                f" is {last:.6g} rad (n = {n}): inconsistent scan geometry"
            )

    def _decode(self, topic: str, msgtype: str, raw: memoryview | bytes, stamp: int) -> Any:
        try:
            return rt.deserialize(raw, msgtype)
        except Exception as e:
            raise LogError(
                f"{self.path}: cannot decode {msgtype} on {topic} at stamp {stamp} ns: {e}"
            ) from None

    def _first(self, role: str) -> Any | None:
        for r, topic, msgtype, raws, st in self._streams:
            if r == role and raws:
                return self._decode(topic, msgtype, raws[0], st[0])
        return None

    def _mount(self, tf_msgs: list[Any], warnings: list[str]) -> Mount | None:
        if not tf_msgs:
            return None
        try:
            tree = rt.transforms_from_tf(tf_msgs, self.limits.quaternion_tolerance)
        except LogError as e:
            raise LogError(f"{self.path}: {self.topics.tf_static}: {e}") from None
        odom, scan = self._first("odom"), self._first("scan")
        base = (odom.child_frame_id if odom is not None else "") or "base_link"
        laser = (scan.header.frame_id if scan is not None else "") or "laser"
        try:
            mount = rt.mount_from_tf(tree, base, laser)
        except LogError as e:
            raise LogError(f"{self.path}: {e}") from None
        if mount is None:
            warnings.append(
                f"{self.topics.tf_static}: no transform chain {base} → {laser}"
                f" (frames: {', '.join(sorted(set(tree) | {p for p, _ in tree.values()}))})"
            )
        return mount

    def records(self) -> Iterator[Record]:
        """Command/Odometry/Imu/Scan/TruePose in header-stamp order (Twist: log time).

        Ties (equal stamps) are ordered Command, Odometry, Imu, Scan, TruePose (the
        simulator's order), and within a topic by the order the messages are stored in
        the log (file order, then the rosbag2 file list). Stamps that go backwards are
        re-sorted, not dropped.
        """
        return self._merged(fast=True)

    def records_reference(self) -> Iterator[Record]:
        """:meth:`records` through the rosbags deserialiser only (the reference decode path)."""
        return self._merged(fast=False)

    def _merged(self, *, fast: bool) -> Iterator[Record]:
        # Stream and in-stream index of every merged position (searchsorted over the
        # stream offsets), as Python ints: this loop runs once per message.
        which = np.searchsorted(self._starts, self._order, side="right") - 1
        local = (self._order - self._starts[which]).tolist()
        streams = self._streams
        direct = [rt.fast_decoder(m, r) if fast else None for r, _, m, _, _ in streams]
        # one-layout streams: records built from their columns, a block at a time
        cols = [self._columns.get(t) if fast else None for _, t, _, _, _ in streams]
        blocks: list[tuple[int, list[Record]]] = [(0, []) for _ in streams]
        is_le = rt.is_cdr_le
        for i, s in zip(local, which.tolist(), strict=True):
            c = cols[s]
            if c is not None:
                lo, recs = blocks[s]
                if not lo <= i < lo + len(recs):
                    lo = i - i % BLOCK
                    recs = c.records(streams[s][0], lo, lo + BLOCK)
                    blocks[s] = (lo, recs)
                yield recs[i - lo]
                continue
            role, topic, msgtype, raws, st = streams[s]
            raw, stamp = raws[i], st[i]
            decode = direct[s]
            if decode is not None and is_le(raw):
                try:
                    rec = decode(raw, stamp)
                except (struct.error, ValueError) as e:
                    raise LogError(
                        f"{self.path}: cannot decode {msgtype} on {topic} at stamp {stamp} ns: {e}"
                    ) from None
            else:
                rec = self._reference_record(role, topic, msgtype, raw, stamp)
            yield rec

    def _reference_record(
        self, role: str, topic: str, msgtype: str, raw: memoryview | bytes, stamp: int
    ) -> Record:
        msg = self._decode(topic, msgtype, raw, stamp)
        f = _FROM_MSG[(msgtype, role)]
        try:
            return rt.command_from_twist(msg, stamp) if f is None else f(msg)
        except Exception as e:
            raise LogError(
                f"{self.path}: bad {msgtype} on {topic} at stamp {stamp} ns: {e}"
            ) from None

    def summary(self) -> LogSummary:
        """Per-topic counts, start/end stamps, duration, truncation losses, warnings."""
        return self._summary

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Drop the file contents held in memory."""
        self._streams = []
        self._columns = {}
        self._contents = []
        self._order = np.zeros(0, dtype=np.int64)


# --- writing -------------------------------------------------------------------------------
