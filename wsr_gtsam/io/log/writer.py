"""Writing MCAP logs of ROS 2 messages: :class:`LogWriter`."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from wsr_gtsam.config import TopicsConfig
from wsr_gtsam.errors import LogError
from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.io.log.truth import GROUND_TRUTH_METADATA, truth_metadata
from wsr_gtsam.records import Command, Imu, Mount, Odometry, Record, Scan, TruePose, WindowTruth

_LIBRARY = "wsr-gtsam"

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}


class LogWriter:
    """Writes records as an MCAP log with ROS 2 schemas; chunked and compressed.

    Use as a context manager. With ``atomic=True`` (default) the log is written to a
    hidden ``.NAME.part`` file next to ``path`` and renamed on :meth:`close`; if the
    ``with`` block raises, the partial file is removed (nothing half-written is left).
    With ``atomic=False`` (recorders) the file is written in place and an exception
    still finishes it, so everything recorded stays readable; a crash leaves every
    chunk ended by :meth:`flush` (or by filling up) readable by :class:`LogReader`.

    ``stamped_commands`` writes commands as TwistStamped instead of Twist.
    """

    def __init__(
        self,
        path: str | Path,
        topics: TopicsConfig = TopicsConfig(),  # noqa: B008 - frozen, so sharing is safe
        *,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        atomic: bool = True,
        stamped_commands: bool = False,
        odom_frame: str = "odom",
        base_frame: str = "base_link",
        laser_frame: str = "laser",
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        self.topics = topics
        if compression not in _COMPRESSION:
            raise LogError(f"{self.path}: unknown compression {compression!r} (zstd, lz4 or none)")
        if chunk_size <= 0:
            raise LogError(f"{self.path}: chunk_size must be positive, got {chunk_size}")
        self._atomic = atomic
        self._fsync = fsync
        self._stamped = stamped_commands
        self._frames = (odom_frame, base_frame, laser_frame)
        self._target = self.path.with_name(f".{self.path.name}.part") if atomic else self.path
        try:
            self._stream = self._target.open("wb")
        except OSError as e:
            raise LogError(f"{self.path}: cannot create: {e.strerror}") from None
        self._mcap = McapWriter(
            self._stream,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
        )
        self._mcap.start(profile="ros2", library=_LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._closed = False

    def _channel(self, topic: str, msgtype: str) -> int:
        got = self._channels.get(topic)
        if got is not None:
            if got[1] != msgtype:
                raise LogError(f"{self.path}: {topic} already carries {got[1]}, not {msgtype}")
            return got[0]
        if msgtype not in self._schemas:
            try:
                text = rt.msgdef_text(msgtype)
            except Exception:
                raise LogError(f"{self.path}: unknown message type {msgtype!r}") from None
            self._schemas[msgtype] = self._mcap.register_schema(
                name=msgtype, encoding="ros2msg", data=text.encode()
            )
        cid = self._mcap.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[msgtype]
        )
        self._channels[topic] = (cid, msgtype)
        return cid

    def _put(self, topic: str, msgtype: str, msg: object, stamp_ns: int) -> None:
        if self._closed:
            raise LogError(f"{self.path}: write after close")
        if stamp_ns < 0:
            raise LogError(f"{self.path}: {topic} stamp {stamp_ns} ns is negative")
        cid = self._channel(topic, msgtype)
        try:
            data = rt.serialize(msg, msgtype)
        except Exception as e:
            raise LogError(f"{self.path}: cannot serialise {msgtype} for {topic}: {e}") from None
        self._mcap.add_message(
            channel_id=cid, log_time=int(stamp_ns), data=data, publish_time=int(stamp_ns)
        )

    def write(self, record: Record) -> None:
        """Write one record on its topic (Command→cmd_vel, Odometry→odom, Imu→imu, Scan→scan,
        TruePose→ground_truth); the log time is the record's stamp."""
        odom_f, base_f, laser_f = self._frames
        tp = self.topics
        try:
            if isinstance(record, Command):
                if self._stamped:
                    self._put(
                        tp.cmd_vel, rt.TWIST_STAMPED, rt.twist_stamped_msg(record, base_f),
                        record.stamp_ns,
                    )  # fmt: skip
                else:
                    self._put(tp.cmd_vel, rt.TWIST, rt.twist_msg(record), record.stamp_ns)
            elif isinstance(record, Odometry):
                msg = rt.odometry_msg(
                    record.stamp_ns, record.x, record.y, record.theta, record.v, record.omega,
                    frame_id=odom_f, child_frame_id=base_f,
                )  # fmt: skip
                self._put(tp.odom, rt.ODOMETRY, msg, record.stamp_ns)
            elif isinstance(record, Imu):
                self._put(tp.imu, rt.IMU, rt.imu_msg(record, base_f), record.stamp_ns)
            elif isinstance(record, Scan):
                self._put(tp.scan, rt.LASER_SCAN, rt.scan_msg(record, laser_f), record.stamp_ns)
            elif isinstance(record, TruePose):
                msg = rt.odometry_msg(
                    record.stamp_ns, record.x, record.y, record.theta,
                    frame_id=odom_f, child_frame_id=base_f,
                )  # fmt: skip
                self._put(tp.ground_truth, rt.ODOMETRY, msg, record.stamp_ns)
            else:
                raise LogError(f"{self.path}: cannot write a {type(record).__name__}")
        except LogError as e:
            # Message builders name no file; say which log the bad record was meant for.
            if not str(e).startswith(str(self.path)):
                raise LogError(f"{self.path}: {type(record).__name__}: {e}") from None
            raise

    def write_mount(self, mount: Mount, stamp_ns: int = 0) -> None:
        """The laser mount as a ``tf_static`` TFMessage (parent → child)."""
        self._put(self.topics.tf_static, rt.TF_MESSAGE, rt.tf_static_msg(mount, stamp_ns), stamp_ns)

    def write_window_truth(self, truth: WindowTruth) -> None:
        """The true window as the ``wsr.ground_truth`` metadata record."""
        if self._closed:
            raise LogError(f"{self.path}: write after close")
        self._mcap.add_metadata(GROUND_TRUTH_METADATA, truth_metadata(truth))

    def write_message(self, topic: str, msgtype: str, msg: object, stamp_ns: int) -> None:
        """Any rosbags-typed message (e.g. from :func:`path_msg`) on ``topic`` at ``stamp_ns``."""
        self._put(topic, msgtype, msg, stamp_ns)

    def flush(self) -> None:
        """End the current chunk and push it to disk (fsync), so a crash keeps it."""
        if self._closed:
            return
        self._mcap.flush()
        if self._fsync:
            os.fsync(self._stream.fileno())

    def close(self) -> None:
        """Finish the file (summary, footer) and, if atomic, move it into place."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()
            self._stream.flush()
            if self._fsync:
                os.fsync(self._stream.fileno())
        finally:
            self._stream.close()
        if self._atomic:
            self._target.replace(self.path)

    def abort(self) -> None:
        """Stop writing; an atomic writer removes its partial file, an in-place one finishes."""
        if self._closed:
            return
        if not self._atomic:
            self.close()
            return
        self._closed = True
        self._stream.close()
        with contextlib.suppress(FileNotFoundError):
            self._target.unlink()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
