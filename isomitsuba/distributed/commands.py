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


def add_render_options(render):
    """``--cluster`` and ``--bricks`` (plus ``--level`` / ``--memory`` for Zarr) on the
    ``render`` subcommand."""
    g = render.add_argument_group("distributed (Dask)")
    g.add_argument("--bricks", metavar="X,Y,Z",
                   help="split each iso-surface's volume into X x Y x Z bricks traced on "
                        "the cluster, hits composited here (one sensor, one pass)")
    g.add_argument("--cluster", default=None, help=CLUSTER_HELP + " (with --bricks)")
    add_zarr_options(g, " (with --bricks)")


def add_zarr_options(parser, when=""):
    """``--level`` and ``--memory``: which pyramid level of a Zarr / OME-Zarr store."""
    parser.add_argument("--level", type=int, default=None,
                        help=f"Zarr / OME-Zarr pyramid level{when} (default 0, the finest)")
    parser.add_argument("--memory", default=None, metavar="BYTES",
                        help=f"the finest Zarr level whose float32 samples fit in BYTES, "
                             f"e.g. 2GiB{when}")


def zarr_options(args) -> dict:
    """``--level`` / ``--memory`` as reader options (only those given)."""
    out = {"level": args.level, "memory": _bytes(args.memory)}
    return {k: v for k, v in out.items() if v is not None}


def _bytes(text):
    if text is None:
        return None
    from dask.utils import parse_bytes
    try:
        return parse_bytes(text)
    except (ValueError, TypeError):
        raise ParameterError(f"--memory expects a size such as 2GiB or 500MB, got "
                             f"{text!r}") from None


def run_render_bricks(args, params: dict, out_exr: Path) -> int:
    """``render --bricks``: one sensor, composited on this client, written whole."""
    import time

    from ..cli import wrote_image
    from .composite import render_bricks
    from .sweep import _write_whole, as_record

    if args.passes != 1:
        raise ParameterError("--passes does not combine with --bricks (one pass per frame)")
    try:
        sensor = int(args.sensor)
    except ValueError:
        raise ParameterError(f"--bricks renders one sensor: -s expects one index, got "
                             f"{args.sensor!r}") from None
    t0 = time.perf_counter()
    bitmap = render_bricks(args.scene, args.bricks, sensor=sensor, cluster=args.cluster,
                           level=args.level, memory=_bytes(args.memory),
                           variant=args.variant, **params)
    seconds = time.perf_counter() - t0
    _write_whole(as_record(bitmap), out_exr)
    print(f"isomitsuba: rendered {args.scene} in {args.bricks} bricks in {seconds:.2f} s "
          f"(cluster start, brick reads and JIT compilation included)")
    print(wrote_image(out_exr, out_exr.with_suffix(".png")))
    return 0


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
