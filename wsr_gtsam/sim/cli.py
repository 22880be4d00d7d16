"""``wsr simulate``: a Typer app the main CLI can mount (or call ``simulate_command``)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer

from wsr_gtsam.errors import ConfigError
from wsr_gtsam.sim.simulate import sim_config_from_options, simulate, write_simulation
from wsr_gtsam.sim.worlds import world_config

log = logging.getLogger(__name__)

app = typer.Typer(help="Simulate the window-scanning robot and write an MCAP log.")


def simulate_command(
    out: Path,
    *,
    seed: int = 0,
    window: str | None = None,
    polygon: str | None = None,
    laps: int = 3,
    direction: str = "ccw",
    noise: str = "paper",
    scene: str = "lab",
    resolution_deg: float | None = None,
    world: str = "default",
) -> Path:
    """The body of ``wsr simulate``: build the config, simulate, write ``out``.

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
        cfg = world_config(seed)
    elif world == "default":
        cfg = sim_config_from_options(
            window=window,
            polygon=polygon,
            laps=laps,
            direction=direction,
            noise=noise,
            scene=scene,
            scan_resolution_deg=resolution_deg,
        )
    else:
        raise ConfigError(f"--world: expected default or random, got {world!r}")
    sim = simulate(cfg, seed=seed)
    path = write_simulation(sim, out)
    log.info("wrote %s: %.1f s, %d records", path, sim.duration_s, len(sim.records))
    return path


@app.command("simulate")
def simulate_cli(
    out: Annotated[Path, typer.Argument(help="output .mcap file")],
    seed: Annotated[int, typer.Option(help="random seed (same seed, same log)")] = 0,
    window: Annotated[
        str | None, typer.Option(help="rectangle WIDTHxHEIGHT in m, e.g. 0.9x1.8")
    ] = None,
    polygon: Annotated[
        str | None, typer.Option(help="inner frame outline 'x,y;x,y;...' in m")
    ] = None,
    laps: Annotated[int, typer.Option(min=1)] = 3,
    direction: Annotated[str, typer.Option(help="ccw or cw")] = "ccw",
    noise: Annotated[str, typer.Option(help="ideal, paper or harsh")] = "paper",
    scene: Annotated[str, typer.Option(help="lab or facade")] = "lab",
    resolution: Annotated[
        float | None, typer.Option(help="scan resolution (deg), 0.45 if not given")
    ] = None,
    world: Annotated[
        str, typer.Option(help="default, or random: world SEED of the seeded family")
    ] = "default",
) -> None:
    """Simulate laps along a window frame and write OUT as MCAP."""
    path = simulate_command(
        out,
        seed=seed,
        window=window,
        polygon=polygon,
        laps=laps,
        direction=direction,
        noise=noise,
        scene=scene,
        resolution_deg=resolution,
        world=world,
    )
    typer.echo(str(path))
