"""The bundled recordings: what each is and how to remake it.

``python -m wsr_gtsam.sim.recordings [DIR]`` rewrites every file into DIR
(default ``recordings``); ``tests/test_recordings.py`` checks that the bundled
files still match what these options produce.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from wsr_gtsam.sim.cli import simulate_command, simulate_config


@dataclass(frozen=True)
class Recording:
    """One bundled log and the ``wsr simulate`` options that make it."""

    name: str
    seed: int
    window: str | None
    polygon: str | None
    laps: int
    direction: str
    noise: str
    scene: str
    resolution_deg: float
    what: str

    def command(self) -> str:
        """The equivalent ``wsr simulate`` command line."""
        shape = f"--window {self.window}" if self.window else f'--polygon "{self.polygon}"'
        return (
            f"wsr simulate recordings/{self.name} --seed {self.seed} {shape} --laps {self.laps} "
            f"--direction {self.direction} --noise {self.noise} --scene {self.scene} "
            f"--resolution {self.resolution_deg:g}"
        )

    def make(self, directory: Path) -> Path:
        """Write this recording into ``directory``."""
        config = simulate_config(
            window=self.window,
            polygon=self.polygon,
            laps=self.laps,
            direction=self.direction,
            noise=self.noise,
            scene=self.scene,
            resolution_deg=self.resolution_deg,
        )
        return simulate_command(directory / self.name, config, seed=self.seed)


RECORDINGS: tuple[Recording, ...] = (
    Recording(
        "paper_900x1800.mcap",
        0,
        "0.9x1.8",
        None,
        3,
        "ccw",
        "paper",
        "lab",
        0.9,
        "the paper's setup: 0.9 × 1.8 m window on the lab floor, three laps ccw",
    ),
    Recording(
        "lshape_paper.mcap",
        1,
        None,
        "0,0;1.2,0;1.2,0.8;0.6,0.8;0.6,1.5;0,1.5",
        2,
        "ccw",
        "paper",
        "lab",
        0.9,
        "L-shaped window (one reflex corner), two laps ccw",
    ),
    Recording(
        "facade_1200x2000_1lap.mcap",
        2,
        "1.2x2.0",
        None,
        1,
        "cw",
        "paper",
        "facade",
        0.9,
        "larger 1.2 × 2.0 m window on a vertical façade, one lap cw",
    ),
)


def main(argv: list[str] | None = None) -> int:
    """Write every bundled recording (into argv[0] or ``recordings``)."""
    args = sys.argv[1:] if argv is None else argv
    directory = Path(args[0] if args else "recordings")
    directory.mkdir(parents=True, exist_ok=True)
    for rec in RECORDINGS:
        path = rec.make(directory)
        sys.stdout.write(f"{path}  ({path.stat().st_size / 1e6:.2f} MB)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
