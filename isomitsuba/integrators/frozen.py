"""Frozen frames: the project's integrators replay a frame's kernels (``dr.freeze``).

Every ``mi.render`` re-runs the integrator's Python code to trace the frame's kernel,
although the kernel itself comes from Dr.Jit's cache: for the default brain scene at
512^2 that tracing costs ~2.3 ms of host time a frame for the iso-surface (its
intersection is Python; ~1 ms for a native mesh). A frozen function records the
kernels of a call and replays them on later calls with new input values, without
tracing (~0.6-0.9 ms of host time a frame here; 512^2 frames 10.75 -> 9.10 ms,
``scripts/frozen_frames.py``, ``docs/perf.md``). :func:`render` does that for
``isodirect``, ``isopath`` and ``isoaov`` (their ``render``) with ``freeze`` set true,
on scenes whose shapes are all iso-surfaces (with any emitters): the same images, bit
for bit (``tests/test_frozen.py``).

**Opt-in, because of the film.** After frozen frames the film's own storage is not
safe to read: the viewer, which read ``film.bitmap()`` after each frame (several film
sizes, hence several recordings), segfaulted there now and then (3 of 7 runs of its
browser tests with an empty kernel cache). The image ``mi.render`` returns is the
frame's; read that. The CLI and the viewer read the film (its channel names), so they
render traced, as does every scene by default.

What a replay sees, and what makes Dr.Jit record again:

- Mitsuba's objects (scene, sensor, emitters, BSDFs, the integrator) are traversed by
  Dr.Jit itself: new parameter values (``params.update()``) are replayed;
- an iso-surface's variables live in the Python object behind its stand-in, which
  that traversal does not reach (:mod:`isomitsuba.parameters`): :func:`state` lists
  them, and its Python settings (numbers, strings, scalar transforms such as
  ``to_world``, array shapes) as plain values, a change of which records again
  (``IsoSurface.FROZEN_SKIP`` names what no primal kernel reads);
- sizes Mitsuba's C++ render reads as integers (film and crop size and offset, the
  sampler's sample count, ``spp``) and the integrator's own settings: a change records
  again (up to :data:`LIMIT` recordings are kept per integrator, least recently used
  dropped). The first changes of an iso-value, a seed or a camera record once or twice
  more (Dr.Jit makes the values opaque then: ``auto_opaque``), later ones replay.

A frame is rendered the usual way (traced) where freezing cannot or must not apply:

- scenes with native shapes: a replay after a native shape's data changed can crash
  the process (seen with ``sdfgrid``: its grid replaced through ``params.update()``),
  and which native shapes are safe is Mitsuba's to say, not this project's;
- iso-surface classes that do not declare ``FREEZABLE``: the distributed
  :class:`~isomitsuba.distributed.composite.BrickedSurface` asks its workers in the
  middle of the trace, which a recording cannot hold (Dr.Jit aborts);
- AD enabled (Mitsuba's ``render_forward`` / ``render_backward``, direct renders with
  gradients; ``mi.render`` runs its primal pass with AD suspended, so that one is
  frozen), ``develop=False``, scalar and CUDA variants (the latter untested here),
  inside another frozen function, the integrator's ``freeze`` false (the default),
  or the environment variable ``ISOMITSUBA_FREEZE=0`` (overrides ``freeze``);
- a scene Dr.Jit refuses to record: when a virtual call's class (e.g. ``BSDF``) has
  live instances that the scene does not hold (another scene's, a stray
  ``mi.load_dict`` of a BSDF), Dr.Jit cannot collect every callee's variables from the
  inputs. That scene is rendered traced from then on, with a log message (Info).

Python's garbage collection is off during a frozen call: a collection inside a
recording can free an old scene's memory-mapped volume, whose release is a host
function Dr.Jit cannot record (``std::terminate``).
"""

from __future__ import annotations

import dataclasses
import gc
import os

import drjit as dr
import mitsuba as mi
import numpy as np

ENV = "ISOMITSUBA_FREEZE"       # "0": render every frame traced
LIMIT = 8                       # recordings kept per integrator (LRU)


def _leaves(obj, out: list, seen: set) -> None:
    """Append to ``out`` the Dr.Jit variables and the Python settings reachable from
    ``obj`` (an iso-surface and what it owns: its grid store, traversal, cell method)."""
    if isinstance(obj, (bool, int, float, str, type(None))):
        out.append(obj)
        return
    if id(obj) in seen:
        return
    seen.add(id(obj))
    kind = type(obj)
    if hasattr(kind, "DRJIT_STRUCT"):          # transforms: their matrices
        for name in kind.DRJIT_STRUCT:
            _leaves(getattr(obj, name), out, seen)
    elif dr.is_jit_v(kind):
        out.append(obj)
    elif dr.is_array_v(kind):                  # scalar Dr.Jit values, by value
        out.append(tuple(np.asarray(obj, dtype=np.float64).ravel().tolist()))
    elif isinstance(obj, np.ndarray):
        # host arrays (samples, min-max bricks) reach kernels only through the Dr.Jit
        # arrays made from them, which are listed themselves
        out.append((obj.shape, obj.dtype.str))
    elif isinstance(obj, (list, tuple)):
        out.append(len(obj))
        for item in obj:
            _leaves(item, out, seen)
    elif isinstance(obj, dict):
        for key, value in obj.items():
            out.append(str(key))
            _leaves(value, out, seen)
    elif dataclasses.is_dataclass(obj) or kind.__module__.startswith("isomitsuba"):
        out.append(kind.__qualname__)
        skip = getattr(kind, "FROZEN_SKIP", ())
        for key, value in vars(obj).items():
            if key not in skip:
                out.append(key)
                _leaves(value, out, seen)
    else:
        # Mitsuba objects (an iso-surface's BSDF) are traversed by Dr.Jit itself
        out.append(kind.__qualname__)


def leaves(obj) -> list:
    """The Dr.Jit variables and Python settings reachable from ``obj`` (module doc)."""
    out: list = []
    _leaves(obj, out, set())
    return out


def state(scene, *args, **kwargs) -> list:
    """The variables and settings of the iso-surfaces of ``scene`` (module doc), as a
    ``state_fn`` of ``dr.freeze`` for functions whose first argument is the scene."""
    out: list = []
    seen: set = set()          # iso-surfaces of one file share their grid store
    for shape in scene.shapes():
        if hasattr(shape, "isosurface"):
            _leaves(shape.isosurface, out, seen)
    return out


def enabled(integrator) -> bool:
    """Whether ``integrator`` freezes its frames at all (its ``freeze`` property and
    :data:`ENV`); per frame, :func:`render` checks the rest."""
    return bool(getattr(integrator, "freeze", False)) and \
        os.environ.get(ENV, "1").strip() not in ("0", "false", "no", "off")


def _ad_active() -> bool:
    """Whether gradients are tracked here (AD variant, not inside ``dr.suspend_grad``)."""
    if not dr.is_diff_v(mi.Float):
        return False
    probe = mi.Float(0)
    dr.enable_grad(probe)
    return dr.grad_enabled(probe)


def _sizes(sensor, spp) -> tuple:
    """The integers Mitsuba's render bakes into its kernels (film, crop, samples)."""
    film = sensor.film()
    return (tuple(int(v) for v in film.size()), tuple(int(v) for v in film.crop_size()),
            tuple(int(v) for v in film.crop_offset()), int(sensor.sampler().sample_count()),
            int(spp))


def _state(integrator, scene, sensor, seed, spp) -> list:
    settings = {k: v for k, v in vars(integrator).items() if not k.startswith("_frozen")}
    items = [_sizes(sensor, spp), len(scene.shapes()), len(scene.emitters()),
             *leaves(settings), *state(scene)]
    # The Dr.Jit variables as they are; every Python value folded into one string:
    # Dr.Jit traverses a list item by item, at a few microseconds per Python value
    # (~200 of them), but compares one string at once
    variables = [x for x in items if dr.is_jit_v(type(x))]
    key = repr([x for x in items if not dr.is_jit_v(type(x))])
    return [variables, key]


def _record(integrator, scene, sensor, seed, spp):
    # The body of the frozen function: Mitsuba's render, traced (the nested call of
    # this integrator's render goes straight to it, see render())
    integrator._frozen_busy = True
    try:
        image = mi.SamplingIntegrator.render(integrator, scene, sensor, seed, spp, True,
                                             True)
    finally:
        integrator._frozen_busy = False
    # The sampler's state after the frame is an output of the frozen function: left as
    # the frame advanced it, the replay would recompute it in a kernel of its own (one
    # thread per sample). Re-seeded, as mi.render does after every frame, it is one value
    sensor.sampler().seed(0, 1)
    return image


def render(integrator, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
    """``integrator.render(...)`` (a ``mi.SamplingIntegrator`` of this project), frozen
    where it may be (module doc), else Mitsuba's render as usual."""
    base = mi.SamplingIntegrator.render
    if isinstance(sensor, int):
        sensor = scene.sensors()[sensor]
    # Calling the base class's render from an override re-enters the override once
    # (nanobind's trampoline dispatch) before it reaches C++: that call, and every
    # frame that cannot be frozen, renders traced
    if getattr(integrator, "_frozen_busy", False) or not develop or \
            not mi.variant().startswith("llvm_") or not enabled(integrator) or \
            dr.flag(dr.JitFlag.FreezingScope) or _ad_active() or \
            not all(getattr(type(getattr(s, "isosurface", None)), "FREEZABLE", False)
                    for s in scene.shapes()) or \
            id(scene) in integrator.__dict__.setdefault("_frozen_refused", {}):
        integrator._frozen_busy = True
        try:
            return base(integrator, scene, sensor, seed, spp, develop, evaluate)
        finally:
            integrator._frozen_busy = False
    fn = integrator.__dict__.get("_frozen_fn")
    if fn is None:
        fn = integrator._frozen_fn = dr.freeze(_record, state_fn=_state, limit=LIMIT,
                                               warn_after=4 * LIMIT)
    # No garbage collection inside a recording or replay: an old scene freed there
    # releases host memory it had mapped (a memory-mapped volume) through a host
    # function, which Dr.Jit cannot record and answers with std::terminate
    collecting = gc.isenabled()
    gc.disable()
    try:
        return fn(integrator, scene, sensor, mi.UInt32(seed), int(spp))
    except RuntimeError as exc:
        if "record" not in str(exc) and "frozen" not in str(exc):
            raise
        reason = str(exc.__cause__ or exc).splitlines()[0]
        integrator._frozen_refused[id(scene)] = reason
        mi.Log(mi.LogLevel.Info, f"isomitsuba: this scene's frames are not frozen (Dr.Jit "
                                 f"refused to record it: {reason[:300]}); rendering them "
                                 f"traced")
        return render(integrator, scene, sensor, seed, spp, develop, evaluate)
    finally:
        if collecting:
            gc.enable()
