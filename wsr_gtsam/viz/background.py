"""``report.png`` drawn in a separate process, so that it costs the run little wall time.

The process is started when a run begins: it imports matplotlib and draws a small
warm-up figure (fonts loaded, caches filled) on another core while the log is read
and solved. As soon as the poses and dots are final, ``begin`` may hand it those: it
draws Figures 12–14 while the caller still fits the windows (``viz.report.ReportDraft``).
When the result is ready, ``start`` hands it the rest of the figure's data (plain
arrays; no GTSAM, SciPy or fitted-shape classes to import there) and it draws
``report.png`` into a private folder while the caller writes the other result files;
``Pending.finish`` waits for it and moves the file into place. The image is the one
``viz.report.render_report`` draws in this process. If the process cannot be started
or dies, the report is drawn here instead (same image, logged).
"""

from __future__ import annotations

import logging
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from wsr_gtsam.core.metrics import WindowShapeLike
from wsr_gtsam.errors import ResultError, WsrError
from wsr_gtsam.types import FloatArray
from wsr_gtsam.viz.subsample import plotted

log = logging.getLogger(__name__)

REPORT_NAME = "report.png"


@dataclass(frozen=True)
class ShapeSummary:
    """What the report reads of a fitted window (odom frame, m, rad), as plain arrays."""

    kind: str
    corners: FloatArray
    sides_m: FloatArray
    center: FloatArray
    heading_rad: float
    rms_m: float


def _plain_shape(shape: WindowShapeLike | str | None) -> ShapeSummary | str | None:
    """A fitted window as a ``ShapeSummary``; reasons (str) and None as they are."""
    if shape is None or isinstance(shape, str):
        return shape
    return ShapeSummary(
        kind=str(shape.kind),
        corners=np.asarray(shape.corners, dtype=float),
        sides_m=np.asarray(shape.sides_m, dtype=float),
        center=np.asarray(shape.center, dtype=float),
        heading_rad=float(shape.heading_rad),
        rms_m=float(shape.rms_m),
    )


def _same_shape(a: ShapeSummary | str | None, b: ShapeSummary | str | None) -> bool:
    """Whether two plain windows (or reasons) draw the same."""
    if not isinstance(a, ShapeSummary) or not isinstance(b, ShapeSummary):
        return a == b
    return a.kind == b.kind and all(
        np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
        for f in ("corners", "sides_m", "center", "heading_rad", "rms_m")
    )


_BLANK: list[Any] = []  # the report's empty figure, made during the warm-up


def _warm_up() -> None:
    """Import the report's modules, draw a tiny figure with text (fonts, caches) and make
    the report's empty figure (its axes are a sixth of the drawing)."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from wsr_gtsam.viz.report import blank_report

    fig = Figure(figsize=(1.0, 1.0), dpi=50)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot([0.0, 1.0], [0.0, 1.0], label="x")
    ax.set_title("θ (rad)", fontsize=9)
    ax.legend(fontsize=7)
    fig.savefig(io.BytesIO(), format="png")
    _BLANK.append(blank_report())


def _render(path: str, args: dict[str, Any]) -> str:
    from wsr_gtsam.viz.report import render_report

    blank = _BLANK.pop() if _BLANK else None
    return str(render_report(path, **args, blank=blank))


def _begin(args: dict[str, Any]) -> Any:
    from wsr_gtsam.viz.report import ReportDraft

    blank = _BLANK.pop() if _BLANK else None
    return ReportDraft(**args, blank=blank)


class Pending:
    """One report being drawn into a private folder; ``finish`` puts it at its path."""

    def __init__(
        self,
        proc: subprocess.Popen[bytes] | None,
        folder: Path,
        args: dict[str, Any],
        begun: threading.Thread | None = None,
    ) -> None:
        self._folder = folder
        self._args = args
        self._reply: tuple[bytes, bytes] | None = None
        self._thread: threading.Thread | None = None
        if proc is not None:
            path = str(folder / REPORT_NAME)
            if begun is not None:  # the process has the rest: only the windows are new
                request = pickle.dumps(("finish", path, args["shapes_by_stage"]))
            else:
                request = pickle.dumps(("draw", path, args))
            self._thread = threading.Thread(
                target=self._talk, args=(proc, request, begun), name="wsr-report", daemon=True
            )
            self._thread.start()
        self._proc = proc

    def _talk(
        self, proc: subprocess.Popen[bytes], request: bytes, begun: threading.Thread | None
    ) -> None:
        if begun is not None:
            begun.join()  # the first part is in the pipe (or failed: then so does this)
        try:
            self._reply = proc.communicate(request)
        except (OSError, ValueError) as exc:  # the process is gone: finish() draws here
            log.debug("report process: %s", exc)

    def _drawn(self) -> bool:
        """Wait for the process; whether it drew the report (a reported error raises)."""
        if self._thread is None or self._proc is None:
            return False
        self._thread.join()
        out, err = self._reply or (b"", b"")
        try:
            status, message = pickle.loads(out)
        except Exception:  # died before answering: say why, draw here
            tail = err.decode(errors="replace").strip().splitlines()[-1:] or ["no output"]
            log.warning(
                "report process failed (exit %s: %s); drawing the report here",
                self._proc.returncode,
                tail[0],
            )
            return False
        if status == "error":
            raise ResultError(str(message))
        return status == "ok"

    def finish(self, path: Path) -> Path:
        """Wait for the drawing, move it to ``path`` and return that."""
        src = self._folder / REPORT_NAME
        try:
            if not self._drawn():
                _render(str(src), self._args)
            shutil.move(src, path)
        finally:
            shutil.rmtree(self._folder, ignore_errors=True)
        return path

    def discard(self) -> None:
        """Drop the report (the caller's write failed): wait for the process, clean up."""
        try:
            self._drawn()
        except ResultError as exc:  # the write's own error is the one to report
            log.debug("discarded report failed too: %s", exc)
        shutil.rmtree(self._folder, ignore_errors=True)


class ReportProcess:
    """A ``python -m wsr_gtsam.viz.background`` process for one ``report.png``, warming
    up from the moment it is created."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen[bytes] | None = None
        self._begun: threading.Thread | None = None
        self._early: tuple[ShapeSummary | str | None] | None = None  # begin's optimised window
        env = dict(os.environ)
        # the child imports this copy of the package, wherever it was found
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "wsr_gtsam.viz.background"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                env=env,
            )
        except OSError as exc:
            log.warning("cannot start the report process (%s); drawing in this one", exc)

    def begin(
        self,
        estimate: object,
        *,
        dots_by_stage: Mapping[str, FloatArray],
        truth_corners: FloatArray | None = None,
        truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
        title: str | None = None,
        optimized_shape: WindowShapeLike | str | None = None,
        optimized_known: bool = False,
    ) -> None:
        """Hand the process the report's final poses and dots, to draw what does not show
        the windows (``ReportDraft``) while they are fitted; ``start`` must then be given
        the same data. With ``optimized_known``, ``optimized_shape`` is the optimised
        stage's final window (its residual panel is drawn now; should ``start`` be given
        another, the report is drawn here instead). Sent by a thread: the process may
        still be warming up."""
        if self._proc is None or self._begun is not None or self._proc.stdin is None:
            return
        dots, truth = plotted(dots_by_stage, truth_poses)
        early = _plain_shape(optimized_shape) if optimized_known else None
        self._early = (early,) if optimized_known else None
        args = {"estimate": estimate, "dots_by_stage": dots, "truth_poses": truth}
        args |= {"truth_corners": truth_corners, "title": title}
        args |= {"optimized_shape": early, "early_residual": optimized_known}
        request = pickle.dumps(("begin", args))
        self._begun = threading.Thread(
            target=_send, args=(self._proc, request), name="wsr-report-begin", daemon=True
        )
        self._begun.start()

    def start(
        self,
        estimate: object,
        *,
        dots_by_stage: Mapping[str, FloatArray],
        shapes_by_stage: Mapping[str, WindowShapeLike | str | None],
        **kwargs: Any,
    ) -> Pending:
        """Begin drawing the report of ``estimate`` (``render_report``'s arguments; after
        ``begin``, the same estimate, dots and truth as it was given); one report per
        process."""
        # only what the report draws crosses the pipe: not every dot and true pose
        dots, truth = plotted(dots_by_stage, kwargs.pop("truth_poses", None))
        args: dict[str, Any] = {
            "estimate": estimate,
            "dots_by_stage": dots,
            "shapes_by_stage": {k: _plain_shape(v) for k, v in shapes_by_stage.items()},
            "truth_poses": truth,
            **kwargs,
        }
        folder = Path(tempfile.mkdtemp(prefix="wsr-report-"))
        early, self._early = self._early, None
        if early is not None and not _same_shape(
            early[0], args["shapes_by_stage"].get("optimized")
        ):
            log.debug("report process: the optimised window changed since begin; drawn here")
            self.close()
        proc, self._proc = self._proc, None
        begun, self._begun = self._begun, None
        return Pending(proc, folder, args, begun)

    def close(self) -> None:
        """End a process that was never given a report (e.g. the run failed)."""
        if self._proc is not None:
            proc, self._proc = self._proc, None
            proc.kill()
            if self._begun is not None:
                self._begun.join()
                self._begun = None
            proc.communicate()

    def __enter__(self) -> ReportProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _send(proc: subprocess.Popen[bytes], request: bytes) -> None:
    """Write the first part of a request to the process (a dead one is found by the rest)."""
    assert proc.stdin is not None
    try:
        proc.stdin.write(request)
        proc.stdin.flush()
    except (OSError, ValueError) as exc:
        log.debug("report process: %s", exc)


def main() -> None:
    """The report process: warm up, read a pickled request on stdin — ``("draw", path,
    args)``, or ``("begin", args)`` then ``("finish", path, shapes)`` — draw it, answer
    ``("ok", path)`` or ``("error", message)`` on stdout; end of input ends it."""
    _warm_up()
    try:
        request = pickle.load(sys.stdin.buffer)
        draft = None
        if request[0] == "begin":
            try:
                draft = _begin(request[1])
            except WsrError as exc:
                draft = exc
            request = pickle.load(sys.stdin.buffer)
    except EOFError:
        return
    try:
        if isinstance(draft, WsrError):
            raise draft
        if draft is not None:
            reply: tuple[str, str] = ("ok", str(draft.finish(request[1], request[2])))
        else:
            reply = ("ok", _render(request[1], request[2]))
    except WsrError as exc:
        reply = ("error", str(exc))
    sys.stdout.buffer.write(pickle.dumps(reply))
    sys.stdout.buffer.flush()


if __name__ == "__main__":
    main()
