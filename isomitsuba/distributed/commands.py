"""The command line of distributed rendering: ``isomitsuba sweep`` and the ``--cluster``
/ ``--bricks`` options of ``isomitsuba render`` (wired into :mod:`isomitsuba.cli`).

``sweep SCENE.xml -o 'out/frame_{i}.exr' [-D key=start:stop:step ...] [-s 0,2|all]
[--orbit N] [--cluster local|local:N|tcp://host:port] [--force]``
    Render the product of the ``-D`` ranges, sensors and orbit angles, one Dask task
    per frame (:mod:`.sweep`); frames already on disk are skipped unless ``--force``.

``render SCENE.xml -o OUT.exr --bricks X,Y,Z [--cluster ...]``
    Render one frame data-parallel: the scene's iso-surface volume split into X x Y x Z
    bricks, each ray cast on a worker, hits composited on the client (:mod:`.bricks`).
"""

from __future__ import annotations

import argparse
import xml.etree.ElementTree as ET
from pathlib import Path

from ..errors import ParameterError

CLUSTER_HELP = ("Dask cluster: 'local' (one worker process per core, the default), "
                "'local:N', or a scheduler address such as tcp://host:8786")


def _sensor_count(scene_path) -> int:
    """Sensors declared at the top level of an XML scene."""
    try:
        return sum(1 for el in ET.parse(scene_path).getroot() if el.tag == "sensor")
    except (ET.ParseError, OSError) as e:
        raise ParameterError(f"{scene_path}: cannot read the scene: {e}") from None


def _axis(text: str) -> tuple[float, float, float]:
    try:
        axis = tuple(float(v) for v in text.split(","))
    except ValueError:
        axis = ()
    if len(axis) != 3 or not any(axis):
        raise ParameterError(f"--orbit-axis expects X,Y,Z (not all zero), got {text!r}")
    return axis


def add_sweep(sub, default_variant: str):
    """The ``sweep`` subcommand's parser."""
    p = sub.add_parser("sweep", help="render many frames of a scene on a Dask cluster",
                       description="Render the product of -D ranges, sensors and orbit "
                                   "angles of a scene, one Dask task per frame.")
    p.add_argument("scene", help="Mitsuba 3 XML scene file")
    p.add_argument("-o", "--output", required=True, metavar="PATTERN.exr",
                   help="output pattern, formatted per frame with {i}, {sensor}, {angle} "
                        "and each swept parameter, e.g. out/frame_{i:03d}.exr")
    p.add_argument("-m", "--variant", default=default_variant,
                   help=f"Mitsuba variant (default: {default_variant})")
    p.add_argument("-D", dest="define", action="append", metavar="KEY=VALUE",
                   help="scene parameter $KEY: a value, start:stop:step (stop included) "
                        "or, repeated, a list of values (repeatable)")
    p.add_argument("-s", "--sensor", default="0", metavar="INDEX[,INDEX...]|all",
                   help="sensor(s) to render (default 0)")
    p.add_argument("--spp", type=int, metavar="N", help="same as -D spp=N")
    p.add_argument("--orbit", type=int, metavar="N",
                   help="turntable: N angles 360k/N about --orbit-axis through the "
                        "scene's centre")
    p.add_argument("--orbit-axis", default="0,0,1", metavar="X,Y,Z",
                   help="turntable axis in world space (default 0,0,1)")
    p.add_argument("--cluster", default="local", help=CLUSTER_HELP)
    p.add_argument("--force", action="store_true",
                   help="render frames whose EXR already exists (default: skip them)")
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help=argparse.SUPPRESS)
    p.set_defaults(func=run_sweep)
    return p


def run_sweep(args) -> int:
    from ..cli import _parse_sensors
    from .sweep import sweep

    scene = Path(args.scene)
    if not scene.is_file():
        raise ParameterError(f"scene file not found: {scene}")
    if args.spp is not None and args.spp < 1:
        raise ParameterError(f"--spp must be at least 1, got {args.spp}")
    defines = list(args.define or []) + ([f"spp={args.spp}"] if args.spp else [])
    sensors = _parse_sensors(args.sensor, _sensor_count(scene), scene)
    sweep(scene, args.output, defines, sensors=sensors, orbit=args.orbit,
          axis=_axis(args.orbit_axis), cluster=args.cluster, variant=args.variant,
          force=args.force)
    return 0
