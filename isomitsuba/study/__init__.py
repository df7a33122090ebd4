"""What the study's scripts and the tests share: fields, scenes, hard cases, report helpers.

Importable without a Mitsuba variant (functions that need one import Mitsuba when
called). The scripts in ``scripts/`` are thin drivers over these modules; no script or
test imports another by file path.

- :mod:`.fields`: analytic test fields on node grids (a ball, Marschner-Lobb, ``sample``);
- :mod:`.cases`: the robustness study's hard cases and their scoring;
- :mod:`.fuzz`: the fuzz targets of the volume readers (needs ``hypothesis``);
- :mod:`.report`: helpers of the benchmark and report scripts (tables, sRGB, SIMD
  packet statistics, machine info, child-process timing, doc markers);
- :mod:`.bench`: the core benchmark (``scripts/bench_core.py``) as measure -> results
  -> report.
- :mod:`.scale`: the scale benchmark (``scripts/bench_scale.py``): data sets at users'
  sizes, memory estimates, the watched child per case, records, report and plot.
"""
