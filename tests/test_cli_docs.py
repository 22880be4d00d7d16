"""``--help`` and the README are one truth: every option of every command is in both."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import typer

from wsr_gtsam.cli import app

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
GROUP: Any = typer.main.get_command(app)  # a click-style group (typer may vendor click)
COMMANDS = sorted(GROUP.commands)


def readme_commands() -> dict[str, set[str]]:
    """Command → options of the README's ``## Commands`` block (continuation lines included)."""
    block = README.split("## Commands", 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    found: dict[str, set[str]] = {}
    current = ""
    for line in block.splitlines():
        m = re.match(r"wsr (\w+)", line)
        if m and m.group(1) in GROUP.commands:
            current = m.group(1)
        elif line.startswith("wsr "):
            current = ""  # the global options line
        found.setdefault(current, set()).update(re.findall(r"(?<![\w-])(--?[a-z][\w-]*)", line))
    return found


def options(cmd: Any) -> set[str]:
    names = set()
    for p in cmd.params:
        if p.param_type_name == "option":
            names.update(o for o in (*p.opts, *p.secondary_opts) if o != "--help")
    return names


def help_of(*args: str) -> str:
    from typer.testing import CliRunner

    res = CliRunner().invoke(app, [*args, "--help"])
    assert res.exit_code == 0, res.output
    return res.output


@pytest.mark.parametrize("name", COMMANDS)
def test_every_option_is_in_help_and_in_the_readme(name: str) -> None:
    cmd = GROUP.commands[name]
    documented = readme_commands().get(name, set())
    text = help_of(name)
    for opt in options(cmd):
        assert re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", text), (name, opt)
        assert opt in documented, f"README's Commands block lacks `wsr {name} {opt}`"
    # and the README shows nothing the command does not take
    assert documented <= options(cmd), (name, documented - options(cmd))


def test_every_option_has_a_description() -> None:
    for name in COMMANDS:
        for p in GROUP.commands[name].params:
            if p.param_type_name == "option":
                assert p.help, (name, p.opts)


def test_global_options_are_in_both() -> None:
    documented = readme_commands()[""]
    text = help_of()
    for opt in options(GROUP):
        assert opt in text and opt in documented, opt


def test_the_readme_stands_on_its_own() -> None:
    assert "DESIGN" not in README  # the design is docs/design.md, inside the repository
    for name in (
        "live_stats.json",
        "/wsr/frame_dots",
        "/wsr/path",
        "/wsr/window_graph/path",
        "heading_rms_rad",
    ):
        assert name in README, name


def test_the_readme_config_example_shows_the_defaults() -> None:
    from wsr_gtsam.config import default_config

    shown = re.search(r'"gyro_bias_segment_s": ([\d.]+)', README)
    assert shown is not None
    assert float(shown.group(1)) == default_config().window.bias_segment_s


def test_help_starts_without_the_heavy_libraries() -> None:
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from typer.testing import CliRunner\n"
        "from wsr_gtsam.cli import app\n"
        "for args in (['--help'], ['optimize', '--help'], ['record', '--help']):\n"
        "    assert CliRunner().invoke(app, args).exit_code == 0\n"
        "heavy = ('gtsam', 'rerun', 'matplotlib', 'drivers', 'scipy', 'mcap')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout
