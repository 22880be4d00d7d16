"""Fuzz campaign: damaged and hostile logs through ``wsr optimize``, every outcome classified.

A tiny simulated log (one lap of a 0.5 × 0.5 m window, 2° scans) is mutated, seeded,
in two families:

* byte-level: bit flips, overwritten / zeroed / deleted / duplicated spans, truncation,
  damage to the header, the footer, the summary or the data-end record, empty and random
  files, and rosbag2 directories with a broken ``metadata.yaml``;
* semantic: valid MCAP whose content is hostile — stamps that wrap the int32 seconds or
  jump, negated or non-finite ``angle_increment``, inconsistent ``angle_max``, quaternions
  of the wrong norm (odometry, IMU, tf), NaN ranges, absurd speeds, stamps going
  backwards, missing topics.

Each case runs ``wsr optimize CASE --out DIR --no-report`` in a subprocess with a
timeout and is classified (:data:`OUTCOMES`): ``ok``, ``clean error`` (rc 1, one
``error:`` line naming the file, no warning kind repeated), ``error without the file``,
``several lines``, ``traceback``, ``signal``, ``hang``, ``partial output`` or ``wrong
window`` (rc 0 with the optimised window more than 10 mm from the simulator's truth).

``python -m benchmarks.fuzz [--cases 1000] [--jobs 2] [--mode fork|exec] [--code DIR]``
writes ``benchmarks/results/fuzz.md``; ``--mode exec --code DIR`` runs another
checkout's ``wsr_gtsam`` in fresh interpreters.
The test suite imports :func:`make_base`, :func:`make_cases` and :func:`run_cases`
for its fixed sample.
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import math
import os
import random
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "fuzz.md"
TOLERANCE_M = 0.010  # a window further than this from the truth, with rc 0, is wrong
TIMEOUT_S = 60.0

OUTCOMES = (
    "ok",
    "clean error",
    "error without the file",
    "several lines",
    "traceback",
    "signal",
    "hang",
    "partial output",
    "wrong window",
)
BAD = ("traceback", "signal", "hang", "partial output", "wrong window")


@dataclass(frozen=True)
class Case:
    """One mutated log: its id, family, mutation kind and where it was written."""

    index: int
    family: str  # "byte" or "semantic"
    kind: str
    path: Path
    preset: str


@dataclass(frozen=True)
class Outcome:
    """What ``wsr optimize`` did with one case."""

    case: Case
    outcome: str
    rc: int | None
    seconds: float
    error_line: str
    detail: str = ""


# --- the base log -------------------------------------------------------------------------


@dataclass(frozen=True)
class Base:
    """The tiny simulated log every case mutates, with its true window corners."""

    path: Path
    data: bytes
    corners: tuple[tuple[float, float], ...]


def make_base(directory: Path, seed: int = 1) -> Base:
    """Simulate the base log (one lap of 0.5 × 0.5 m, 2° scans) into ``directory``."""
    from wsr_gtsam.sim.simulate import sim_config_from_options, simulate, write_simulation

    directory.mkdir(parents=True, exist_ok=True)
    cfg = sim_config_from_options(
        window="0.5x0.5", polygon=None, laps=1, direction="ccw", noise="paper",
        scene="lab", scan_resolution_deg=2.0,
    )  # fmt: skip
    sim = simulate(cfg, seed=seed)
    path = write_simulation(sim, directory / "base.mcap")
    return Base(Path(path), Path(path).read_bytes(), tuple(sim.truth.corners))


# --- byte-level mutations -------------------------------------------------------------------


def _summary_start(data: bytes) -> int | None:
    # Footer: opcode 0x02, length 20, summary_start u64, summary_offset_start u64, crc u32.
    if len(data) < 37 or data[-37] != 0x02:
        return None
    start = int.from_bytes(data[-28:-20], "little")
    return start if 8 < start < len(data) - 37 else None


def _data_end(data: bytes) -> int | None:
    start = _summary_start(data)
    if start is None or start < 13 or data[start - 13] != 0x0F:
        return None
    return start - 13


def _span(rng: random.Random, n: int, lo: int, hi: int) -> tuple[int, int]:
    length = rng.randint(lo, min(hi, max(lo, n // 2)))
    a = rng.randrange(8, max(9, n - length))
    return a, a + length


def _flip(k: int) -> Callable[[bytes, random.Random], bytes]:
    def f(data: bytes, rng: random.Random) -> bytes:
        b = bytearray(data)
        for _ in range(k):
            i = rng.randrange(8, len(b))
            b[i] ^= 1 << rng.randrange(8)
        return bytes(b)

    return f


def _overwrite(data: bytes, rng: random.Random) -> bytes:
    a, z = _span(rng, len(data), 4, 4096)
    return data[:a] + rng.randbytes(z - a) + data[z:]


def _zero(data: bytes, rng: random.Random) -> bytes:
    a, z = _span(rng, len(data), 4, 4096)
    return data[:a] + bytes(z - a) + data[z:]


def _delete(data: bytes, rng: random.Random) -> bytes:
    a, z = _span(rng, len(data), 1, 4096)
    return data[:a] + data[z:]


def _duplicate(data: bytes, rng: random.Random) -> bytes:
    a, z = _span(rng, len(data), 1, 8192)
    return data[:z] + data[a:z] + data[z:]


def _truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(0, len(data))]


def _header(data: bytes, rng: random.Random) -> bytes:
    a = rng.randrange(0, 40)
    return data[:a] + rng.randbytes(rng.randint(1, 16)) + data[a + 16 :]


def _footer(data: bytes, rng: random.Random) -> bytes:
    a = len(data) - rng.randint(1, 37)
    return data[:a] + rng.randbytes(len(data) - a)


def _summary(data: bytes, rng: random.Random) -> bytes:
    start = _summary_start(data)
    if start is None:
        return _footer(data, rng)
    end = len(data) - 37
    fill = bytes(end - start) if rng.random() < 0.5 else rng.randbytes(end - start)
    return data[:start] + fill + data[end:]


def _data_end_damage(data: bytes, rng: random.Random) -> bytes:
    at = _data_end(data)
    if at is None:
        return _footer(data, rng)
    return data[:at] + rng.randbytes(13) + data[at + 13 :]


def _empty(data: bytes, rng: random.Random) -> bytes:
    return b""


def _random_file(data: bytes, rng: random.Random) -> bytes:
    body = rng.randbytes(rng.randint(1, 20000))
    return (data[:8] + body) if rng.random() < 0.5 else body


BYTE_MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip 1 bit": _flip(1),
    "flip 10 bits": _flip(10),
    "flip 100 bits": _flip(100),
    "overwrite span": _overwrite,
    "zero span": _zero,
    "delete span": _delete,
    "duplicate span": _duplicate,
    "truncate": _truncate,
    "header damage": _header,
    "footer damage": _footer,
    "summary damage": _summary,
    "data-end damage": _data_end_damage,
    "empty file": _empty,
    "random file": _random_file,
}

_BAD_METADATA: tuple[str, ...] = (
    "rosbag2_bagfile_information: hello\n",
    "rosbag2_bagfile_information: [1, 2]\n",
    "rosbag2_bagfile_information:\n",
    "- just\n- a list\n",
    "42\n",
    "rosbag2_bagfile_information:\n  storage_identifier: mcap\n  relative_file_paths: 42\n",
    "rosbag2_bagfile_information:\n  storage_identifier: mcap\n  relative_file_paths: [null]\n",
    "rosbag2_bagfile_information:\n  storage_identifier: mcap\n  relative_file_paths: [{a: 1}]\n",
    "rosbag2_bagfile_information:\n  relative_file_paths: [nope.mcap]\n",
    "rosbag2_bagfile_information:\n  storage_identifier: [mcap]\n",
    "rosbag2_bagfile_information:\n  storage_identifier: 7\n",
    "rosbag2_bagfile_information:\n  compression_mode: {x: 1}\n",
    "rosbag2_bagfile_information:\n  version: x\n  relative_file_paths: ../../etc\n",
    "rosbag2_bagfile_information: {storage_identifier: mcap, relative_file_paths: [base.mcap]",
    "\t- : : {\n",
    "",
)


# --- semantic mutations ---------------------------------------------------------------------

MsgFn = Callable[[str, Any, int, int], list[tuple[Any, int]] | None]
"""(topic, message, log time, index on its topic) → [(message, log time)] or None to drop."""


def rewrite(data: bytes, fn: MsgFn, *, drop_truth: bool = False) -> bytes:
    """A valid MCAP with every message passed through ``fn`` (decoded, then re-encoded)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from wsr_gtsam.io import ros_types as rt

    out = io.BytesIO()
    w = Writer(out, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
    w.start(profile="ros2", library="wsr-fuzz")
    reader = make_reader(io.BytesIO(data))
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    counts: collections.Counter[str] = collections.Counter()
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        if schema is None:
            continue
        if schema.id not in schemas:
            schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
        if channel.id not in channels:
            channels[channel.id] = w.register_channel(
                channel.topic, channel.message_encoding, schemas[schema.id]
            )
        i = counts[channel.topic]
        counts[channel.topic] += 1
        only = getattr(fn, "only", None)
        raw: list[tuple[bytes, int]] | None
        if getattr(fn, "raw", False):  # works on the CDR bytes: nothing to decode
            raw = fn(channel.topic, (schema.name, bytes(message.data)), message.log_time, i)
        elif only is not None and only not in channel.topic:
            raw = [(message.data, message.log_time)]  # untouched: no decoding
        else:
            msg = rt.deserialize(message.data, schema.name)
            got = fn(channel.topic, msg, message.log_time, i)
            raw = [(rt.serialize(m, schema.name), t) for m, t in got or ()]
        for d, t in raw or ():
            w.add_message(channels[channel.id], log_time=max(0, t), data=d, publish_time=max(0, t))
    if not drop_truth:
        for md in reader.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
    w.finish()
    return out.getvalue()


def _raw(fn: Callable[..., Any]) -> Any:
    fn.raw = True  # type: ignore[attr-defined]
    return fn


def _stamp_sec(item: tuple[str, bytes]) -> int | None:
    """The header seconds of a raw CDR message (None: the type has no header)."""
    from wsr_gtsam.io.ros_types import HEADER_TYPES

    name, data = item
    return int.from_bytes(data[4:8], "little", signed=True) if name in HEADER_TYPES else None


def _with_sec(data: bytes, sec: int) -> bytes:
    return data[:4] + int(sec).to_bytes(4, "little", signed=True) + data[8:]


def _shift_stamps(offset_s: int, *, wrap: bool) -> MsgFn:
    def f(topic: str, item: tuple[str, bytes], t: int, i: int) -> list[tuple[bytes, int]]:
        sec, data = _stamp_sec(item), item[1]
        if sec is None:
            return [(data, t + offset_s * 10**9)]
        new = _sec(sec + offset_s, wrap)
        nsec = int.from_bytes(data[8:12], "little")
        return [(_with_sec(data, new), (new % 2**32) * 10**9 + nsec)]

    return _raw(f)  # type: ignore[no-any-return]


def _sec(s: int, wrap: bool) -> int:
    return ((s + 2**31) % 2**32) - 2**31 if wrap else min(s, 2**31 - 1)


def _on(
    topic_part: str, every: int, change: Callable[[Any, random.Random], None], seed: int
) -> MsgFn:
    rng = random.Random(seed)

    def f(topic: str, msg: Any, t: int, i: int) -> list[tuple[Any, int]]:
        if topic_part in topic and (every <= 1 or i % every == every - 1):
            change(msg, rng)
        return [(msg, t)]

    f.only = topic_part  # type: ignore[attr-defined]
    return f


def _scale_quat(k: float) -> Callable[[Any, random.Random], None]:
    def c(msg: Any, rng: random.Random) -> None:
        q = msg.pose.pose.orientation if hasattr(msg, "pose") else msg.orientation
        q.x, q.y, q.z, q.w = q.x * k, q.y * k, q.z * k, q.w * k
        if hasattr(msg, "orientation_covariance"):
            cov = np.array(msg.orientation_covariance, dtype=np.float64)
            cov[0] = 0.01  # claims a real orientation
            msg.orientation_covariance = cov

    return c


def _tf_quat(k: float) -> Callable[[Any, random.Random], None]:
    def c(msg: Any, rng: random.Random) -> None:
        for tf in msg.transforms:
            r = tf.transform.rotation
            r.x, r.y, r.z, r.w = r.x * k, r.y * k, r.z * k, r.w * k

    return c


def _negate_increment(msg: Any, rng: random.Random) -> None:
    msg.angle_increment = -msg.angle_increment


def _increment(value: float) -> Callable[[Any, random.Random], None]:
    def c(msg: Any, rng: random.Random) -> None:
        msg.angle_increment = value

    return c


def _angle_max(msg: Any, rng: random.Random) -> None:
    msg.angle_max = msg.angle_max + rng.choice((-1.0, 1.0)) * rng.uniform(0.05, 2.0)


def _nan_ranges(fraction: float) -> Callable[[Any, random.Random], None]:
    def c(msg: Any, rng: random.Random) -> None:
        r = np.array(msg.ranges, dtype=np.float32)
        mask = np.array([rng.random() < fraction for _ in range(len(r))], dtype=bool)
        r[mask] = np.nan
        msg.ranges = r

    return c


def _absurd_speed(msg: Any, rng: random.Random) -> None:
    # one step of ~1e9 m/s: the position leaps 3e7 m (30 Hz odometry)
    msg.pose.pose.position.x += 3e7


def _absurd_twist(msg: Any, rng: random.Random) -> None:
    msg.twist.twist.linear.x = 1e9
    msg.twist.twist.angular.z = -1e9


def _spin(msg: Any, rng: random.Random) -> None:
    q = msg.pose.pose.orientation
    q.z, q.w = -q.z, q.w  # heading negated: an impossible yaw step at 30 Hz


def _nan_pose(msg: Any, rng: random.Random) -> None:
    msg.pose.pose.position.y = float("nan")


def _backwards(every: int) -> MsgFn:
    def f(topic: str, item: tuple[str, bytes], t: int, i: int) -> list[tuple[bytes, int]]:
        sec = _stamp_sec(item)
        if sec is not None and i % every == every - 1:
            return [(_with_sec(item[1], max(0, sec - 5)), t)]
        return [(item[1], t)]

    return _raw(f)  # type: ignore[no-any-return]


def _gap(seconds: int) -> MsgFn:
    first: list[int] = []

    def f(topic: str, item: tuple[str, bytes], t: int, i: int) -> list[tuple[bytes, int]]:
        if not first:
            first.append(t)
        if t < first[0] + 10 * 10**9:
            return [(item[1], t)]
        sec = _stamp_sec(item)
        data = item[1] if sec is None else _with_sec(item[1], min(sec + seconds, 2**31 - 1))
        return [(data, t + seconds * 10**9)]

    return _raw(f)  # type: ignore[no-any-return]


def _drop(topic_part: str) -> MsgFn:
    def f(topic: str, item: tuple[str, bytes], t: int, i: int) -> list[tuple[bytes, int]] | None:
        return None if topic_part in topic else [(item[1], t)]

    return _raw(f)  # type: ignore[no-any-return]


@_raw
def _duplicate_messages(
    topic: str, item: tuple[str, bytes], t: int, i: int
) -> list[tuple[bytes, int]]:
    return [(item[1], t), (item[1], t)] if i % 7 == 0 else [(item[1], t)]


def semantic_mutations(seed: int) -> dict[str, MsgFn]:
    """The semantic mutation kinds; the seed varies offsets and which messages change."""
    rng = random.Random(seed)
    k = rng.randint(2, 9)
    return {
        "stamps wrap int32": _shift_stamps(2**31 - rng.randint(3, 18), wrap=True),
        "stamps near int32 end": _shift_stamps(2**31 - 60 - rng.randint(0, 1000), wrap=False),
        "time gap": _gap(rng.choice((3600, 10**6, 10**9))),
        "angle_increment negated": _on("/scan", 1, _negate_increment, seed),
        "angle_increment negated on some": _on("/scan", k, _negate_increment, seed),
        "angle_increment zero": _on("/scan", k, _increment(0.0), seed),
        "angle_increment non-finite": _on("/scan", k, _increment(float("nan")), seed),
        "angle_max inconsistent": _on("/scan", 1, _angle_max, seed),
        "odometry quaternion norm 3.7": _on("/odom", 1, _scale_quat(3.7), seed),
        "odometry quaternion zero on some": _on("/odom", k, _scale_quat(0.0), seed),
        "odometry quaternion zero": _on("/odom", 1, _scale_quat(0.0), seed),
        "imu quaternion norm 2": _on("/imu", 1, _scale_quat(2.0), seed),
        "tf quaternion norm 1.5": _on("/tf_static", 1, _tf_quat(1.5), seed),
        "tf quaternion zero": _on("/tf_static", 1, _tf_quat(0.0), seed),
        "NaN ranges (some)": _on("/scan", 1, _nan_ranges(0.3), seed),
        "NaN ranges (all)": _on("/scan", 1, _nan_ranges(1.0), seed),
        "absurd speed": _on("/odom", 50, _absurd_speed, seed),
        "absurd twist": _on("/odom", k, _absurd_twist, seed),
        "impossible yaw rate": _on("/odom", 40, _spin, seed),
        "NaN pose": _on("/odom", 60, _nan_pose, seed),
        "stamps backwards": _backwards(rng.choice((2, 3, 10))),
        "duplicated messages": _duplicate_messages,
        "missing /odom": _drop("/odom"),
        "missing /scan": _drop("/scan"),
        "missing /tf_static": _drop("/tf_static"),
        "missing /cmd_vel": _drop("/cmd_vel"),
        "missing /imu": _drop("/imu"),
    }


# --- cases ------------------------------------------------------------------------------------


def make_cases(base: Base, directory: Path, n: int, seed: int = 0) -> list[Case]:
    """``n`` seeded cases written under ``directory``: byte-level and semantic alternate."""
    directory.mkdir(parents=True, exist_ok=True)
    byte_kinds = [*BYTE_MUTATIONS, "rosbag2 metadata"]
    cases: list[Case] = []
    for i in range(n):
        rng = random.Random(seed * 1_000_003 + i)
        preset = "paper" if i % 4 == 3 else "default"
        if i % 2 == 0:
            kind = byte_kinds[(i // 2) % len(byte_kinds)]
            if kind == "rosbag2 metadata":
                path = directory / f"case{i:05d}"
                path.mkdir(exist_ok=True)
                (path / "base.mcap").write_bytes(base.data)
                text = _BAD_METADATA[rng.randrange(len(_BAD_METADATA))]
                (path / "metadata.yaml").write_text(text)
            else:
                path = directory / f"case{i:05d}.mcap"
                path.write_bytes(BYTE_MUTATIONS[kind](base.data, rng))
            cases.append(Case(i, "byte", kind, path, preset))
        else:
            muts = semantic_mutations(seed * 7919 + i)
            names = list(muts)
            kind = names[(i // 2) % len(names)]
            path = directory / f"case{i:05d}.mcap"
            path.write_bytes(rewrite(base.data, muts[kind]))
            cases.append(Case(i, "semantic", kind, path, preset))
    return cases


# --- running and classifying ----------------------------------------------------------------------


def _window_error(
    window_json: Path, truth: tuple[tuple[float, float], ...], *, placed: bool = True
) -> float | None:
    """Largest side error (m) of the optimised window, and its corner RMS when ``placed``.

    The paper's method measures the sides but places the window rotated by heading
    drift (README, Accuracy), so its corners are not judged. None: no window.
    """
    doc = json.loads(window_json.read_text())
    shape = doc.get("shape")
    if not isinstance(shape, dict) or "corners" not in shape:
        return None  # the result says why there is no window
    return _corner_side_error(shape["corners"], shape.get("sides_m", []), truth, placed)


def _window_error_of(
    shape: Any, truth: tuple[tuple[float, float], ...], placed: bool = True
) -> float:
    """:func:`_window_error` of a ``WindowShape`` (in-process runs)."""
    return _corner_side_error(shape.corners, shape.sides_m, truth, placed)


def _corner_side_error(
    corners: Any, sides: Any, truth: tuple[tuple[float, float], ...], placed: bool
) -> float:
    shape = {"sides_m": list(sides)}
    got = np.array(corners, dtype=float)
    want = np.array(truth, dtype=float)
    if got.shape != want.shape or not np.all(np.isfinite(got)):
        return math.inf
    # corners: the best cyclic match of the two counter-clockwise outlines
    rms = min(
        float(np.sqrt(np.mean(np.sum((np.roll(got, s, axis=0) - want) ** 2, axis=1))))
        for s in range(len(want))
    )
    sides_got = sorted(float(v) for v in shape.get("sides_m", []))
    w, h = np.ptp(want[:, 0]), np.ptp(want[:, 1])
    sides_want = sorted((float(w), float(h)))
    side = max((abs(a - b) for a, b in zip(sides_got, sides_want, strict=False)), default=0.0)
    return max(rms, side) if placed else side


_KIND = re.compile(r"[-+]?\d[\d.e+-]*")


def classify(
    case: Case,
    rc: int | None,
    stderr: str,
    out_dir: Path,
    truth: tuple[tuple[float, float], ...],
    seconds: float,
) -> Outcome:
    """The outcome of one run (see the module docstring)."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    first = errors[0] if errors else (lines[-1] if lines else "")
    if rc is None:
        return Outcome(case, "hang", rc, seconds, first)
    if "Traceback (most recent call last)" in stderr:
        return Outcome(case, "traceback", rc, seconds, first, lines[-1] if lines else "")
    if rc < 0:
        return Outcome(case, "signal", rc, seconds, first)
    exists = out_dir.exists()
    if rc != 0:
        if exists:
            return Outcome(case, "partial output", rc, seconds, first)
        kinds = [_KIND.sub("#", ln) for ln in lines if not ln.startswith("error:")]
        if len(errors) != 1 or len(kinds) != len(set(kinds)) or len(lines) > 12:
            return Outcome(case, "several lines", rc, seconds, first, f"{len(lines)} lines")
        if str(case.path) not in errors[0] and case.path.name not in errors[0]:
            return Outcome(case, "error without the file", rc, seconds, first)
        return Outcome(case, "clean error", rc, seconds, first)
    window = out_dir / "window.json"
    if not window.is_file():
        return Outcome(case, "partial output", rc, seconds, first, "rc 0 without window.json")
    err = _window_error(window, truth, placed=case.preset != "paper")
    if err is not None and err > TOLERANCE_M:
        return Outcome(case, "wrong window", rc, seconds, first, f"{err * 1000:.1f} mm")
    detail = "no window" if err is None else f"{err * 1000:.1f} mm"
    return Outcome(case, "ok", rc, seconds, first, detail)


_PRELOAD = [
    "wsr_gtsam.cli",
    "wsr_gtsam.pipeline",
    "wsr_gtsam.io.log",
    "wsr_gtsam.io.results",
    "wsr_gtsam.core.estimator",
    "wsr_gtsam.core.window",
    "wsr_gtsam.core.shape",
    "wsr_gtsam.core.frames",
    "jsonschema",
]


def _cli_child(argv: list[str], err_path: str, cwd: str) -> None:
    """A forked child: ``wsr ARGV`` with stderr to ``err_path``, exiting as ``wsr`` would."""
    import traceback

    os.chdir(cwd)
    os.environ.update(COLUMNS="1000", NO_COLOR="1")
    fd = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 2)
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
    code = 0
    try:
        from wsr_gtsam.cli import app

        app(args=argv, prog_name="wsr")
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # what the interpreter does with an uncaught exception
        traceback.print_exc()
        code = 1
    sys.stderr.flush()
    os._exit(code)


class Runner:
    """Runs ``wsr optimize`` on cases, each in its own process, killed after a timeout.

    ``fork`` (the default) forks every case from a server process that has imported
    the package once (multiprocessing's forkserver): the same CLI entry point as the
    ``wsr`` command, without paying the imports for each case. ``exec`` starts a fresh
    interpreter per case (``python -m wsr_gtsam.cli``), with ``code`` as its
    ``PYTHONPATH`` (to run another checkout).
    """

    def __init__(self, mode: str = "fork", code: Path = ROOT, timeout_s: float = TIMEOUT_S):
        if mode not in ("fork", "exec"):
            raise ValueError(f"mode: fork or exec, not {mode!r}")
        self.mode, self.code, self.timeout_s = mode, code, timeout_s
        self._ctx: Any = None
        if mode == "fork":
            import multiprocessing as mp

            self._ctx = mp.get_context("forkserver")
            self._ctx.set_forkserver_preload(_PRELOAD)

    def _argv(self, case: Case, out_dir: Path) -> list[str]:
        return [
            "optimize", str(case.path), "--out", str(out_dir), "--no-report",
            "--preset", case.preset,
        ]  # fmt: skip

    def run(self, case: Case, work: Path, truth: tuple[tuple[float, float], ...]) -> Outcome:
        """One case, classified."""
        out_dir = work / f"out{case.index:05d}"
        err_path = work / f"err{case.index:05d}.txt"
        shutil.rmtree(out_dir, ignore_errors=True)
        t0 = time.perf_counter()
        if self.mode == "fork":
            rc = self._fork(self._argv(case, out_dir), err_path, work)
        else:
            rc = self._exec(self._argv(case, out_dir), err_path, work)
        seconds = time.perf_counter() - t0
        err = err_path.read_text("utf-8", "replace") if err_path.exists() else ""
        outcome = classify(case, rc, err, out_dir, truth, seconds)
        shutil.rmtree(out_dir, ignore_errors=True)
        err_path.unlink(missing_ok=True)
        return outcome

    def _fork(self, argv: list[str], err_path: Path, work: Path) -> int | None:
        p = self._ctx.Process(target=_cli_child, args=(argv, str(err_path), str(work)))
        p.start()
        p.join(self.timeout_s)
        if p.is_alive():
            p.kill()
            p.join()
            return None
        return int(p.exitcode)

    def _exec(self, argv: list[str], err_path: Path, work: Path) -> int | None:
        env = dict(os.environ, PYTHONPATH=str(self.code), COLUMNS="1000", NO_COLOR="1")
        cmd = [sys.executable, "-m", "wsr_gtsam.cli", *argv]
        with err_path.open("wb") as err:
            proc = subprocess.Popen(
                cmd, stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=work,
                start_new_session=True,
            )  # fmt: skip
            try:
                return proc.wait(timeout=self.timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, 9)
                proc.wait()
                return None


def run_cases(
    cases: list[Case],
    work: Path,
    truth: tuple[tuple[float, float], ...],
    *,
    jobs: int = 2,
    runner: Runner | None = None,
) -> Iterator[Outcome]:
    """Run the cases ``jobs`` at a time; yields outcomes in case order."""
    r = runner if runner is not None else Runner()
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        yield from pool.map(lambda c: r.run(c, work, truth), cases)


# --- the campaign --------------------------------------------------------------------------


def table(outcomes: list[Outcome]) -> str:
    """The outcome table (markdown) with the error-line count."""
    counts = collections.Counter(o.outcome for o in outcomes)
    rows = ["| outcome | count |", "| --- | --- |"]
    rows += [f"| {name} | {counts.get(name, 0)} |" for name in OUTCOMES]
    errs = [o for o in outcomes if o.rc not in (0, None) and o.outcome != "traceback"]
    named = sum(1 for o in errs if str(o.case.path.name) in o.error_line)
    rows.append(f"| error lines naming the file | {named} of {len(errs)} |")
    return "\n".join(rows)


def by_kind(outcomes: list[Outcome]) -> str:
    """Per mutation kind: how many cases, and their outcomes."""
    groups: dict[tuple[str, str], collections.Counter[str]] = {}
    for o in outcomes:
        groups.setdefault((o.case.family, o.case.kind), collections.Counter())[o.outcome] += 1
    rows = ["| family | mutation | cases | outcomes |", "| --- | --- | --- | --- |"]
    for (fam, kind), c in sorted(groups.items()):
        text = ", ".join(f"{k} {v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1]))
        rows.append(f"| {fam} | {kind} | {sum(c.values())} | {text} |")
    return "\n".join(rows)


def _revision(code: Path) -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(code), "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    """Run the campaign and write the results file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=TIMEOUT_S)
    ap.add_argument("--code", type=Path, default=ROOT, help="checkout whose wsr_gtsam runs")
    ap.add_argument("--mode", choices=("fork", "exec"), default="fork", help="see Runner")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="wsr-fuzz-") as tmp:
        work = Path(tmp)
        base = make_base(work / "base")
        cases = make_cases(base, work / "cases", args.cases, seed=args.seed)
        outcomes: list[Outcome] = []
        runner = Runner(args.mode, code=args.code, timeout_s=args.timeout)
        for o in run_cases(cases, work, base.corners, jobs=args.jobs, runner=runner):
            outcomes.append(o)
            if o.outcome in BAD or o.outcome in ("several lines", "error without the file"):
                print(f"{o.case.index} {o.case.kind}: {o.outcome} {o.detail} {o.error_line}")
    wall = time.perf_counter() - t0
    worst = [o for o in outcomes if o.outcome not in ("ok", "clean error")][:40]
    text = "\n".join(
        [
            "# Fuzz campaign: damaged and hostile logs through `wsr optimize`",
            "",
            f"`python -m benchmarks.fuzz --cases {args.cases} --jobs {args.jobs}"
            f" --seed {args.seed}` on revision {_revision(args.code)}: {len(outcomes)} cases"
            f" ({sum(o.case.family == 'byte' for o in outcomes)} byte-level,"
            f" {sum(o.case.family == 'semantic' for o in outcomes)} semantic) of a one-lap"
            " 0.5 × 0.5 m simulated log, each run as `wsr optimize CASE --out DIR --no-report`"
            f" in its own process ({args.mode}: see `Runner`) killed after {args.timeout:.0f} s;"
            f" {wall / 60:.1f} min wall.",
            "",
            table(outcomes),
            "",
            "`clean error`: exit code 1 and one `error:` line that names the file, with no"
            " warning kind repeated. `wrong window`: exit code 0 and the optimised window more"
            f" than {TOLERANCE_M * 1000:.0f} mm (corner RMS or a side) from the simulator's"
            " truth. An `ok` run may report no window when the data cannot give one.",
            "",
            "## By mutation",
            "",
            by_kind(outcomes),
            "",
            "## Cases that were neither ok nor a clean error",
            "",
            *(
                [
                    f"- {o.case.index} {o.case.kind}: {o.outcome} {o.detail} — `{o.error_line}`"
                    for o in worst
                ]
                or ["none"]
            ),
            "",
        ]
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(table(outcomes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
