"""The import-circle and layering check of ``make lint`` (``tools/check_imports.py``)."""

from __future__ import annotations

from pathlib import Path

from tools.check_imports import problems

ROOT = Path(__file__).resolve().parents[1]


def test_the_project_has_no_import_circle_and_keeps_its_layers() -> None:
    assert problems([ROOT / "wsr_gtsam", ROOT / "drivers"]) == []


def test_a_circle_through_a_lazy_import_and_a_layer_break_are_reported(tmp_path: Path) -> None:
    pkg = tmp_path / "wsr_gtsam"
    (pkg / "core").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "core" / "__init__.py").write_text("")
    (pkg / "config.py").write_text("")
    (pkg / "core" / "a.py").write_text("from wsr_gtsam.core import b\nimport wsr_gtsam.config\n")
    (pkg / "core" / "b.py").write_text("def f():\n    from wsr_gtsam.core.a import x\n")
    (pkg / "core" / "c.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from wsr_gtsam.core import a\n"
    )
    found = problems([pkg])
    assert "import circle: wsr_gtsam.core.a → wsr_gtsam.core.b → wsr_gtsam.core.a" in found
    assert any("core.a imports wsr_gtsam.config" in p for p in found)
    assert not any("core.c" in p for p in found)  # type-only imports load nothing
