"""Result folder: TUM, frame_dots.csv, window.json (schema) round trips and atomic writes."""

from __future__ import annotations

import dataclasses
import json
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.fakes import make_shape
from wsr_gtsam.config import default_config, paper_config
from wsr_gtsam.core.estimate import Calibration, Estimate, Loop
from wsr_gtsam.core.metrics import StageError, WindowShapeLike
from wsr_gtsam.core.shape import WindowShape
from wsr_gtsam.errors import ResultError
from wsr_gtsam.io.results import (
    PlacedDots,
    format_tum,
    prepare_files,
    read_frame_dots,
    read_result_folder,
    read_tum,
    read_window_json,
    shape_from_dict,
    validate_window,
    window_document,
    window_schema,
    write_frame_dots,
    write_result_folder,
    write_tum,
    write_window_json,
)
from wsr_gtsam.records import WindowTruth


def FakeShape() -> WindowShape:  # noqa: N802 - reads like the record it builds
    return make_shape(
        edge_rms_m=np.array([0.001, 0.002, 0.003, 0.004]),
        sides_std_m=np.array([0.0005, np.nan]),
        n_dots=321,
        uncertainty_method="monte-carlo over pose marginals (100 samples)",
    )


def make_estimate(n: int = 20) -> Estimate:
    t = 1_700_000_000_123_456_789 + np.arange(n, dtype=np.int64) * 100_000_001
    th = np.linspace(-3.1, 3.1, n)
    opt = np.column_stack([np.linspace(0, 1, n), np.linspace(0, 0.5, n), th])
    return Estimate(
        stamps_ns=t,
        measured=opt + 0.01,
        ekf=opt + 0.005,
        optimized=opt,
        covariances=np.tile(np.eye(3) * 1e-4, (n, 1, 1)),
        loops=[Loop(s=0, e=n - 1, V=0.01, offset=(0.0, 0.0, 0.262), verified=True)],
        stats={"keyframes": n, "solve_s": 0.25, "solver": "lm"},
    )


def make_dots(n: int = 10, seed: int = 0) -> PlacedDots:
    rng = np.random.default_rng(seed)
    return PlacedDots(
        stamps_ns=np.arange(n, dtype=np.int64) * 7 + 3,
        keyframe=np.arange(n, dtype=np.int64) // 3,
        side=np.where(np.arange(n) % 2 == 0, 1, -1).astype(np.int8),
        xy=rng.normal(size=(n, 2)),
    )


def test_fake_shape_is_window_shape_like() -> None:
    assert isinstance(FakeShape(), WindowShapeLike)


# --------------------------------------------------------------------------- TUM


def test_tum_round_trip_exact(tmp_path: Path) -> None:
    e = make_estimate()
    p = write_tum(tmp_path / "o.tum", e.stamps_ns, e.optimized)
    stamps, poses = read_tum(p)
    np.testing.assert_array_equal(stamps, e.stamps_ns)
    np.testing.assert_allclose(poses[:, :2], e.optimized[:, :2], rtol=0, atol=0)
    np.testing.assert_allclose(poses[:, 2], e.optimized[:, 2], atol=1e-12)


def test_tum_format_is_what_evo_reads(tmp_path: Path) -> None:
    """evo: '#' comments, single-space separated, 8 columns, no trailing space."""
    text = format_tum(np.array([1_500_000_000_000_000_001, 5], dtype=np.int64), np.zeros((2, 3)))
    lines = text.splitlines()
    assert lines[0].startswith("#")
    for line in lines[1:]:
        assert not line.endswith(" ") and "  " not in line
        assert len(line.split(" ")) == 8
        [float(v) for v in line.split(" ")]  # every column parses as a float
    assert lines[1].split(" ")[0] == "1500000000.000000001"
    assert lines[2].split(" ")[0] == "0.000000005"
    # identity heading → quaternion (0, 0, 0, 1)
    assert [float(v) for v in lines[1].split(" ")[4:]] == [0.0, 0.0, 0.0, 1.0]


@settings(max_examples=50, deadline=None)
@given(
    ns=st.integers(0, 4_000_000_000_000_000_000),
    x=st.floats(-1e3, 1e3),
    th=st.floats(-np.pi + 1e-9, np.pi),
)
def test_tum_stamp_and_heading_property(ns: int, x: float, th: float) -> None:
    text = format_tum(np.array([ns], dtype=np.int64), np.array([[x, -x, th]]))
    # hypothesis re-runs the body, so a fresh folder per example, not tmp_path
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "t.tum"
        p.write_text(text)
        s, poses = read_tum(p)
    assert int(s[0]) == ns
    assert poses[0, 0] == x
    dth = (poses[0, 2] - th + np.pi) % (2 * np.pi) - np.pi
    assert abs(dth) < 1e-9


def test_tum_reads_exponent_stamps_and_rejects_bad_rows(tmp_path: Path) -> None:
    p = tmp_path / "np.tum"
    p.write_text("1.5e+00 1 2 0 0 0 0 1\n")
    s, poses = read_tum(p)
    assert s.tolist() == [1_500_000_000]
    np.testing.assert_allclose(poses, [[1, 2, 0]])
    p.write_text("# header\n1.0 1 2 0 0 0 1\n")
    with pytest.raises(ResultError, match=r"np\.tum:2: expected 8 columns"):
        read_tum(p)
    p.write_text("1.0 1 two 0 0 0 0 1\n")
    with pytest.raises(ResultError, match="non-numeric"):
        read_tum(p)
    with pytest.raises(ResultError, match="no such TUM file"):
        read_tum(tmp_path / "missing.tum")


def test_tum_rejects_bad_poses(tmp_path: Path) -> None:
    with pytest.raises(ResultError, match=r"pose 1 \(stamp 2 ns\) is not finite"):
        write_tum(tmp_path / "x.tum", np.array([1, 2]), np.array([[0, 0, 0], [np.nan, 0, 0]]))
    with pytest.raises(ResultError, match="integer"):
        write_tum(tmp_path / "x.tum", np.array([1.0, 2.0]), np.zeros((2, 3)))
    with pytest.raises(ResultError, match=r"\(2, 3\)"):
        write_tum(tmp_path / "x.tum", np.array([1, 2]), np.zeros((3, 3)))


# --------------------------------------------------------------------------- frame dots


def test_frame_dots_round_trip(tmp_path: Path) -> None:
    dots = {"measured": make_dots(7, 1), "optimized": make_dots(12, 2)}
    p = write_frame_dots(tmp_path / "d.csv", dots)
    assert p.read_text().splitlines()[0] == "stage,stamp_ns,keyframe,side,x,y"
    back = read_frame_dots(p)
    assert list(back) == ["measured", "optimized"]
    for k, d in dots.items():
        np.testing.assert_array_equal(back[k].xy, d.xy)
        np.testing.assert_array_equal(back[k].stamps_ns, d.stamps_ns)
        np.testing.assert_array_equal(back[k].keyframe, d.keyframe)
        np.testing.assert_array_equal(back[k].side, d.side)


def test_frame_dots_bad_input(tmp_path: Path) -> None:
    bad = PlacedDots(
        np.zeros(2, np.int64), np.zeros(3, np.int64), np.zeros(2, np.int8), np.zeros((2, 2))
    )
    with pytest.raises(ResultError, match="2 points, 2 stamps, 3 keyframes"):
        write_frame_dots(tmp_path / "d.csv", {"ekf": bad})
    p = tmp_path / "h.csv"
    p.write_text("a,b\n")
    with pytest.raises(ResultError, match="header must be"):
        read_frame_dots(p)
    p.write_text("stage,stamp_ns,keyframe,side,x,y\nekf,1,2,1,0.5\n")
    with pytest.raises(ResultError, match=r"h\.csv:2: expected 6 columns"):
        read_frame_dots(p)


def test_frame_dots_from_arrays_defaults() -> None:
    d = PlacedDots.from_arrays([[0, 1], [2, 3]])
    assert len(d) == 2 and d.keyframe.tolist() == [-1, -1] and d.side.tolist() == [0, 0]


# --------------------------------------------------------------------------- window.json


def test_schema_is_valid_json_schema() -> None:
    import jsonschema

    jsonschema.Draft202012Validator.check_schema(window_schema())


def test_window_document_validates_and_round_trips(tmp_path: Path) -> None:
    e = make_estimate()
    truth = WindowTruth(corners=((0, 0), (0.9, 0), (0.9, 1.8), (0, 1.8)))
    err = StageError((0.001, -0.002), 0.003, 0.01, 0.002)
    doc = window_document(
        estimate=e,
        shapes_by_stage={"measured": FakeShape(), "ekf": "no frame seen", "optimized": FakeShape()},
        truth=truth,
        truth_error={
            "measured": err,
            "ekf": StageError(None, None, 0.02, note="no shape"),
            "optimized": err,
        },
        preset="default",
    )
    assert doc["shape"]["kind"] == "rectangle"
    assert doc["stages"]["ekf"] == {"kind": None, "error": "no frame seen"}
    assert doc["shape"]["sides_std_m"] == [0.0005, None]  # NaN → null
    assert doc["loops"][0]["e_stamp_ns"] == int(e.stamps_ns[-1])
    p = write_window_json(tmp_path / "window.json", doc)
    assert "NaN" not in p.read_text()
    assert read_window_json(p) == json.loads(json.dumps(doc))


def test_heading_std_round_trips_and_may_be_absent() -> None:
    shape = dataclasses.replace(FakeShape(), heading_std_rad=0.0025)
    doc = window_document(estimate=make_estimate(), shapes_by_stage={"optimized": shape})
    validate_window(doc)
    back = shape_from_dict(doc["stages"]["optimized"])
    assert back is not None and back.heading_std_rad == 0.0025
    # a window.json written before the key existed still reads (σ unknown)
    doc["stages"]["optimized"].pop("heading_std_rad")
    doc["shape"].pop("heading_std_rad", None)
    validate_window(doc)
    old = shape_from_dict(doc["stages"]["optimized"])
    assert old is not None and np.isnan(old.heading_std_rad)
    doc["shape"]["heading_std_rad"] = -1.0
    with pytest.raises(ResultError, match="shape"):
        validate_window(doc)


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d["shape"].__setitem__("kind", "circle"), "shape"),
        (lambda d: d["stages"].pop("ekf"), "stages"),
        (lambda d: d["loops"][0].__setitem__("s", -1), "loops/0/s"),
        (lambda d: d.__setitem__("extra_key", 1), "(top level)"),
        (lambda d: d["shape"]["corners"].pop() and d["shape"]["corners"].pop(), "shape"),
    ],
)
def test_validator_names_the_key(mutate: object, key: str) -> None:
    doc = window_document(estimate=make_estimate(), shapes_by_stage={"optimized": FakeShape()})
    mutate(doc)  # type: ignore[operator]
    with pytest.raises(ResultError, match=re.escape(f"window.json: {key}")):
        validate_window(doc)


def test_read_window_json_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "window.json"
    p.write_text("{not json")
    with pytest.raises(ResultError, match="not valid JSON"):
        read_window_json(p)
    p.write_text("{}")
    with pytest.raises(ResultError, match="required property"):
        read_window_json(p)


def test_non_finite_corner_is_an_error() -> None:
    corners = FakeShape().corners.copy()
    corners[0, 0] = np.inf
    s = dataclasses.replace(FakeShape(), corners=corners)
    with pytest.raises(ResultError, match=r"stages\.optimized\.corners is not finite"):
        window_document(estimate=make_estimate(), shapes_by_stage={"optimized": s})


# --------------------------------------------------------------------------- folder


def test_result_folder_round_trip(tmp_path: Path) -> None:
    e = make_estimate()
    out = tmp_path / "res"
    dots = {"measured": make_dots(5), "ekf": make_dots(6), "optimized": make_dots(7)}
    truth_t = e.stamps_ns
    paths = write_result_folder(
        out,
        estimate=e,
        dots_by_stage=dots,
        shapes_by_stage={"measured": FakeShape(), "ekf": FakeShape(), "optimized": FakeShape()},
        config=paper_config(),
        truth=WindowTruth(corners=((0, 0), (1, 0), (1, 2), (0, 2))),
        truth_poses=(truth_t, e.optimized),
        extra={"note.txt": lambda p: p.write_text("hi")},
    )
    assert sorted(f.name for f in out.iterdir()) == sorted(
        [
            "window.json",
            "measured.tum",
            "ekf.tum",
            "optimized.tum",
            "truth.tum",
            "frame_dots.csv",
            "config.toml",
            "note.txt",
        ]
    )
    assert all(p.is_file() for p in paths.all())
    back = read_result_folder(out)
    assert back.config == paper_config()
    assert back.window["preset"] == "paper"
    for stage in ("measured", "ekf", "optimized"):
        np.testing.assert_array_equal(back.trajectories[stage][0], e.stamps_ns)
        np.testing.assert_allclose(back.trajectories[stage][1][:, :2], getattr(e, stage)[:, :2])
        np.testing.assert_array_equal(back.dots[stage].xy, dots[stage].xy)
        shape = back.shapes[stage]
        assert shape is not None and isinstance(shape, WindowShapeLike)
        np.testing.assert_array_equal(shape.corners, FakeShape().corners)
        assert np.isnan(shape.sides_std_m[1])
        assert np.isnan(shape.heading_std_rad)  # not estimated: null, read back as NaN
    assert back.truth_corners is not None and back.truth_corners.shape == (4, 2)


@pytest.mark.parametrize("with_truth", [True, False])
def test_prepared_files_write_the_same_bytes(tmp_path: Path, with_truth: bool) -> None:
    """``prepare_files`` ahead of the write gives the folder the write would make itself."""
    e = make_estimate(40)
    dots = {"measured": make_dots(5), "ekf": make_dots(6, seed=1), "optimized": make_dots(7, 2)}
    truth_poses = (e.stamps_ns + 3, e.optimized + 1e-3) if with_truth else None
    common = {
        "estimate": e,
        "dots_by_stage": dots,
        "shapes_by_stage": {"measured": FakeShape(), "ekf": "none", "optimized": FakeShape()},
        "config": default_config(),
        "truth_poses": truth_poses,
    }
    write_result_folder(tmp_path / "a", **common)  # type: ignore[arg-type]
    prepared = prepare_files(e, dots, truth_poses)
    write_result_folder(tmp_path / "b", prepared=prepared, **common)  # type: ignore[arg-type]
    names = sorted(f.name for f in (tmp_path / "a").iterdir())
    assert names == sorted(f.name for f in (tmp_path / "b").iterdir())
    assert ("truth.tum" in names) == with_truth
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_prepare_files_raises_where_the_write_would() -> None:
    bad = make_dots(4)
    bad.xy[1, 0] = np.nan
    with pytest.raises(ResultError, match="not finite"):
        prepare_files(make_estimate(), {"ekf": bad})


def test_failure_leaves_existing_folder_untouched(tmp_path: Path) -> None:
    out = tmp_path / "res"
    e = make_estimate()
    write_result_folder(
        out,
        estimate=e,
        dots_by_stage={},
        shapes_by_stage={"optimized": FakeShape()},
        config=default_config(),
    )
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    bad = make_estimate()
    bad.ekf = bad.ekf.copy()
    bad.ekf[3, 1] = np.nan
    with pytest.raises(ResultError, match=r"res/ekf\.tum: .*pose 3"):
        write_result_folder(
            out,
            estimate=bad,
            dots_by_stage={},
            shapes_by_stage={"optimized": FakeShape()},
            config=paper_config(),
        )
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert after == before  # no temp folder left, nothing half replaced


def test_failure_in_extra_writer_removes_new_folder(tmp_path: Path) -> None:
    out = tmp_path / "new"

    def boom(p: Path) -> None:
        p.write_text("partial")
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_result_folder(
            out,
            estimate=make_estimate(),
            dots_by_stage={},
            shapes_by_stage={},
            config=paper_config(),
            extra={"report.png": boom},
        )
    assert not out.exists()


def test_result_folder_rejects_unknown_stage(tmp_path: Path) -> None:
    with pytest.raises(ResultError, match="unknown stage"):
        write_result_folder(
            tmp_path / "r",
            estimate=make_estimate(),
            dots_by_stage={"raw": make_dots()},
            shapes_by_stage={},
            config=paper_config(),
        )
    with pytest.raises(ResultError, match="not a result folder"):
        read_result_folder(tmp_path / "nothing")


# --------------------------------------------------------------------------- calibration

CAL_FULL = Calibration(
    distance_scale=0.997,
    distance_scale_std=0.001,
    turn_scale=0.986,
    turn_scale_std=0.004,
    curvature_per_m=-0.0125,
    curvature_std_per_m=0.003,
    gyro_scale=0.997,
    gyro_bias_radps=(0.0017, 0.0016),
    gyro_bias_std_radps=(1e-4, float("nan")),
    gyro_bias_segment_s=25.0,
    mount_lateral_m=0.0012,
    mount_lateral_std_m=0.0004,
    mount_rotation_rad=(0.01, -0.008, 0.0),
    mount_rotation_std_rad=(0.002, 0.003, 0.001),
)
CAL_WHEELS_ONLY = Calibration(1.01, 0.002, 0.99, 0.01, 0.0, 0.005)


@pytest.mark.parametrize("cal", [CAL_FULL, CAL_WHEELS_ONLY], ids=["gyro+mount", "wheels"])
def test_calibration_round_trips_through_the_folder(tmp_path: Path, cal: Calibration) -> None:
    e = make_estimate()
    out = tmp_path / "res"
    write_result_folder(
        out,
        estimate=e,
        dots_by_stage={},
        shapes_by_stage={"optimized": FakeShape()},
        config=default_config(),
        calibration=cal,
    )
    doc = json.loads((out / "window.json").read_text())
    assert doc["calibration"]["turn_scale"] == {"value": cal.turn_scale, "std": cal.turn_scale_std}
    back = read_result_folder(out).calibration
    assert back is not None
    for f in dataclasses.fields(Calibration):
        a, b = getattr(cal, f.name), getattr(back, f.name)
        np.testing.assert_array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float))


def test_no_calibration_key_without_one(tmp_path: Path) -> None:
    doc = window_document(estimate=make_estimate(), shapes_by_stage={"optimized": FakeShape()})
    assert "calibration" not in doc


def test_calibration_schema_rejects_a_negative_sigma() -> None:
    doc = window_document(
        estimate=make_estimate(), shapes_by_stage={"optimized": FakeShape()}, calibration=CAL_FULL
    )
    doc["calibration"]["distance_scale"]["std"] = -1.0
    with pytest.raises(ResultError, match="calibration/distance_scale/std"):
        validate_window(doc)
