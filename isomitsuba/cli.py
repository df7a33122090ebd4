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

``sweep scene.xml -o 'out/frame_{i}.exr' [-D key=start:stop:step ...] [--orbit N]
[--cluster SPEC] [--force]``
    Many frames on a Dask cluster; ``render ... --bricks X,Y,Z [--cluster SPEC]`` renders
    one frame data-parallel: see :mod:`isomitsuba.distributed.commands`.

``info VOLUME``
    Dimensions, spacing, value range and a text histogram of a volume file, with
    suggested iso-values and how each was computed.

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
OTSU_BINS = 256       # bins of the histogram the thresholds are computed on
BAR_WIDTH = 40        # characters of the longest histogram bar
VALLEY_SMOOTHING = 9  # box-filter width, in bins, before looking for valleys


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


def _render(args) -> int:
    scene_path = Path(args.scene)
    if not scene_path.is_file():
        raise CLIError(f"scene file not found: {scene_path}")
    out_exr = Path(args.output)
    if out_exr.suffix.lower() != ".exr":
        raise CLIError(f"output must be an .exr file, got {out_exr}")
    if args.passes < 1:
        raise CLIError(f"--passes must be at least 1, got {args.passes}")
    params = _parse_defines(args.define, args.spp)
    if args.bricks is not None or args.cluster is not None:   # data-parallel, on Dask
        from .distributed.commands import run_render_bricks
        if args.bricks is None:
            raise CLIError("--cluster renders with --bricks X,Y,Z (sweeps: isomitsuba sweep)")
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
    scene = mi.load_file(str(scene_path), **params)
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
            print(f"{PROG}: wrote {exr} (linear float EXR) and {png} (sRGB 8-bit preview)")
    finally:                        # an error or ^C leaves no half-written line
        progress.clear()
    return 0


# ------------------------------------------------------------------ info
def otsu(counts: np.ndarray, centres: np.ndarray) -> int:
    """Otsu's threshold on a histogram: the bin index k such that splitting into bins
    ``[0, k]`` and ``[k+1, n)`` maximises the between-class variance."""
    w0 = np.cumsum(counts)[:-1].astype(np.float64)
    s0 = np.cumsum(counts * centres)[:-1]
    total, mean_sum = counts.sum(), (counts * centres).sum()
    w1 = total - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = w0 * w1 * (s0 / w0 - (mean_sum - s0) / w1) ** 2
    return int(np.nanargmax(np.where((w0 > 0) & (w1 > 0), between, np.nan)))


def otsu3(counts: np.ndarray, centres: np.ndarray) -> tuple[int, int]:
    """Three-class Otsu: bin indices k1 < k2 splitting ``[0, k1]``, ``(k1, k2]``,
    ``(k2, n)`` so that the between-class variance is largest (exhaustive search)."""
    c = np.concatenate([[0], np.cumsum(counts)]).astype(np.float64)
    s = np.concatenate([[0], np.cumsum(counts * centres)])
    n, mean = len(counts), s[-1] / c[-1]

    def term(a, b):  # w (m - mean)^2 of bins [a, b), as arrays
        w, m = c[b] - c[a], s[b] - s[a]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(w > 0, (m - w * mean) ** 2 / w, 0.0)

    k1, k2 = np.meshgrid(np.arange(1, n), np.arange(1, n), indexing="ij")
    between = term(0, k1) + term(k1, k2) + term(k2, n)
    between[k2 <= k1] = -np.inf
    i, j = np.unravel_index(np.argmax(between), between.shape)
    return int(k1[i, j]) - 1, int(k2[i, j]) - 1


def valleys(counts: np.ndarray, width: int = VALLEY_SMOOTHING, keep: int = 2) -> list[int]:
    """Bin indices of the ``keep`` most prominent local minima of the histogram smoothed
    by a ``width``-bin box filter, deepest first.

    A minimum's prominence is the usual one (as for peaks, upside down): walk left and
    right until the curve drops below the minimum (or ends), take the highest value met
    on each side, and the lower of those two, minus the minimum.
    """
    smooth = np.convolve(counts, np.ones(width) / width, mode="same")
    n, found = len(smooth), []
    for k in range(width, n - width):       # the box filter distorts the ends
        if not (smooth[k] < smooth[k - 1] and smooth[k] <= smooth[k + 1]):
            continue
        lower = np.flatnonzero(smooth < smooth[k])
        left_end = lower[lower < k].max(initial=-1)
        right_end = lower[lower > k].min(initial=n)
        rise = min(smooth[left_end + 1:k].max(), smooth[k + 1:right_end].max()) - smooth[k]
        found.append((rise, k))
    return [k for _, k in sorted(found, reverse=True)[:keep]]


def _info(args) -> int:
    from .data import resolve_data_file
    from .volume import read_volume

    path = Path(args.volume)
    volume = read_volume(path if path.exists() else resolve_data_file(str(path)))
    data = volume.data
    lo, hi = volume.value_range
    nx, ny, nz = volume.shape_xyz
    sx, sy, sz = volume.spacing

    print(f"{path}:")
    print(f"  dimensions  {nx} x {ny} x {nz} nodes (X x Y x Z), {data.size} samples, "
          f"node-centred")
    print(f"  spacing     {sx:g}, {sy:g}, {sz:g} (X, Y, Z); extent "
          + " x ".join(f"{e:g}" for e in volume.extent))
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
    counts, edges = np.histogram(data, bins=OTSU_BINS, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    k = otsu(counts, centres)
    k1, k2 = otsu3(counts, centres)
    print(f"  suggested iso-values (computed on a {OTSU_BINS}-bin histogram; a threshold is "
          f"the upper edge of its bin):")
    print(f"    {edges[k + 1]:<10.4g} Otsu: best split into two classes "
          f"(e.g. background / object)")
    print(f"    {edges[k1 + 1]:<10.4g} {edges[k2 + 1]:<10.4g} three-class Otsu: best split "
          f"into three classes")
    for v in valleys(counts):
        print(f"    {edges[v + 1]:<10.4g} histogram valley: a prominent local minimum of the "
              f"histogram smoothed over {VALLEY_SMOOTHING} bins")
    print("  These are statistics of the values, not of the anatomy: check by rendering, "
          "e.g. -D iso=VALUE.")
    return 0


# ------------------------------------------------------------------ main
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="Ray cast iso-surfaces of volume grids with Mitsuba 3.")
    parser.add_argument("--debug", action="store_true",
                        help="show full tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    render = sub.add_parser("render", help="render a Mitsuba XML scene to EXR + PNG",
                            description="Render a Mitsuba XML scene to an EXR and a PNG "
                                        "preview (same stem).")
    render.add_argument("scene", help="Mitsuba 3 XML scene file")
    render.add_argument("-o", "--output", required=True, metavar="OUT.exr",
                        help="output EXR; the PNG preview goes beside it")
    render.add_argument("-m", "--variant", default=DEFAULT_VARIANT,
                        help=f"Mitsuba variant (default: {DEFAULT_VARIANT})")
    render.add_argument("-D", dest="define", action="append", metavar="KEY=VALUE",
                        help="scene parameter, as $KEY in the XML (repeatable)")
    render.add_argument("-s", "--sensor", default="0", metavar="INDEX[,INDEX...]|all",
                        help="sensor(s) to render, by index in scene order (default 0); "
                             "several write OUT_<index>.exr")
    render.add_argument("--spp", type=int, metavar="N",
                        help="samples per pixel: same as -D spp=N (the scene must use $spp)")
    render.add_argument("--passes", type=int, default=1, metavar="K",
                        help="render each sensor in K passes of about N/K samples with "
                             "different seeds and write their mean; progress on a terminal "
                             "(default 1)")
    render.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help=argparse.SUPPRESS)
    render.set_defaults(func=_render)
    from .distributed.commands import add_render_options, add_sweep   # Dask
    add_render_options(render)

    info = sub.add_parser("info", help="describe a volume file and suggest iso-values",
                          description="Dimensions, spacing, value range, histogram and "
                                      "suggested iso-values of a volume file.")
    info.add_argument("volume", help="volume file (.den, .vol, .npy, .nrrd, .nii, .raw) or "
                      "DICOM folder, or a data-set name "
                                     "such as brainsmall.den")
    info.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                      help=argparse.SUPPRESS)
    info.set_defaults(func=_info)

    add_sweep(sub, DEFAULT_VARIANT)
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
