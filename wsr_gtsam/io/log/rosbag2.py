"""rosbag2 bag folders: ``metadata.yaml`` validation, the files of a log, sqlite3 bags.

Internal to :mod:`wsr_gtsam.io.log`; a bare ``.mcap`` file or a folder of them needs
no ``metadata.yaml``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from wsr_gtsam.errors import LogError
from wsr_gtsam.io.log.mcap_parse import _Conn, _FileContents


def _log_files(path: Path) -> tuple[list[Path], str]:
    """The MCAP files of a log and its storage kind ("mcap" or "sqlite3")."""
    if not path.exists():
        raise LogError(f"{path}: no such file or directory")
    if path.is_file():
        return [path], "mcap"
    meta = path / "metadata.yaml"
    if not meta.is_file():
        mcaps = sorted(path.glob("*.mcap"))
        if not mcaps:
            raise LogError(f"{path}: a directory without metadata.yaml or .mcap files")
        return mcaps, "mcap"
    info = _bag_info(meta)
    storage = info["storage_identifier"]
    if info["compression_mode"].upper() == "FILE":
        raise LogError(f"{path}: file-compressed rosbag2 is not supported; decompress it first")
    if storage == "sqlite3":
        return [path], "sqlite3"
    if storage != "mcap":
        raise LogError(f"{meta}: storage_identifier: unsupported rosbag2 storage {storage!r}")
    rel = info["relative_file_paths"] or [p.name for p in sorted(path.glob("*.mcap"))]
    files = [path / r for r in rel]
    for f in files:
        if not f.is_file():
            raise LogError(f"{path}: metadata.yaml lists {f.name}, which is missing")
    return files, "mcap"


def _bag_info(meta: Path) -> dict[str, Any]:
    """The fields of a rosbag2 ``metadata.yaml`` this reader uses, shape-checked.

    Returns ``storage_identifier`` (str), ``compression_mode`` (str) and
    ``relative_file_paths`` (list of relative str paths, possibly empty); anything
    else of the wrong shape is a ``LogError`` naming the first wrong field.
    """
    from ruamel.yaml import YAML  # lazy: only rosbag2 folders have a metadata.yaml to parse

    try:
        doc = YAML(typ="safe").load(meta.read_text())
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise LogError(f"{meta}: not a rosbag2 metadata file (YAML: {first})") from None
    top = "rosbag2_bagfile_information"
    if not isinstance(doc, dict) or top not in doc:
        got = type(doc).__name__ if not isinstance(doc, dict) else "no such key"
        raise LogError(f"{meta}: {top}: expected a mapping at the top level ({got})")
    info = doc[top]
    if not isinstance(info, dict):
        raise LogError(f"{meta}: {top}: expected a mapping, got {_yaml_kind(info)}")
    out: dict[str, Any] = {}
    for key, default in (("storage_identifier", "mcap"), ("compression_mode", "")):
        v = info.get(key, default)
        v = default if v is None else v
        if not isinstance(v, str):
            raise LogError(f"{meta}: {top}.{key}: expected a string, got {_yaml_kind(v)}")
        out[key] = v
    rel = info.get("relative_file_paths")
    rel = [] if rel is None else rel
    if not isinstance(rel, list):
        raise LogError(f"{meta}: {top}.relative_file_paths: expected a list, got {_yaml_kind(rel)}")
    for i, item in enumerate(rel):
        if not isinstance(item, str) or not item:
            raise LogError(
                f"{meta}: {top}.relative_file_paths[{i}]: expected a file name,"
                f" got {_yaml_kind(item)}"
            )
        p = Path(item)
        if p.is_absolute() or ".." in p.parts:
            raise LogError(
                f"{meta}: {top}.relative_file_paths[{i}]: {item!r} is not inside the bag"
            )
    out["relative_file_paths"] = rel
    return out


def _yaml_kind(v: object) -> str:
    if v is None:
        return "null"
    text = repr(v)
    return f"{type(v).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


def _read_sqlite(path: Path) -> _FileContents:
    """A rosbag2 sqlite3 bag, through rosbags (no truncation recovery there)."""
    from rosbags.rosbag2 import Reader  # lazy: only sqlite3 bags need the rosbag2 reader

    out = _FileContents()
    try:
        with Reader(path) as r:
            conns = {
                c.id: _Conn(
                    c.topic,
                    c.msgtype,
                    getattr(c.ext, "serialization_format", "") or "cdr",
                    c.msgdef.data or None,
                )
                for c in r.connections
            }
            out.conns = list(conns.values())
            for c, t, raw in r.messages():
                conns[c.id].messages.append((t, raw))
    except Exception as e:
        raise LogError(f"{path}: cannot read rosbag2 sqlite3 bag: {e}") from None
    return out
