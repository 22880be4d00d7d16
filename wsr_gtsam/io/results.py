"""The result folder of ``wsr optimize``: writers and readers (I/O only, no math).

Files (docs/design.md, "Outputs"):

* ``window.json`` — shape of the optimised stage, the other stages, loops and,
  in simulation, ``truth_error``; validated against ``window.schema.json``
  (JSON Schema 2020-12, shipped beside this module).
* ``measured.tum``, ``ekf.tum``, ``optimized.tum`` (and ``truth.tum`` when the
  log has ground truth) — keyframe poses in TUM format, one line
  ``timestamp x y z qx qy qz qw`` separated by single spaces, timestamp in
  seconds with all nine nanosecond digits, ``z = 0`` and a yaw-only quaternion.
  A leading ``#`` comment names the columns; ``evo_ape tum truth.tum
  optimized.tum`` reads them.
* ``frame_dots.csv`` — ``stage,stamp_ns,keyframe,side,x,y``: every frame dot of
  every stage in odom (m), the stamp of its ray, the keyframe it is anchored
  to, and the side of the robot it was seen on (+1 left, −1 right).
* ``config.toml`` — the configuration in force (``wsr_gtsam.config.dump_config``).

``write_result_folder`` writes everything into a hidden temporary folder
inside the target and renames the files into place only when all of them were
written, so a failure leaves the folder as it was.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import shutil
import tempfile
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config import Config, dump_config, load_config
from wsr_gtsam.core.estimate import Calibration, Estimate, Loop
from wsr_gtsam.core.metrics import STAGES, StageError, WindowShapeLike
from wsr_gtsam.errors import ConfigError, ResultError
from wsr_gtsam.io.text import Column, ZeroPadded, format_rows, format_rows_bytes
from wsr_gtsam.records import WindowTruth
from wsr_gtsam.types import FloatArray, IntArray

log = logging.getLogger(__name__)


SCHEMA_PATH = Path(__file__).with_name("window.schema.json")
SCHEMA_VERSION = 1
TUM_HEADER = "# timestamp x y z qx qy qz qw"
DOTS_HEADER = ("stage", "stamp_ns", "keyframe", "side", "x", "y")

# --------------------------------------------------------------------------- records


class DotsLike(Protocol):
    """Frame dots of one stage: what ``frame_dots.csv`` holds (odom, m)."""

    @property
    def stamps_ns(self) -> IntArray: ...  # (N,) stamp of each dot's ray

    @property
    def keyframe(self) -> IntArray: ...  # (N,) keyframe index the dot is anchored to

    @property
    def side(self) -> npt.NDArray[np.int8]: ...  # (N,) +1 left, −1 right of the robot

    @property
    def xy(self) -> FloatArray: ...  # (N, 2)


@dataclass(frozen=True)
class PlacedDots:
    """Frame dots of one stage placed in odom (satisfies ``DotsLike``).

    Not ``core.dots.FrameDots``, which holds dots anchored to keyframes; this
    is those dots placed by one stage's poses, as written to the CSV.
    """

    stamps_ns: IntArray
    keyframe: IntArray
    side: npt.NDArray[np.int8]
    xy: FloatArray

    @classmethod
    def from_arrays(
        cls,
        xy: npt.ArrayLike,
        stamps_ns: npt.ArrayLike | None = None,
        keyframe: npt.ArrayLike | None = None,
        side: npt.ArrayLike | None = None,
    ) -> PlacedDots:
        """Dots from arrays; missing stamps/keyframes are −1 and missing sides 0 (unknown)."""
        p = np.asarray(xy, dtype=float).reshape(-1, 2)
        n = len(p)

        def col(a: npt.ArrayLike | None, fill: int, dtype: type) -> np.ndarray:
            return np.full(n, fill, dtype=dtype) if a is None else np.asarray(a, dtype=dtype)

        return cls(
            col(stamps_ns, -1, np.int64), col(keyframe, -1, np.int64), col(side, 0, np.int8), p
        )

    @classmethod
    def from_anchored(cls, anchored: Any, xy: npt.ArrayLike) -> PlacedDots:
        """From ``core.dots.FrameDots`` (keyframe, side, stamps_ns) and their placed ``xy``."""
        return cls.from_arrays(xy, anchored.stamps_ns, anchored.keyframe, anchored.side)

    def __len__(self) -> int:
        return len(self.xy)


@dataclass(frozen=True)
class StoredShape:
    """A window shape read back from ``window.json`` (satisfies ``WindowShapeLike``)."""

    kind: str
    corners: FloatArray
    sides_m: FloatArray
    center: FloatArray
    heading_rad: float
    rms_m: float
    edge_rms_m: FloatArray
    sides_std_m: FloatArray
    corners_std_m: FloatArray
    n_dots: int
    uncertainty_method: str
    heading_std_rad: float = float("nan")


@dataclass(frozen=True)
class ResultPaths:
    """Where ``write_result_folder`` put each file."""

    out_dir: Path
    window_json: Path
    measured_tum: Path
    ekf_tum: Path
    optimized_tum: Path
    frame_dots_csv: Path
    config_toml: Path
    truth_tum: Path | None = None
    extra: dict[str, Path] = field(default_factory=dict)

    def all(self) -> list[Path]:
        """Every file written, in a stable order."""
        fixed = [
            self.window_json,
            self.measured_tum,
            self.ekf_tum,
            self.optimized_tum,
            self.frame_dots_csv,
            self.config_toml,
        ]
        if self.truth_tum is not None:
            fixed.append(self.truth_tum)
        return fixed + list(self.extra.values())


@dataclass
class ResultFolder:
    """A result folder read back (for ``wsr view RESULT_DIR`` and the tests)."""

    path: Path
    window: dict[str, Any]
    trajectories: dict[str, tuple[IntArray, FloatArray]]  # stage → (stamps_ns, (N,3) poses)
    dots: dict[str, PlacedDots]
    shapes: dict[str, StoredShape | None]
    config: Config | None
    truth_corners: FloatArray | None
    calibration: Calibration | None = None


# --------------------------------------------------------------------------- TUM


def _stamp_str(ns: int) -> str:
    """Integer ns → seconds with exactly nine decimals (no float rounding)."""
    sign = "-" if ns < 0 else ""
    s, rem = divmod(abs(int(ns)), 1_000_000_000)
    return f"{sign}{s}.{rem:09d}"


def _parse_stamp(text: str, where: str) -> int:
    """Seconds string (any number of decimals, or exponent form) → integer ns."""
    t = text.strip()
    neg = t.startswith("-")
    body = t[1:] if neg or t.startswith("+") else t
    if body.replace(".", "", 1).isdigit():
        whole, _, frac = body.partition(".")
        frac = (frac + "000000000")[:9]
        ns = int(whole or "0") * 1_000_000_000 + int(frac)
        return -ns if neg else ns
    try:
        value = float(t)  # e.g. 1.4e9 as numpy.savetxt writes it
    except ValueError:
        raise ResultError(f"{where}: timestamp {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ResultError(f"{where}: timestamp {text!r} is not finite")
    return round(value * 1e9)


def _check_poses(
    stamps_ns: npt.ArrayLike, poses: npt.ArrayLike, what: str
) -> tuple[IntArray, FloatArray]:
    s = np.asarray(stamps_ns)
    p = np.asarray(poses, dtype=float)
    if s.ndim != 1 or not np.issubdtype(s.dtype, np.integer):
        raise ResultError(
            f"{what}: stamps must be a 1-D integer (ns) array, got {s.dtype} {s.shape}"
        )
    if p.shape != (len(s), 3):
        raise ResultError(f"{what}: poses must be ({len(s)}, 3) for {len(s)} stamps, got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(p), axis=1))[0])
        raise ResultError(f"{what}: pose {bad} (stamp {int(s[bad])} ns) is not finite")
    return s.astype(np.int64), p


def format_tum(stamps_ns: npt.ArrayLike, poses: npt.ArrayLike) -> str:
    """TUM text of planar poses (x, y, θ) at integer-ns stamps."""
    s, p = _check_poses(stamps_ns, poses, "TUM trajectory")
    half = 0.5 * p[:, 2]
    qz, qw = np.sin(half), np.cos(half)
    # repr() of the floats: the shortest text that reads back to the same float
    if np.any(s < 0):  # a negative stamp (seconds after a sign): row by row
        lines = [TUM_HEADER]
        for k in range(len(s)):
            lines.append(
                f"{_stamp_str(int(s[k]))} {float(p[k, 0])!r} {float(p[k, 1])!r} 0.0 0.0 0.0 "
                f"{float(qz[k])!r} {float(qw[k])!r}"
            )
        return "\n".join(lines) + "\n"
    sec, rem = np.divmod(s, 1_000_000_000)
    cols: list[Column] = [sec, ".", ZeroPadded(rem, 9), " ", p[:, 0], " ", p[:, 1]]
    cols += [" 0.0 0.0 0.0 ", qz, " ", qw]
    return TUM_HEADER + "\n" + format_rows(cols)


def write_tum(path: str | Path, stamps_ns: npt.ArrayLike, poses: npt.ArrayLike) -> Path:
    """Write planar keyframe poses as a TUM trajectory (see the module docstring)."""
    p = Path(path)
    try:
        text = format_tum(stamps_ns, poses)
    except ResultError as exc:
        raise ResultError(f"{p}: {exc}") from None
    p.write_text(text, encoding="utf-8")
    return p


def read_tum(path: str | Path) -> tuple[IntArray, FloatArray]:
    """Read a TUM trajectory → (stamps_ns, (N, 3) poses x, y, yaw); z and roll/pitch dropped."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ResultError(f"{p}: no such TUM file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ResultError(f"{p}: cannot read ({exc})") from None
    stamps: list[int] = []
    rows: list[tuple[float, float, float]] = []
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{p}:{n}"
        if len(parts) != 8:
            raise ResultError(
                f"{where}: expected 8 columns (timestamp x y z qx qy qz qw), got {len(parts)}"
            )
        stamps.append(_parse_stamp(parts[0], where))
        try:
            x, y, _z, qx, qy, qz, qw = (float(v) for v in parts[1:])
        except ValueError:
            raise ResultError(f"{where}: non-numeric pose value") from None
        norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if not all(math.isfinite(v) for v in (x, y, norm)) or norm == 0.0:
            raise ResultError(f"{where}: pose is not finite or quaternion is zero")
        qx, qy, qz, qw = qx / norm, qy / norm, qz / norm, qw / norm
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        rows.append((x, y, yaw))
    return np.array(stamps, dtype=np.int64), np.array(rows, dtype=float).reshape(-1, 3)


# --------------------------------------------------------------------------- frame dots


def write_frame_dots(path: str | Path, dots_by_stage: Mapping[str, DotsLike]) -> Path:
    """Write ``frame_dots.csv`` (header ``stage,stamp_ns,keyframe,side,x,y``; odom, m)."""
    p = Path(path)
    try:
        data = frame_dots_bytes(dots_by_stage)
    except ResultError as exc:
        raise ResultError(f"{p}: {exc}") from None
    p.write_bytes(data)
    return p


def frame_dots_bytes(dots_by_stage: Mapping[str, DotsLike]) -> bytes:
    """The bytes of ``frame_dots.csv`` (what ``write_frame_dots`` writes), UTF-8."""
    head = io.StringIO()
    csv.writer(head, lineterminator="\n").writerow(DOTS_HEADER)
    parts = [head.getvalue().encode("utf-8")]
    for stage, d in dots_by_stage.items():
        xy = np.asarray(d.xy, dtype=float).reshape(-1, 2)
        st = np.asarray(d.stamps_ns, dtype=np.int64)
        kf = np.asarray(d.keyframe, dtype=np.int64)
        sd = np.asarray(d.side, dtype=np.int64)
        if not (len(st) == len(kf) == len(sd) == len(xy)):
            raise ResultError(
                f"stage {stage!r}: dots have {len(xy)} points, {len(st)} stamps, "
                f"{len(kf)} keyframes and {len(sd)} sides"
            )
        if not np.all(np.isfinite(xy)):
            raise ResultError(f"stage {stage!r}: a frame dot is not finite")
        # The rows csv.writer would write (numbers never need quoting): str of the
        # integers, repr of the floats (shortest round-trip form)
        lead = io.StringIO()
        csv.writer(lead, lineterminator="").writerow((stage, ""))
        if len(xy):
            parts.append(
                format_rows_bytes(
                    [lead.getvalue(), st, ",", kf, ",", sd, ",", xy[:, 0], ",", xy[:, 1]]
                )
            )
    return b"".join(parts)


@dataclass(frozen=True)
class PreparedFiles:
    """The large result files' bytes, made ahead of ``write_result_folder`` (e.g. while
    the caller still fits windows): ``frame_dots.csv`` and the TUM files by stage
    (``measured``, ``ekf``, ``optimized`` and, with ground truth, ``truth``)."""

    frame_dots_csv: bytes
    tums: Mapping[str, bytes]


def prepare_files(
    estimate: Estimate,
    dots_by_stage: Mapping[str, DotsLike],
    truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
) -> PreparedFiles:
    """The bytes ``write_result_folder`` writes for these dots, poses and true poses
    (raises ``ResultError`` where it would; it then names the file)."""
    tums = {st: format_tum(estimate.stamps_ns, getattr(estimate, st)) for st in STAGES}
    if truth_poses is not None:
        tums["truth"] = format_tum(*truth_poses)
    return PreparedFiles(
        frame_dots_bytes(dots_by_stage), {k: v.encode("utf-8") for k, v in tums.items()}
    )


def read_frame_dots(path: str | Path) -> dict[str, PlacedDots]:
    """Read ``frame_dots.csv`` → stage → ``PlacedDots`` (stages in file order)."""
    p = Path(path)
    cols: dict[str, tuple[list[int], list[int], list[int], list[tuple[float, float]]]] = {}
    try:
        f = p.open(encoding="utf-8", newline="")
    except FileNotFoundError:
        raise ResultError(f"{p}: no such frame-dots file") from None
    with f:
        r = csv.reader(f)
        header = next(r, None)
        if header is None or tuple(h.strip() for h in header) != DOTS_HEADER:
            raise ResultError(f"{p}: header must be {','.join(DOTS_HEADER)}, got {header}")
        for n, row in enumerate(r, start=2):
            if not row:
                continue
            if len(row) != 6:
                raise ResultError(f"{p}:{n}: expected 6 columns, got {len(row)}")
            try:
                st, kf, sd = int(row[1]), int(row[2]), int(row[3])
                x, y = float(row[4]), float(row[5])
            except ValueError:
                raise ResultError(f"{p}:{n}: non-numeric value in {row}") from None
            c = cols.setdefault(row[0], ([], [], [], []))
            c[0].append(st)
            c[1].append(kf)
            c[2].append(sd)
            c[3].append((x, y))
    return {
        stage: PlacedDots(
            np.array(c[0], dtype=np.int64),
            np.array(c[1], dtype=np.int64),
            np.array(c[2], dtype=np.int8),
            np.array(c[3], dtype=float).reshape(-1, 2),
        )
        for stage, c in cols.items()
    }


# --------------------------------------------------------------------------- window.json


def _num(v: Any) -> float | None:
    """A float for JSON; non-finite becomes null (JSON has no NaN)."""
    f = float(v)
    return f if math.isfinite(f) else None


def _strict(a: npt.ArrayLike, what: str) -> Any:
    arr = np.asarray(a, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ResultError(f"window.json: {what} is not finite")
    return arr.tolist()


def _nullable(a: npt.ArrayLike) -> Any:
    """Nested lists of floats with non-finite entries as null."""

    def conv(x: Any) -> Any:
        return [conv(y) for y in x] if isinstance(x, list) else _num(x)

    return conv(np.asarray(a, dtype=float).tolist())


def shape_to_dict(shape: WindowShapeLike, what: str = "shape") -> dict[str, Any]:
    """The ``window_shape`` object of the schema for one fitted window."""
    if shape.kind not in ("rectangle", "polygon"):
        raise ResultError(
            f"window.json: {what}.kind must be rectangle or polygon, got {shape.kind!r}"
        )
    return {
        "kind": shape.kind,
        "corners": _strict(shape.corners, f"{what}.corners"),
        "sides_m": _strict(shape.sides_m, f"{what}.sides_m"),
        "center": _strict(shape.center, f"{what}.center"),
        "heading_rad": _strict(shape.heading_rad, f"{what}.heading_rad"),
        "rms_m": _num(shape.rms_m),
        "edge_rms_m": _nullable(shape.edge_rms_m),
        "sides_std_m": _nullable(shape.sides_std_m),
        "corners_std_m": _nullable(shape.corners_std_m),
        "n_dots": int(shape.n_dots),
        "uncertainty_method": str(shape.uncertainty_method),
        "heading_std_rad": _num(shape.heading_std_rad),
    }


def _stage_shape(v: WindowShapeLike | str | None, stage: str) -> dict[str, Any]:
    if v is None:
        return {"kind": None, "error": f"no window fitted for stage {stage}"}
    if isinstance(v, str):
        return {"kind": None, "error": v or f"no window fitted for stage {stage}"}
    return shape_to_dict(v, f"stages.{stage}")


def _loop_dict(loop: Loop, stamps_ns: IntArray) -> dict[str, Any]:
    d: dict[str, Any] = {
        "s": int(loop.s),
        "e": int(loop.e),
        "V": float(loop.V),
        "offset": [float(x) for x in loop.offset],
        "verified": bool(loop.verified),
    }
    if 0 <= loop.s < len(stamps_ns) and 0 <= loop.e < len(stamps_ns):
        d["s_stamp_ns"] = int(stamps_ns[loop.s])
        d["e_stamp_ns"] = int(stamps_ns[loop.e])
    return d


def stage_error_to_dict(err: StageError) -> dict[str, Any]:
    """The ``stage_error`` object of the schema."""
    d: dict[str, Any] = {
        "sides_m": None if err.sides_m is None else [_num(x) for x in err.sides_m],
        "corner_rms_m": None if err.corner_rms_m is None else _num(err.corner_rms_m),
        "trajectory_rms_m": None if err.trajectory_rms_m is None else _num(err.trajectory_rms_m),
        "heading_rms_rad": None if err.heading_rms_rad is None else _num(err.heading_rms_rad),
    }
    if err.note:
        d["note"] = err.note
    return d


def calibration_to_dict(cal: Calibration) -> dict[str, Any]:
    """The ``calibration`` object of the schema: each estimate as ``{value, std}``."""

    def est(value: float | None, std: float | None) -> dict[str, float | None] | None:
        if value is None:
            return None
        return {"value": _num(value), "std": None if std is None else _num(std)}

    doc: dict[str, Any] = {
        "distance_scale": est(cal.distance_scale, cal.distance_scale_std),
        "turn_scale": est(cal.turn_scale, cal.turn_scale_std),
        "curvature_per_m": est(cal.curvature_per_m, cal.curvature_std_per_m),
        "gyro_scale": est(cal.gyro_scale, None),
        "gyro_bias_radps": [
            est(b, s) for b, s in zip(cal.gyro_bias_radps, cal.gyro_bias_std_radps, strict=True)
        ],
        "gyro_bias_segment_s": cal.gyro_bias_segment_s,
        "mount_lateral_m": est(cal.mount_lateral_m, cal.mount_lateral_std_m),
        "mount_rotation_rad": None
        if cal.mount_rotation_rad is None
        else [
            est(v, None if cal.mount_rotation_std_rad is None else cal.mount_rotation_std_rad[i])
            for i, v in enumerate(cal.mount_rotation_rad)
        ],
    }
    return doc


def calibration_from_dict(d: Mapping[str, Any]) -> Calibration:
    """Inverse of ``calibration_to_dict`` (a σ written as JSON null comes back NaN)."""

    def pair(e: Mapping[str, Any]) -> tuple[float, float]:
        return float(e["value"]), float("nan") if e["std"] is None else float(e["std"])

    ds, ts, cv = (pair(d[k]) for k in ("distance_scale", "turn_scale", "curvature_per_m"))
    bias = [pair(b) for b in d.get("gyro_bias_radps", [])]
    gyro = d.get("gyro_scale")
    mount = d.get("mount_lateral_m")
    rot = d.get("mount_rotation_rad")
    rot_pairs = None if rot is None else [pair(r) for r in rot]
    seg = d.get("gyro_bias_segment_s")
    return Calibration(
        distance_scale=ds[0],
        distance_scale_std=ds[1],
        turn_scale=ts[0],
        turn_scale_std=ts[1],
        curvature_per_m=cv[0],
        curvature_std_per_m=cv[1],
        gyro_scale=None if gyro is None else pair(gyro)[0],
        gyro_bias_radps=tuple(b for b, _ in bias),
        gyro_bias_std_radps=tuple(s for _, s in bias),
        gyro_bias_segment_s=None if seg is None else float(seg),
        mount_lateral_m=None if mount is None else pair(mount)[0],
        mount_lateral_std_m=None if mount is None else pair(mount)[1],
        mount_rotation_rad=None if rot_pairs is None else _triple(v for v, _ in rot_pairs),
        mount_rotation_std_rad=None if rot_pairs is None else _triple(s for _, s in rot_pairs),
    )


def _triple(values: Iterable[float]) -> tuple[float, float, float]:
    a, b, c = values
    return a, b, c


def window_document(
    *,
    estimate: Estimate,
    shapes_by_stage: Mapping[str, WindowShapeLike | str | None],
    truth: WindowTruth | None = None,
    truth_error: Mapping[str, StageError] | None = None,
    preset: str | None = None,
    source: str | None = None,
    calibration: Calibration | None = None,
) -> dict[str, Any]:
    """The ``window.json`` document, validated; a stage's shape may be a message why none."""
    unknown = set(shapes_by_stage) - set(STAGES)
    if unknown:
        raise ResultError(
            f"window.json: unknown stage(s) {sorted(unknown)}; stages are {list(STAGES)}"
        )
    stages = {st: _stage_shape(shapes_by_stage.get(st), st) for st in STAGES}
    stamps = np.asarray(estimate.stamps_ns, dtype=np.int64)
    doc: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "frame": "odom",
        "shape": stages["optimized"],
        "stages": stages,
        "loops": [_loop_dict(lp, stamps) for lp in estimate.loops],
        "keyframes": len(stamps),
        "start_stamp_ns": int(stamps[0]) if len(stamps) else None,
        "end_stamp_ns": int(stamps[-1]) if len(stamps) else None,
        "stats": {
            str(k): (_num(v) if isinstance(v, float) else v) for k, v in estimate.stats.items()
        },
    }
    if preset is not None:
        doc["preset"] = preset
    if source is not None:
        doc["source"] = source
    if calibration is not None:
        doc["calibration"] = calibration_to_dict(calibration)
    if truth is not None:
        doc["truth"] = {"corners": _strict(truth.corners, "truth.corners")}
    if truth_error is not None:
        missing = [st for st in STAGES if st not in truth_error]
        if missing:
            raise ResultError(f"window.json: truth_error lacks stage(s) {missing}")
        doc["truth_error"] = {st: stage_error_to_dict(truth_error[st]) for st in STAGES}
    validate_window(doc)
    return doc


@cache
def window_schema() -> dict[str, Any]:
    """The JSON Schema (2020-12) of ``window.json``."""
    schema: dict[str, Any] = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))
    return schema


@cache
def window_validator() -> Any:
    """The ``window.json`` schema's validator (made once: importing jsonschema and
    building it costs a few tenths of a second, which a caller may pay ahead of time)."""
    import jsonschema  # imported here: only result checking needs it

    return jsonschema.Draft202012Validator(window_schema())


def validate_window(doc: Any, where: str = "window.json") -> None:
    """Raise ``ResultError`` naming the first offending key when ``doc`` breaks the schema."""
    import jsonschema

    validator = window_validator()
    # best_match descends into oneOf branches, so the message names the deepest key
    e = jsonschema.exceptions.best_match(validator.iter_errors(doc))
    if e is not None:
        key = "/".join(str(x) for x in e.absolute_path) or "(top level)"
        msg = e.message if len(e.message) <= 160 else e.message[:157] + "..."
        raise ResultError(f"{where}: {key}: {msg}")


def write_window_json(path: str | Path, doc: Mapping[str, Any]) -> Path:
    """Validate and write a ``window.json`` document (UTF-8, indented, no NaN)."""
    p = Path(path)
    validate_window(dict(doc), str(p))
    return _dump_window_json(p, doc)


def _dump_window_json(p: Path, doc: Mapping[str, Any]) -> Path:
    """Write an already validated ``window.json`` document."""
    p.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return p


def read_window_json(path: str | Path) -> dict[str, Any]:
    """Read and validate ``window.json``."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ResultError(f"{p}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ResultError(f"{p}: not valid JSON ({exc})") from None
    validate_window(doc, str(p))
    result: dict[str, Any] = doc
    return result


def _arr(v: Any) -> FloatArray:
    """JSON nested lists (null = not computed) → float array with NaN."""

    def conv(x: Any) -> Any:
        return [conv(y) for y in x] if isinstance(x, list) else (np.nan if x is None else x)

    return np.array(conv(v), dtype=float)


def shape_from_dict(d: Mapping[str, Any]) -> StoredShape | None:
    """A ``StoredShape`` from a schema ``stage_shape`` object; None for a stage without one."""
    if d.get("kind") is None:
        return None
    return StoredShape(
        kind=str(d["kind"]),
        corners=_arr(d["corners"]),
        sides_m=_arr(d["sides_m"]),
        center=_arr(d["center"]),
        heading_rad=float(d["heading_rad"]),
        rms_m=float("nan") if d["rms_m"] is None else float(d["rms_m"]),
        edge_rms_m=_arr(d["edge_rms_m"]),
        sides_std_m=_arr(d["sides_std_m"]),
        corners_std_m=_arr(d["corners_std_m"]).reshape(-1, 2),
        n_dots=int(d["n_dots"]),
        uncertainty_method=str(d["uncertainty_method"]),
        # optional: files written before it have no such key
        heading_std_rad=float("nan")
        if d.get("heading_std_rad") is None
        else float(d["heading_std_rad"]),
    )


# --------------------------------------------------------------------------- the folder


def write_result_folder(
    out_dir: str | Path,
    *,
    estimate: Estimate,
    dots_by_stage: Mapping[str, DotsLike],
    shapes_by_stage: Mapping[str, WindowShapeLike | str | None],
    config: Config,
    truth: WindowTruth | None = None,
    truth_error: Mapping[str, StageError] | None = None,
    truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    source: str | None = None,
    calibration: Calibration | None = None,
    extra: Mapping[str, Callable[[Path], object]] | None = None,
    prepared: PreparedFiles | None = None,
) -> ResultPaths:
    """Write the whole result folder; on any failure nothing in ``out_dir`` changes.

    ``shapes_by_stage`` maps ``measured``/``ekf``/``optimized`` to a fitted
    window or to a message saying why there is none. ``truth_poses`` =
    ``(stamps_ns, (N, 3) poses)`` adds ``truth.tum``. ``extra`` maps further
    file names (e.g. ``report.png``) to callables that write that file to the
    path they are given, so they take part in the all-or-nothing write. ``prepared``
    holds the bytes ``prepare_files`` made of these same dots and poses: written as
    they are instead of formatted here.
    """
    out = Path(out_dir)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ResultError(f"{out}: cannot create the result folder ({exc.strerror})") from None
    if not out.is_dir():
        raise ResultError(f"{out}: exists and is not a folder")
    tmp = Path(tempfile.mkdtemp(prefix=".wsr-partial-", dir=out))
    names: dict[str, str] = {
        "window_json": "window.json",
        "measured_tum": "measured.tum",
        "ekf_tum": "ekf.tum",
        "optimized_tum": "optimized.tum",
        "frame_dots_csv": "frame_dots.csv",
        "config_toml": "config.toml",
    }
    try:
        doc = window_document(
            estimate=estimate,
            shapes_by_stage=shapes_by_stage,
            truth=truth,
            truth_error=truth_error,
            preset=config.preset,
            source=source,
            calibration=calibration,
        )
        _dump_window_json(tmp / names["window_json"], doc)  # window_document validated it
        tums: dict[str, tuple[npt.ArrayLike, npt.ArrayLike]] = {
            f"{st}_tum": (estimate.stamps_ns, getattr(estimate, st)) for st in STAGES
        }
        if truth_poses is not None:
            names["truth_tum"] = "truth.tum"
            tums["truth_tum"] = truth_poses
        for key, (stamps, poses) in tums.items():
            if prepared is not None:
                (tmp / names[key]).write_bytes(prepared.tums[key.removesuffix("_tum")])
                continue
            try:
                text = format_tum(stamps, poses)
            except ResultError as exc:
                raise ResultError(f"{out / names[key]}: {exc}") from None
            (tmp / names[key]).write_text(text, encoding="utf-8")
        unknown = set(dots_by_stage) - set(STAGES)
        if unknown:
            raise ResultError(f"frame_dots.csv: unknown stage(s) {sorted(unknown)}")
        if prepared is not None:
            (tmp / names["frame_dots_csv"]).write_bytes(prepared.frame_dots_csv)
        else:
            write_frame_dots(tmp / names["frame_dots_csv"], dots_by_stage)
        dump_config(config, tmp / names["config_toml"])
        extra_names: dict[str, str] = {}
        for fname, writer in (extra or {}).items():
            if Path(fname).name != fname or fname.startswith("."):
                raise ResultError(f"extra result file {fname!r} must be a plain file name")
            writer(tmp / fname)
            if not (tmp / fname).is_file():
                raise ResultError(f"{out / fname}: the writer did not produce the file")
            extra_names[fname] = fname
        # everything is on disk: move it into place (rename within one file system)
        for fname in [*names.values(), *extra_names.values()]:
            (tmp / fname).replace(out / fname)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if created:
            shutil.rmtree(out, ignore_errors=True)
        if isinstance(exc, ResultError):
            # name the file the user asked for, not the temporary one
            raise ResultError(str(exc).replace(str(tmp), str(out))) from None
        raise
    shutil.rmtree(tmp, ignore_errors=True)
    log.info("wrote result folder %s", out)
    return ResultPaths(
        out_dir=out,
        window_json=out / names["window_json"],
        measured_tum=out / names["measured_tum"],
        ekf_tum=out / names["ekf_tum"],
        optimized_tum=out / names["optimized_tum"],
        frame_dots_csv=out / names["frame_dots_csv"],
        config_toml=out / names["config_toml"],
        truth_tum=out / "truth.tum" if "truth_tum" in names else None,
        extra={k: out / k for k in extra_names},
    )


def read_result_folder(path: str | Path) -> ResultFolder:
    """Read a result folder written by ``write_result_folder`` (``window.json`` is required)."""
    p = Path(path)
    if not p.is_dir():
        raise ResultError(f"{p}: not a result folder")
    window = read_window_json(p / "window.json")
    trajectories: dict[str, tuple[IntArray, FloatArray]] = {}
    for stage in (*STAGES, "truth"):
        f = p / f"{stage}.tum"
        if f.is_file():
            trajectories[stage] = read_tum(f)
    dots = read_frame_dots(p / "frame_dots.csv") if (p / "frame_dots.csv").is_file() else {}
    shapes = {st: shape_from_dict(window["stages"][st]) for st in STAGES}
    config: Config | None = None
    if (p / "config.toml").is_file():
        try:
            config = load_config(p / "config.toml")
        except ConfigError as exc:
            raise ResultError(str(exc)) from None
    truth = window.get("truth")
    truth_corners = None if truth is None else np.array(truth["corners"], dtype=float)
    cal = window.get("calibration")
    calibration = None if cal is None else calibration_from_dict(cal)
    return ResultFolder(p, window, trajectories, dots, shapes, config, truth_corners, calibration)
