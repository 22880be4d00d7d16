"""Configuration from and to TOML: every key checked against the schema's types.

Matrices are written either as a list of n numbers (the diagonal) or as an
n×n nested list. ``load_config`` reads a TOML file over a preset and validates
every key; ``dump_config`` writes the configuration in force beside a result.
The coercion is hand-written: the schema is plain frozen dataclasses, and the
checks (finite numbers, square symmetric positive-definite covariances, one
error line naming the key) are the project's own.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import numpy as np
import tomli_w

from wsr_gtsam.config.presets import preset
from wsr_gtsam.config.schema import Config, Matrix, as_array, diag
from wsr_gtsam.errors import ConfigError


def _is_matrix(hint: Any) -> bool:
    return bool(hint == Matrix)


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Check ``value`` against a type hint and convert it (lists → tuples, ints → floats)."""
    origin = get_origin(hint)
    if _is_matrix(hint):
        return _coerce_matrix(value, key)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not np.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if origin is Literal:
        if value not in get_args(hint):
            raise ConfigError(f"{key}: expected one of {list(get_args(hint))}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list of {len(args)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(
            _coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if origin in (typing.Union, types.UnionType):
        for arg in get_args(hint):
            try:
                return _coerce(value, arg, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} does not match {hint}")
    raise ConfigError(f"{key}: unsupported type {hint}")  # pragma: no cover


def _coerce_matrix(value: Any, key: str) -> Matrix:
    if not isinstance(value, list | tuple) or not value:
        raise ConfigError(f"{key}: expected a diagonal list or a square nested list")
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        rows = diag(*value)
    else:
        n = len(value)
        if not all(isinstance(r, list | tuple) and len(r) == n for r in value):
            raise ConfigError(f"{key}: expected a square {n}×{n} nested list")
        rows = tuple(tuple(float(_coerce(v, float, key)) for v in r) for r in value)
    arr = np.array(rows)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{key}: must be finite")
    return rows


_SHAPES: dict[str, int] = {"P0": 3, "Q": 2, "R": 3, "W": 3, "S": 3, "K": 3}
_SHAPES.update(Q_gyro=2, R_gyro=3)  # gyro-aided EKF (beyond the paper)


_COVARIANCES = {"P0", "Q", "R", "S", "K", "Q_gyro", "R_gyro"}


def _check_matrix(name: str, key: str, m: Matrix) -> None:
    n = _SHAPES.get(name)
    arr = as_array(m)
    if n is not None and arr.shape != (n, n):
        raise ConfigError(f"{key}: expected {n}×{n} (or {n} diagonal values), got {arr.shape}")
    if not np.allclose(arr, arr.T):
        raise ConfigError(f"{key}: must be symmetric")
    eig = np.linalg.eigvalsh(arr)
    if name in _COVARIANCES and np.any(eig <= 0):
        raise ConfigError(f"{key}: a covariance must be positive definite (eigenvalues {eig})")
    if name == "W" and np.any(eig < 0):
        raise ConfigError(f"{key}: weight must be positive semi-definite")


def _build(cls: type, data: Mapping[str, Any], base: Any, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ConfigError(f"unknown key {prefix}{k!r}; known: {sorted(names)}")
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        key = f"{prefix}{f.name}"
        hint = hints[f.name]
        value = data[f.name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{key}: expected a table")
            changes[f.name] = _build(
                typing.cast(type, hint), value, getattr(base, f.name), f"{key}."
            )
            continue
        coerced = _coerce(value, hint, key)
        if _is_matrix(hint):
            _check_matrix(f.name, key, coerced)
        changes[f.name] = coerced
    return dataclasses.replace(base, **changes)


def _validate(cfg: Config) -> None:
    """Cross-field checks that a single value cannot express."""
    for section in dataclasses.fields(cfg):
        obj = getattr(cfg, section.name)
        if not dataclasses.is_dataclass(obj):
            continue
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            key = f"{section.name}.{f.name}"
            if _is_matrix(typing.get_type_hints(type(obj))[f.name]):
                _check_matrix(f.name, key, v)
            elif isinstance(v, float) and not isinstance(v, bool) and v < 0:
                raise ConfigError(f"{key}: must not be negative, got {v}")
    lo, hi = cfg.scan.frame_band_m
    if not lo < hi:
        raise ConfigError(f"scan.frame_band_m: lower bound {lo} must be below upper {hi}")


# Keys that were duplicates or sat in another section, and where they are now:
# older configuration files (and result folders) keep loading.
MOVED: dict[tuple[str, str], tuple[str, str]] = {
    ("window", "loss_scale_m"): ("shape", "loss_scale_m"),
    ("window", "gyro_bias_prior_sigma"): ("ekf", "gyro_bias_prior_sigma"),
    ("window", "gyro_bias_walk"): ("ekf", "gyro_bias_walk"),
    ("window", "loop_radius_m"): ("loops", "frame_radius_m"),
    ("window", "loop_drift_per_m"): ("loops", "frame_drift_per_m"),
    ("window", "loop_gate_m"): ("loops", "frame_gate_m"),
    ("window", "loop_max_rms_m"): ("loops", "frame_max_rms_m"),
    ("window", "loop_min_inliers"): ("loops", "frame_min_inliers"),
    ("window", "loop_cov_inflation"): ("loops", "frame_cov_inflation"),
    ("window", "loop_factors"): ("loops", "frame_loop_factors"),
}


# Keys that were removed, and the one value that means what the code now does.
REMOVED: dict[tuple[str, str], object] = {("window", "summary"): "quadratic"}


def _moved(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with moved keys at their new place; a clash of old and new values is an error."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in data.items()}
    for (sec, key), kept in REMOVED.items():
        table = out.get(sec)
        if isinstance(table, dict) and key in table and table.pop(key) != kept:
            raise ConfigError(f"{sec}.{key} was removed: only {kept!r} remains")
    for (sec, key), (new_sec, new_key) in MOVED.items():
        old = out.get(sec)
        if not isinstance(old, dict) or key not in old:
            continue
        value = old.pop(key)
        target = out.setdefault(new_sec, {})
        if not isinstance(target, dict):
            continue  # reported by _build: expected a table
        if new_key in target and target[new_key] != value:
            raise ConfigError(
                f"{sec}.{key} is now {new_sec}.{new_key}, and both are set differently"
            )
        target.setdefault(new_key, value)
    return out


def config_from_dict(data: Mapping[str, Any], base: Config | None = None) -> Config:
    """Build a validated Config from a nested mapping over ``base`` (or the preset it names)."""
    if base is None:
        name = data.get("preset", "default")
        if not isinstance(name, str):
            raise ConfigError(f"preset: expected a string, got {name!r}")
        base = preset(name)
    elif "preset" in data and data["preset"] != base.preset:
        base = preset(str(data["preset"]))
    cfg = _build(Config, _moved(data), base, "")
    _validate(cfg)
    return cfg


def load_config(path: str | Path, base: Config | None = None) -> Config:
    """Read a TOML file; keys absent from it keep the values of ``base`` (or its preset)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    try:
        return config_from_dict(data, base)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Nested plain dict (lists, not tuples) of a Config, as TOML writes it."""

    def plain(v: Any) -> Any:
        if isinstance(v, tuple) and v and isinstance(v[0], tuple):
            arr = np.array(v)
            if np.array_equal(arr, np.diag(np.diag(arr))):
                return [float(x) for x in np.diag(arr)]  # a diagonal matrix as its diagonal
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = {g.name: plain(getattr(v, g.name)) for g in dataclasses.fields(v)}
        else:
            out[f.name] = plain(v)
    return out


def dump_config(cfg: Config, path: str | Path) -> Path:
    """Write the configuration in force as TOML (loadable by ``load_config``)."""
    p = Path(path)
    p.write_text(tomli_w.dumps(config_to_dict(cfg)), encoding="utf-8")
    return p
