"""Finding the logs of a batch, and the hashes that decide whether a log is redone."""

from __future__ import annotations

import glob
import hashlib
import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import wsr_gtsam
from wsr_gtsam.config import Config, config_to_dict
from wsr_gtsam.errors import LogError

_GLOB_CHARS = set("*?[")


def find_logs(args: Iterable[str | Path], exclude: Path | None = None) -> list[tuple[str, str]]:
    """LOGS arguments → ``(log, folder name)`` pairs, in a stable order.

    An argument is a log file, a rosbag2 directory (``metadata.yaml``), a
    directory searched recursively for both (hidden folders and ``exclude``
    left out), or a glob (``**`` allowed). A file found in a directory is named
    by its path under that directory, ``/`` written ``__``, suffix dropped;
    names that still collide get a hash of the log's path appended.
    """
    found: list[tuple[Path, str]] = []
    for arg in args:
        text = str(arg)
        p = Path(text)
        if p.exists():
            matches = [p]
        elif _GLOB_CHARS & set(text):
            # absolute patterns and ** across roots: Path.glob takes neither
            matches = [Path(m) for m in sorted(glob.glob(text, recursive=True))]  # noqa: PTH207
            if not matches:
                raise LogError(f"{text}: the pattern matches nothing")
        else:
            raise LogError(f"{text}: no such file or directory")
        for m in matches:
            if m.is_file() or _is_bag(m):
                found.append((m, m.stem if m.is_file() else m.name))
            elif m.is_dir():
                found.extend((f, _rel_name(f, m)) for f in _walk(m, exclude))
    seen: set[Path] = set()
    unique: list[tuple[Path, str]] = []
    for path, name in found:
        key = path.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((path, name))
    counts: dict[str, int] = {}
    for _, name in unique:
        counts[name] = counts.get(name, 0) + 1
    out = []
    for path, name in unique:
        if counts[name] > 1:
            name = f"{name}-{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:8]}"
        out.append((str(path), name))
    return out


def _is_bag(p: Path) -> bool:
    return p.is_dir() and (p / "metadata.yaml").is_file()


def _rel_name(f: Path, root: Path) -> str:
    rel = f.relative_to(root)
    parts = [*rel.parts[:-1], rel.stem if f.is_file() else rel.name]
    return "__".join(parts)


def _walk(root: Path, exclude: Path | None) -> Iterator[Path]:
    skip = exclude.resolve() if exclude is not None else None
    for d, dirs, files in os.walk(root):
        here = Path(d)
        keep = []
        for sub in sorted(dirs):
            sp = here / sub
            if sub.startswith(".") or (skip is not None and sp.resolve() == skip):
                continue
            if _is_bag(sp):
                yield sp
            else:
                keep.append(sub)
        dirs[:] = keep
        for f in sorted(files):
            if f.endswith(".mcap") and not f.startswith("."):
                yield here / f


# --------------------------------------------------------------------------- identity


def content_hash(path: str | Path) -> str:
    """SHA-256 of a log's bytes: the file, or every file of a directory (names and bytes)."""
    p = Path(path)
    h = hashlib.sha256()
    try:
        if p.is_dir():
            for f in sorted(x for x in p.rglob("*") if x.is_file()):
                h.update(str(f.relative_to(p)).encode() + b"\0")
                with f.open("rb") as fh:
                    h.update(hashlib.file_digest(fh, "sha256").digest())
        else:
            with p.open("rb") as fh:
                h.update(hashlib.file_digest(fh, "sha256").digest())
    except FileNotFoundError:
        raise LogError(f"{p}: no such file or directory") from None
    except OSError as exc:
        raise LogError(f"{p}: cannot read ({exc.strerror})") from None
    return h.hexdigest()


def config_key(config: Config, solver: str | None = None, report: bool = True) -> str:
    """A hash of the configuration in force and the options that change the folder."""
    doc = {"config": config_to_dict(config), "solver": solver, "report": report}
    text = json.dumps(doc, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def code_version() -> str:
    """The package version and a hash of its source files: any code change redoes logs."""
    root = Path(wsr_gtsam.__file__).parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*")):
        if f.suffix in (".py", ".json", ".toml") and "__pycache__" not in f.parts:
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return f"{wsr_gtsam.__version__}+{h.hexdigest()[:12]}"
