"""``isomitsuba``: command-line front end.

Subcommands:

``render scene.xml -o out.exr [-m VARIANT] [-D key=value ...] [--spp N] [-s SENSORS]
[--passes K]``
    Load a Mitsuba XML scene with the given parameters (``-D iso=40`` sets the scene's
    ``$iso``; ``--spp N`` is ``-D spp=N``), render it, write the EXR and an sRGB 8-bit
    PNG preview beside it (same stem), and report load and first-render times.
    ``-s 0,2`` or ``-s all`` renders several sensors to ``out_0.exr``, ``out_2.exr``.
    ``--passes K`` splits each sensor's N samples per pixel into K passes with seeds
    0..K-1 (the first ``N mod K`` passes take one sample more) and writes their mean
    weighted by samples; on a terminal, a progress line on stderr shows the pass,
    elapsed time and ETA.

``render VOLUME -o out.exr [--iso V] [--view VIEW] [--size N] [--save-scene S.xml]``
    A volume file (any readable format) instead of a scene: a scene is built around it
    (``isomitsuba.autoscene.volume_scene``: camera framing the iso-surface, a light
    rig); ``--save-scene`` writes its XML, which renders the same image bit for bit.

``info VOLUME [--channel N] [--dims X,Y,Z] [--dtype T] [--byteorder B] [--spacing S]``
    Dimensions, geometry (origin, affine, orientation code, bounds), value range and a
    text histogram of a volume file, with suggested iso-values and how each was found.
    The reader options are the isosurface shape's parameters of the same names.

``sweep scene.xml -o 'out/frame_{i}.exr' [-D key=start:stop:step ...] [--orbit N]
[--cluster SPEC] [--force]``
    Many frames on a Dask cluster; ``render ... --bricks X,Y,Z [--cluster SPEC]`` renders
    one frame data-parallel: see :mod:`isomitsuba.distributed.commands`.

``view VOLUME|SCENE.xml [--iso V] [--port P] [--no-browser] [--max-spp N]``
    Explore the iso-surfaces in a browser: a local server (127.0.0.1) renders on the
    CPU and prints its URL (``isomitsuba.viewer``, ``docs/viewer.md``).

Bad input (missing files, bad parameters, scene errors) prints one
``isomitsuba: error: ...`` message on stderr and exits with status 2; ``--debug``
shows the full traceback instead.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from .progress import Progress

PROG = "isomitsuba"
DEFAULT_VARIANT = "llvm_ad_rgb"
EXIT_USAGE = 2
HIST_BINS = 16        # bins of the printed histogram
BAR_WIDTH = 40        # characters of the longest histogram bar
SHOW_SUGGESTIONS = 15  # suggested iso-values printed at most (label maps have more)


class CLIError(ValueError):
    """Bad input detected by the command line itself (a ValueError, so that it reads as
    bad input also where this module runs as ``__main__`` and is imported again)."""


# ------------------------------------------------------------------ errors
def _clean_message(message) -> str:
    """One readable line from an exception message.

    Mitsuba's loader tags messages with their source (``[parser.cpp:1718]``) and wraps
    exceptions raised by Python plugins in a message holding the whole traceback; keep
    the scene location and the exception's own text.
    """
    message = re.sub(r"\[[\w.]+(:\d+)?\]\s*|\[Errno \d+\]\s*", "", str(message)).strip()
    message = re.sub(r"^At ", "", message)
    if "Traceback (most recent call last):" in message:
        head, _, tail = message.partition("Traceback (most recent call last):")
        # The exception text: the first line after the frames that is not indented
        lines = tail.strip("\n").splitlines()
        start = next((i for i, line in enumerate(lines)
                      if line and not line[0].isspace()), len(lines) - 1)
        exc = re.sub(r"^\w+(Error|Exception): ", "", "\n".join(lines[start:]))
        # "... failed to instantiate shape plugin of type "isosurface": " -> "isosurface: "
        plugin = re.search(r'failed to instantiate \w+ plugin of type "(\w+)":\s*$', head)
        if plugin:
            head = head[:plugin.start()]
            if not exc.startswith(plugin.group(1) + ":"):
                head += plugin.group(1) + ":"
        message = f"{head.strip()} {exc}".strip()
    unused = re.match(r"Found unused parameters:\s*(.*)", message, re.S)
    if unused:
        names = re.findall(r"\$(\S+)", unused.group(1))
        message = (f"parameters not used by the scene: {', '.join(names)} "
                   f"(-D KEY=VALUE sets $KEY; the scene must reference it)")
    # Whatever is left on several lines, on one
    return "; ".join(line.strip() for line in message.splitlines() if line.strip())


# Exceptions that mean "the input was refused" rather than "isomitsuba has a bug"
# (Mitsuba reports every scene error, plugin errors included, as a RuntimeError)
USER_ERRORS = (CLIError, OSError, ValueError, RuntimeError, ImportError)


# ------------------------------------------------------------------ render
def _parse_defines(defines, spp) -> dict[str, str]:
    """``-D key=value`` pairs (and ``--spp``) as the keyword arguments of ``mi.load_file``."""
    params = {}
    for item in defines or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not re.fullmatch(r"[A-Za-z_]\w*", key):
            raise CLIError(f"-D expects key=value with a name for key, got {item!r}")
        params[key] = value
    if spp is not None:
        if spp < 1:
            raise CLIError(f"--spp must be at least 1, got {spp}")
        params["spp"] = str(spp)
    return params


def _parse_sensors(text: str, count: int, scene_path) -> list[int]:
    """Sensor indices from ``-s``: ``"1"``, ``"0,2"`` or ``"all"``, in the order given."""
    if text.strip() == "all":
        return list(range(count))
    try:
        indices = [int(v) for v in text.split(",")]
    except ValueError:
        raise CLIError(f"-s expects a sensor index, indices separated by commas or 'all', "
                       f"got {text!r}") from None
    for i in indices:
        if not 0 <= i < count:
            raise CLIError(f"{scene_path}: sensor index {i} out of range: the scene "
                           f"has {count} sensor(s), 0..{count - 1}")
        if indices.count(i) > 1:
            raise CLIError(f"-s lists sensor {i} twice")
    return indices


def split_samples(spp: int, passes: int) -> list[int]:
    """Samples per pixel of each pass: ``spp`` split as evenly as possible, the passes
    with one sample more first (10 in 4 passes: 3, 3, 2, 2)."""
    q, r = divmod(spp, passes)
    return [q + 1] * r + [q] * (passes - r)


def _render_passes(scene, sensor, shares, progress, what):
    """Render ``sensor`` once per entry of ``shares`` (its samples per pixel; pass i with
    seed i) and return the film's bitmap averaged over the passes, weighted by samples,
    and the samples per pixel taken in all.

    Each pass's film is normalised by its own filter weights, so weighting by samples is
    exact for a box filter and exact in expectation for wider ones. The weights are the
    counts the sampler really took (a ``stratified`` sampler rounds to a square)."""
    import drjit as dr
    import mitsuba as mi

    total, samples = None, 0
    for i, spp in enumerate(shares):
        progress.start(f"{what}pass {i + 1}/{len(shares)}")
        dr.eval(mi.render(scene, sensor=sensor, seed=i, spp=spp))
        dr.sync_thread()
        progress.finish()
        # The film's bitmap keeps the channel names (AOVs of isoaov: "dd.T", "nn.X", ...)
        bitmap = sensor.film().bitmap()
        n = sensor.sampler().sample_count()
        image = np.array(bitmap, dtype=np.float64) * n
        total = image if total is None else total + image
        samples += n
    # One pass gives back exactly its own image: float64 (a n) / n == a
    names = [bitmap.struct_()[c].name for c in range(bitmap.channel_count())]
    mean = mi.Bitmap((total / samples).astype(np.float32), bitmap.pixel_format(), names)
    return mean, samples


def _write(bitmap, out_exr: Path, out_png: Path):
    """The EXR as is, and an sRGB 8-bit preview of its RGB channels."""
    import mitsuba as mi

    out_exr.parent.mkdir(parents=True, exist_ok=True)
    bitmap.write(str(out_exr))
    rgb = bitmap.split()[0][1] if len(bitmap.split()) > 1 else bitmap
    rgb.convert(pixel_format=mi.Bitmap.PixelFormat.RGB, component_format=mi.Struct.Type.UInt8,
                srgb_gamma=True).write(str(out_png))


# Reader options: CLI flag name = read_volume / isosurface parameter name
READER_FLAGS = ("channel", "dims", "dtype", "byteorder", "spacing", "origin", "nan", "cap")
# Options of `render VOLUME` that an XML scene sets itself
VOLUME_FLAGS = ("iso", "view", "size", "save_scene", "integrator", "method", "normals",
                "traversal") + READER_FLAGS


def cli_spelling(message: str) -> str:
    """A reader's message with its options spelled as CLI flags (``channel=0..19`` ->
    ``--channel 0..19``): the readers name options as Python / XML spell them."""
    names = "|".join(READER_FLAGS)
    message = re.sub(r"^(?:isosurface: )?(" + names + r") ", r"--\1 ", message)
    return re.sub(r"\b(" + names + r")=", r"--\1 ", message)


def _reader_options(args) -> dict:
    """The reader options given on the command line, as isosurface parameters."""
    return {name: getattr(args, name) for name in READER_FLAGS
            if getattr(args, name, None) is not None and getattr(args, name) is not False}


def _is_scene(path: Path) -> bool:
    return path.suffix.lower() == ".xml"


def _load_volume_scene(args, params):
    """``render VOLUME``: the scene of :func:`isomitsuba.autoscene.volume_scene`
    (and its XML with ``--save-scene``)."""
    import mitsuba as mi

    from .autoscene import volume_scene
    from .scenexml import to_xml
    if args.define:
        raise CLIError("-D sets parameters of an XML scene; for a volume file use the "
                       "options (--iso, --view, --size, --spp, --method, ...)")
    scene_dict = volume_scene(
        args.scene, iso=args.iso, view=args.view, size=args.size,
        spp=args.spp if args.spp is not None else 4, integrator=args.integrator,
        method=args.method, normals=args.normals, traversal=args.traversal,
        **_reader_options(args))
    iso = scene_dict["volume"]["iso"]
    print(f"{PROG}: {args.scene}: iso {iso:g}, view {args.view}")
    if args.save_scene:
        save = Path(args.save_scene)
        save.parent.mkdir(parents=True, exist_ok=True)
        save.write_text(to_xml(scene_dict))
        print(f"{PROG}: wrote {save} (renders the same image: {PROG} render {save} -o ...)")
    return mi.load_dict(scene_dict)


def _render(args) -> int:
    scene_path = Path(args.scene)
    volume_mode = not _is_scene(scene_path)
    if not volume_mode:
        given = [f"--{name.replace('_', '-')}" for name in VOLUME_FLAGS
                 if getattr(args, name) not in (None, False, DEFAULTS.get(name))]
        if given:
            raise CLIError(f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to "
                           f"a volume file, not to an XML scene (set scene parameters "
                           f"with -D KEY=VALUE)")
        if not scene_path.is_file():
            raise CLIError(f"scene file not found: {scene_path}")
    out_exr = Path(args.output)
    if out_exr.suffix.lower() != ".exr":
        raise CLIError(f"output must be an .exr file, got {out_exr}")
    if args.passes < 1:
        raise CLIError(f"--passes must be at least 1, got {args.passes}")
    if args.save_scene and not str(args.save_scene).lower().endswith(".xml"):
        raise CLIError(f"--save-scene must name an .xml file, got {args.save_scene}")
    params = {} if volume_mode else _parse_defines(args.define, args.spp)
    if volume_mode and args.spp is not None and args.spp < 1:
        raise CLIError(f"--spp must be at least 1, got {args.spp}")
    if args.bricks is None and (args.level is not None or args.memory is not None):
        raise CLIError("--level / --memory pick a Zarr level for --bricks renders (the "
                       "isosurface shape reads level 0)")
    if args.bricks is not None or args.cluster is not None:   # data-parallel, on Dask
        from .distributed.commands import run_render_bricks
        if args.bricks is None:
            raise CLIError("--cluster renders with --bricks X,Y,Z (sweeps: isomitsuba sweep)")
        if volume_mode:
            raise CLIError("--bricks renders an XML scene: write one for this volume with "
                           "--save-scene S.xml, then render S.xml --bricks X,Y,Z")
        return run_render_bricks(args, params, out_exr)

    import mitsuba as mi

    import isomitsuba
    if not hasattr(isomitsuba, "set_variant"):   # a stale editable install, made before
        raise CLIError(                          # isomitsuba/__init__.py existed
            f"isomitsuba imports as a bare namespace package from {list(isomitsuba.__path__)}"
            f", so its plugins are not registered; reinstall it: BOOTSTRAP_FORCE=1 make setup")
    isomitsuba.set_variant(args.variant)

    # ---------------- Load
    t0 = time.perf_counter()
    try:
        scene = (_load_volume_scene(args, params) if volume_mode
                 else mi.load_file(str(scene_path), **params))
    except (OSError, ValueError) as e:
        if not volume_mode:
            raise
        raise CLIError(cli_spelling(str(e))) from e
    t_load = time.perf_counter() - t0

    # ---------------- Check the sensors and passes before rendering any
    sensors = scene.sensors()
    indices = _parse_sensors(args.sensor, len(sensors), scene_path)
    # Read before any render: rendering sets the sampler's count, and sensors with equal
    # sampler descriptions share one sampler
    spps = {i: sensors[i].sampler().sample_count() for i in indices}
    for i, spp in spps.items():
        if args.passes > spp:
            raise CLIError(f"--passes {args.passes} is more than the {spp} samples per pixel "
                           f"of sensor {i}: each pass takes at least one sample (raise "
                           f"--spp or lower --passes)")
    print(f"{PROG}: loaded {scene_path} in {t_load:.2f} s ({args.variant})")

    # ---------------- Render and write each sensor (the first render includes JIT
    # compilation); several sensors go to OUT_<index>.exr
    progress = Progress(len(indices) * args.passes, prefix=f"{PROG}: ")
    try:
        for k, i in enumerate(indices):
            sensor = sensors[i]
            exr = out_exr if len(indices) == 1 else out_exr.with_stem(f"{out_exr.stem}_{i}")
            png = exr.with_suffix(".png")
            what = f"sensor {i} ({k + 1}/{len(indices)}), " if len(indices) > 1 else ""
            shares = split_samples(spps[i], args.passes)

            t0 = time.perf_counter()
            bitmap, spp = _render_passes(scene, sensor, shares, progress, what)
            t_render = time.perf_counter() - t0
            _write(bitmap, exr, png)

            progress.clear()
            width, height = sensor.film().size()
            label = f"sensor {i}: " if len(indices) > 1 else ""
            passes = f" in {args.passes} passes" if args.passes > 1 else ""
            note = ("first render: includes JIT compilation, or loading from Dr.Jit's kernel "
                    "cache" if k == 0 else "")
            print(f"{PROG}: {label}rendered {width}x{height} at {spp} spp{passes} in "
                  f"{t_render:.2f} s" + (f" ({note})" if note else ""))
            print(wrote_image(exr, png))
    finally:                        # an error or ^C leaves no half-written line
        progress.clear()
    return 0


def wrote_image(exr, png) -> str:
    """The line that says where an image went (the EXR and its PNG preview)."""
    return f"{PROG}: wrote {exr} (linear float EXR) and {png} (sRGB 8-bit preview)"


# ------------------------------------------------------------------ info
def _print_geometry(volume) -> None:
    """Origin, axes (the grid -> object affine), orientation code and bounds."""
    m = volume.grid_to_object()
    frame = ("RAS+ mm (x right, y anterior, z superior)" if volume.frame == "RAS"
             else "the file's own units (no anatomical frame)")
    print(f"  frame       {frame}")
    print("  origin      " + ", ".join(f"{v:g}" for v in m[:3, 3])
          + " (node 0, 0, 0)")
    print("  affine      grid (i, j, k) -> world; columns: steps along X, Y, Z; last: origin")
    for row in m[:3]:
        print("              [" + "  ".join(f"{v:10.5g}" for v in row) + "]")
    if volume.orientation is not None:
        print(f"  orientation {volume.orientation} (the direction grid X, Y, Z point to)")
    lo, hi = volume.bounds()
    print("  bounds      " + " .. ".join(", ".join(f"{v:g}" for v in corner)
                                          for corner in (lo, hi)) + " (world X, Y, Z)")


def _info(args) -> int:
    from .data import resolve_data_file
    from .isovalues import OTSU_BINS, suggest
    from .distributed.commands import zarr_options
    from .volume.params import load_volume
    from .volume.volume import NonFiniteError

    path = Path(args.volume)
    props = {"filename": str(path if path.exists() or ":" in str(path)
                             else resolve_data_file(str(path))), **_reader_options(args),
             **zarr_options(args)}
    refused = 0                 # NaN / inf samples, without --nan: counted, shown as min
    try:
        try:
            volume = load_volume(props)
        except NonFiniteError as e:
            refused = e.count
            volume = load_volume({**props, "nan": "min"})
    except ValueError as e:
        raise CLIError(cli_spelling(str(e))) from e
    data = volume.data
    lo, hi = volume.value_range
    nx, ny, nz = volume.shape_xyz
    sx, sy, sz = volume.spacing

    print(f"{path}:")
    print(f"  dimensions  {nx} x {ny} x {nz} nodes (X x Y x Z), {data.size} samples, "
          f"node-centred")
    print(f"  spacing     {sx:g}, {sy:g}, {sz:g} (X, Y, Z); extent "
          + " x ".join(f"{e:g}" for e in volume.extent))
    _print_geometry(volume)
    replaced = (f"{refused} NaN/inf, counted below as the minimum finite sample "
                f"{volume.nan:g}: render with --nan VALUE (or --nan min)" if refused else
                f"{volume.nonfinite} NaN/inf read as {volume.nan:g} (--nan)"
                if volume.nonfinite else "no NaN/inf")
    print(f"  samples     {volume.source_dtype} as read (float32 here); {replaced}"
          + ("; capped: padded by one node of the minimum (--cap)" if args.cap else ""))
    print(f"  values      min {lo:g}, max {hi:g}, mean {data.mean():g}")
    if lo == hi:
        print("  constant volume: no iso-surface")
        return 0

    # ---------------- Text histogram
    counts, edges = np.histogram(data, bins=HIST_BINS, range=(lo, hi))
    print(f"  histogram   ({HIST_BINS} bins; bar length ~ log10(count))")
    top = np.log10(counts.max() + 1)
    for count, a, b in zip(counts, edges[:-1], edges[1:]):
        bar = "#" * int(round(BAR_WIDTH * np.log10(count + 1) / top))
        print(f"    {a:10.4g} .. {b:<10.4g} {count:>10d} {100 * count / data.size:5.1f}%  {bar}")

    # ---------------- Suggested iso-values
    print(f"  suggested iso-values (the first is what `render VOLUME` uses without --iso; "
          f"thresholds of a {OTSU_BINS}-bin histogram, moved midway between the samples "
          f"around them):")
    suggestions = suggest(data)
    for s in suggestions[:SHOW_SUGGESTIONS]:
        print(f"    {s.value:<10.6g} {s.how}")
    if len(suggestions) > SHOW_SUGGESTIONS:
        print(f"    ... and {len(suggestions) - SHOW_SUGGESTIONS} more midpoints between "
              f"levels, up to {suggestions[-1].value:g}")
    print(f"  These are statistics of the values, not of the anatomy: check by rendering, "
          f"e.g. {PROG} render {path} --iso VALUE -o out.exr")
    return 0


# ------------------------------------------------------------------ view
def _view(args) -> int:
    import isomitsuba
    isomitsuba.set_variant(args.variant)        # the viewer's modules need a variant
    try:
        from .viewer.server import main as serve
    except ImportError as e:
        raise CLIError(f"the viewer needs its extra: pip install 'isomitsuba[viewer]' ({e})")
    return serve(args.source, iso=args.iso, port=args.port, open_browser=not args.no_browser,
                 max_spp=args.max_spp, variant=args.variant)


# ------------------------------------------------------------------ main
def _add_reader_options(parser) -> None:
    """The reader options, shared by ``render VOLUME`` and ``info`` (same names as the
    isosurface shape's parameters and ``read_volume``'s options)."""
    group = parser.add_argument_group(
        "reading the volume", "how to read files that do not say (docs/volumes.md)")
    group.add_argument("--channel", type=int, metavar="N",
                       help="NRRD / NIfTI files with several channels: the one to read")
    group.add_argument("--dims", metavar="X,Y,Z",
                       help="raw files: samples along X, Y, Z (when the name does not say)")
    group.add_argument("--dtype", metavar="NAME",
                       help="raw files: sample type (uint8, int16, float32, ...)")
    group.add_argument("--byteorder", metavar="ORDER",
                       help="raw files: little (default) or big")
    group.add_argument("--spacing", metavar="S|X,Y,Z",
                       help="node spacing, replacing the file's (the axes keep their "
                            "directions)")
    group.add_argument("--origin", metavar="X,Y,Z",
                       help="position of node (0, 0, 0), replacing the file's")
    group.add_argument("--nan", metavar="VALUE|min",
                       help="read NaN / inf samples as VALUE (e.g. the background; min: "
                            "the smallest finite sample); default: refused (info counts "
                            "them)")
    group.add_argument("--cap", action="store_true",
                       help="close surfaces at the grid boundary (pad one node of the "
                            "data minimum)")


# Defaults of the volume options (an XML scene refuses them only when changed)
DEFAULTS = {"view": "iso", "size": 512, "integrator": "isodirect"}


def _parser() -> argparse.ArgumentParser:
    from .autoscene import INTEGRATORS, VIEWS
    parser = argparse.ArgumentParser(
        prog=PROG, description="Ray cast iso-surfaces of volume grids with Mitsuba 3.")
    parser.add_argument("--debug", action="store_true",
                        help="show full tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    render = sub.add_parser(
        "render", help="render a volume file or a Mitsuba XML scene to EXR + PNG",
        description="Render a volume file (a scene is built around it: camera, lights) "
                    "or a Mitsuba XML scene to an EXR and a PNG preview (same stem).")
    render.add_argument("scene", metavar="VOLUME|SCENE.xml",
                        help="a volume file (any format `info` reads, a DICOM folder, or "
                             "a data-set name such as brainsmall.den) or a Mitsuba 3 XML "
                             "scene")
    render.add_argument("-o", "--output", required=True, metavar="OUT.exr",
                        help="output EXR; the PNG preview goes beside it")
    render.add_argument("-m", "--variant", default=DEFAULT_VARIANT,
                        help=f"Mitsuba variant (default: {DEFAULT_VARIANT})")
    render.add_argument("-D", dest="define", action="append", metavar="KEY=VALUE",
                        help="XML scenes: scene parameter, as $KEY in the XML (repeatable)")
    render.add_argument("-s", "--sensor", default="0", metavar="INDEX[,INDEX...]|all",
                        help="sensor(s) to render, by index in scene order (default 0); "
                             "several write OUT_<index>.exr")
    render.add_argument("--spp", type=int, metavar="N",
                        help="samples per pixel (volumes: default 4; XML scenes: same as "
                             "-D spp=N, the scene must use $spp)")
    render.add_argument("--passes", type=int, default=1, metavar="K",
                        help="render each sensor in K passes of about N/K samples with "
                             "different seeds and write their mean; progress on a terminal "
                             "(default 1)")
    volume = render.add_argument_group("volume files", "the scene built around a volume")
    volume.add_argument("--iso", type=float, metavar="V",
                        help="iso-value (default: the first value `info` suggests)")
    volume.add_argument("--view", default=DEFAULTS["view"], choices=tuple(VIEWS),
                        help="camera side, in the volume's world frame (RAS+ for medical "
                             "files: front = anterior); default iso")
    volume.add_argument("--size", type=int, default=DEFAULTS["size"], metavar="PIXELS",
                        help="image width and height (default 512)")
    volume.add_argument("--integrator", default=DEFAULTS["integrator"],
                        choices=INTEGRATORS, help="default isodirect")
    volume.add_argument("--method", help="intersection method (isosurface's `method`)")
    volume.add_argument("--normals", help="normal estimator (isosurface's `normals`)")
    volume.add_argument("--traversal", help="traversal (isosurface's `traversal`)")
    volume.add_argument("--save-scene", metavar="SCENE.xml",
                        help="also write the scene as XML; rendering it gives the same "
                             "image, bit for bit")
    _add_reader_options(render)
    render.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help=argparse.SUPPRESS)
    render.set_defaults(func=_render)
    from .distributed.commands import add_render_options, add_sweep, add_zarr_options
    add_render_options(render)

    info = sub.add_parser("info", help="describe a volume file and suggest iso-values",
                          description="Dimensions, geometry (origin, axes, orientation, "
                                      "bounds), value range, histogram and suggested "
                                      "iso-values of a volume file.")
    info.add_argument("volume", help="volume file (any format of docs/volumes.md) or "
                                     "DICOM folder, or a data-set name such as "
                                     "brainsmall.den")
    _add_reader_options(info)
    add_zarr_options(info)
    info.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                      help=argparse.SUPPRESS)
    info.set_defaults(func=_info)

    add_sweep(sub, DEFAULT_VARIANT)

    view = sub.add_parser("view", help="explore iso-surfaces interactively in a browser",
                          description="Serve an interactive view of a volume's (or a "
                                      "scene's) iso-surfaces on 127.0.0.1; see docs/viewer.md.")
    view.add_argument("source", help="volume file (any format `info` reads) or a Mitsuba "
                                     "XML scene with iso-surfaces")
    view.add_argument("--iso", type=float, help="initial iso-value (default: the middle "
                                                "of the data range, or the scene's)")
    view.add_argument("--port", type=int, default=8765,
                      help="port on 127.0.0.1 (default 8765; 0: any free port)")
    view.add_argument("--no-browser", action="store_true", help="do not open a browser")
    view.add_argument("--max-spp", type=int, default=64, metavar="N",
                      help="samples per pixel to refine a still view to (default 64)")
    view.add_argument("-m", "--variant", default=DEFAULT_VARIANT, help=argparse.SUPPRESS)
    view.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                      help=argparse.SUPPRESS)
    view.set_defaults(func=_view)
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:             # `isomitsuba info ... | head` (Python docs' recipe)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except USER_ERRORS as e:
        if args.debug:
            raise
        print(f"{PROG}: error: {_clean_message(e)}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
