"""Render a Zarr volume larger than any one Dask worker's memory_limit, on 1, 2 and 4
workers, and print what docs/distributed.md reports (times, bytes held per worker).

    .venv/bin/python scripts/distributed_demo.py                  # 640^3 float32 (1 GiB)
    .venv/bin/python scripts/distributed_demo.py --size 256 --workers 2   # a quick look

1. A synthetic float32 volume (a gyroid inside a ball, ``size``^3 nodes) is written
   chunk by chunk to ``OUT/gyroid.zarr`` by dask's threaded scheduler: no process
   ever holds all of it.
2. For each worker count N: a LocalCluster of N processes (one Dr.Jit thread each when
   N >= cores, else cores/N), each limited to ``memory_limit`` (for N = 4 below the
   volume's size; for fewer workers large enough for their share), spilling and
   pausing off, so the limit is the nanny's kill threshold (95 %); the volume is split
   into ``--bricks`` bricks read where they are computed; the frame is rendered twice
   (the bricks are read and built when the scene loads; the first frame includes
   compiling the kernels, the second is the steady per-frame cost), with shadows.
3. Printed: the machine (cores, memory, load), each run's times, and per worker: bricks,
   bytes of samples (numpy) and of Dr.Jit buffers, peak resident memory. The images of
   all runs must agree (max difference printed); the last image is written as EXR/PNG.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
GiB = 2 ** 30

SCENE = """<scene version="3.0.0">
    <integrator type="isodirect"><boolean name="shadows" value="true"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="35"/>
        <transform name="to_world">
            <lookat origin="2.2, -2.6, 1.7" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="1"/></sampler>
        <film type="hdrfilm">
            <integer name="width" value="{res}"/><integer name="height" value="{res}"/>
            <rfilter type="box"/>
        </film>
    </sensor>
    <emitter type="point">
        <point name="position" x="2" y="-3" z="4"/><rgb name="intensity" value="30"/>
    </emitter>
    <emitter type="directional">
        <vector name="direction" x="0.5" y="0.8" z="-0.3"/><rgb name="irradiance" value="0.3"/>
    </emitter>
    <shape type="isosurface">
        <string name="filename" value="{store}"/>
        <float name="iso" value="0.0"/>
        <transform name="to_world">
            <translate value="{half}"/>
            <scale value="{scale}"/>
        </transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.75, 0.55, 0.4"/></bsdf>
    </shape>
</scene>
"""


def gyroid_block(block_info=None, size=640, periods=3.0):
    """One chunk of the field: a gyroid (level 0) capped by a ball of radius 0.95, in
    [-1, 1]^3: min(gyroid, 8 (0.95 - r)), continuous, so the cap is smooth too."""
    (z0, z1), (y0, y1), (x0, x1) = block_info[None]["array-location"]
    to = lambda a, b: (np.arange(a, b, dtype=np.float32) * (2.0 / (size - 1)) - 1.0)  # noqa
    z, y, x = to(z0, z1)[:, None, None], to(y0, y1)[None, :, None], to(x0, x1)[None, None, :]
    k = np.float32(np.pi * periods)
    g = (np.sin(k * x) * np.cos(k * y) + np.sin(k * y) * np.cos(k * z)
         + np.sin(k * z) * np.cos(k * x))
    r = np.sqrt(x * x + y * y + z * z)
    return np.minimum(g, np.float32(8.0) * (np.float32(0.95) - r)).astype(np.float32)


def write_store(path: Path, size: int, chunk: int):
    import dask
    import dask.array as da
    if path.exists():
        shutil.rmtree(path)
    arr = da.map_blocks(gyroid_block, size=size, dtype=np.float32,
                        chunks=((chunk,) * (size // chunk) + ((size % chunk,) if size % chunk
                                                               else ()),) * 3)
    t0 = time.perf_counter()
    with dask.config.set(scheduler="threads", num_workers=2):
        arr.to_zarr(str(path))
    return time.perf_counter() - t0, arr.nbytes


def machine() -> str:
    import psutil
    mem = psutil.virtual_memory()
    load = os.getloadavg()
    return (f"{os.cpu_count()} cores, {mem.total / GiB:.1f} GiB RAM ({mem.available / GiB:.1f} "
            f"GiB available), load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} "
            f"(1 / 5 / 15 min)")


def run(n, limit, scene_xml, bricks, cores):
    """One worker count: (times, per-worker holdings, image)."""
    import dask
    import mitsuba as mi

    from isomitsuba.distributed import connect
    from isomitsuba.distributed.bricks import held
    from isomitsuba.distributed.composite import bricked_scene

    threads = max(1, cores // n)
    memory = {"distributed.worker.memory.target": False,
              "distributed.worker.memory.spill": False,
              "distributed.worker.memory.pause": False}
    times = {}
    t0 = time.perf_counter()
    with dask.config.set(memory), connect(f"local:{n}", memory_limit=limit) as client:
        times["cluster start"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        with bricked_scene(scene_xml, bricks, cluster=client, jit_threads=threads) \
                as (scene, _):
            times["scene load (value range; bricks read, built)"] = time.perf_counter() - t1
            for label in ("first frame (kernels compiled or loaded from cache)",
                          "second frame (bricks and kernels reused)"):
                t2 = time.perf_counter()
                image = np.array(mi.render(scene), dtype=np.float32)
                times[label] = time.perf_counter() - t2
            holdings = client.run(held)
    return times, threads, holdings, image


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=640, help="nodes per axis (default 640)")
    p.add_argument("--chunk", type=int, default=160, help="Zarr chunk edge (default 160)")
    p.add_argument("--bricks", default="4,4,2", help="bricks X,Y,Z (default 4,4,2)")
    p.add_argument("--workers", default="1,2,4", help="worker counts (default 1,2,4)")
    p.add_argument("--limit4", type=float, default=0.9,
                   help="memory_limit of each of 4 workers, GiB (default 0.9)")
    p.add_argument("--res", type=int, default=256, help="image side (default 256)")
    p.add_argument("--out", default=str(ROOT / "out" / "distributed"),
                   help="folder for the store, the scene and the image")
    args = p.parse_args(argv)

    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import mitsuba as mi

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    store = out / "gyroid.zarr"
    cores = os.cpu_count() or 1
    print(f"machine: {machine()}")
    seconds, nbytes = write_store(store, args.size, args.chunk)
    print(f"volume: {args.size}^3 float32 = {nbytes / GiB:.3f} GiB, Zarr chunks "
          f"{args.chunk}^3, written in {seconds:.1f} s to {store}")
    scene_xml = out / "gyroid.xml"
    scene_xml.write_text(SCENE.format(res=args.res, store=store, half=-(args.size - 1) / 2,
                                      scale=2.0 / (args.size - 1)))
    print(f"scene: {scene_xml} ({args.res}x{args.res}, 1 spp, isodirect with shadows, "
          f"2 emitters: 3 distributed passes per frame), bricks {args.bricks}")

    images = {}
    for n in (int(v) for v in args.workers.split(",")):
        # 4 workers: below the volume's size; fewer: room for their share (held once, in
        # Dr.Jit, after a build that needs ~3x a brick) plus ~0.35 GiB for Python + Mitsuba
        limit = args.limit4 * GiB if n >= 4 else 1.6 * nbytes / n + 0.5 * GiB
        print(f"\n== {n} worker(s), memory_limit {limit / GiB:.2f} GiB each "
              f"({'below' if limit < nbytes else 'above'} the volume's "
              f"{nbytes / GiB:.2f} GiB)")
        times, threads, holdings, image = run(n, int(limit), scene_xml, args.bricks, cores)
        print(f"   Dr.Jit threads per worker: {threads}")
        for label, t in times.items():
            print(f"   {label:<52s} {t:7.2f} s")
        for addr, h in sorted(holdings.items()):
            print(f"   worker {addr}: {h['bricks']} bricks, {h['samples'] / 2**20:.0f} MiB of "
                  f"float32 samples, {h['device'] / 2**20:.0f} MiB of Dr.Jit buffers, peak RSS "
                  f"{h['peak_rss'] / 2**20:.0f} MiB ({h['peak_rss'] / limit:.0%} of the limit)")
        images[n] = image
    first = next(iter(images.values()))
    for n, image in images.items():
        print(f"max |image({n} workers) - image({next(iter(images))} worker(s))| = "
              f"{np.max(np.abs(image - first)):.3g}")
    bitmap = mi.Bitmap(first)
    bitmap.write(str(out / "gyroid.exr"))
    bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, True).write(
        str(out / "gyroid.png"))
    print(f"wrote {out / 'gyroid.exr'} and {out / 'gyroid.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
