"""The body of ``wsr simulate``: options → a simulation config → an MCAP log (no printing)."""

from __future__ import annotations

import logging
from pathlib import Path

from wsr_gtsam.errors import ConfigError
from wsr_gtsam.sim.simulate import SimConfig, sim_config_from_options, simulate, write_simulation
from wsr_gtsam.sim.worlds import world_config

log = logging.getLogger(__name__)


def simulate_config(
    *,
    world: str = "default",
    seed: int = 0,
    window: str | None = None,
    polygon: str | None = None,
    laps: int = 3,
    direction: str = "ccw",
    noise: str = "paper",
    scene: str = "lab",
    resolution_deg: float | None = None,
) -> SimConfig:
    """The simulation ``wsr simulate`` runs for these options.

    ``world="random"`` draws the window, drive, frame profile, scanner and
    returns of world ``seed`` of the family in ``wsr_gtsam.sim.worlds``; the
    shape and scanner options must then be left out.
    """
    if world == "random":
        if window is not None or polygon is not None or resolution_deg is not None:
            raise ConfigError(
                "--world random draws the window and the scanner from the seed; "
                "leave out --window, --polygon and --resolution"
            )
        return world_config(seed)
    if world != "default":
        raise ConfigError(f"--world: expected default or random, got {world!r}")
    return sim_config_from_options(
        window=window,
        polygon=polygon,
        laps=laps,
        direction=direction,
        noise=noise,
        scene=scene,
        scan_resolution_deg=resolution_deg,
    )


def simulate_command(out: Path, config: SimConfig, *, seed: int = 0) -> Path:
    """Simulate ``config`` with ``seed`` and write the log ``out``; return its path."""
    sim = simulate(config, seed=seed)
    path = write_simulation(sim, out)
    log.info("wrote %s: %.1f s, %d records", path, sim.duration_s, len(sim.records))
    return path
