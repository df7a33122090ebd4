"""``subpixel``: the study's sub-pixel sample patterns as a Mitsuba sampler.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - pattern
     - string
     - ``regular``: an n x n grid of sub-pixel centres (the study's "super sampling");
       ``jittered``: one uniform sample in each of the n x n strata (its "random
       sampling"). (Default: ``regular``)
   * - sample_count
     - integer
     - Samples per pixel, a square n^2. (Default: 9)
   * - seed
     - integer
     - Added to the render seed for the jitter and every later dimension. (Default: 0)

The pattern applies to the **first** 2D sample drawn after :meth:`seed`, which is the
film position in Mitsuba's ``SamplingIntegrator`` and in ``multisample``; sample ``i``
of a pixel (``i = lane % sample_count``) takes stratum ``(i % n, i // n)``, x fastest,
in pixel units measured from the pixel's lower corner. Every other dimension is
independent uniform (PCG32, one stream per lane), so the sampler also serves integrators
that draw more (lights, BSDFs). With a box reconstruction filter of radius 0.5 each
sample lands in its own pixel, as in the study's averaging.

Renders too large for one wavefront can be split into passes of whole strata: a pass
of :attr:`pass_samples` samples per pixel takes sample indices ``first_sample ...
first_sample + pass_samples - 1`` (``multisample`` does this for its 256-spp
references).

In XML: ``<sampler type="subpixel"><string name="pattern" value="jittered"/>
<integer name="sample_count" value="9"/></sampler>``.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

from ..errors import ParameterError, check_choice

PATTERNS = ("regular", "jittered")


class SubpixelSampler(mi.Sampler):
    """Regular or jittered n x n sub-pixel positions (see module doc)."""

    def __init__(self, props):
        if not dr.is_jit_v(mi.Float):
            raise ParameterError(f"subpixel seeds one stream per lane of a wavefront: it "
                                 f"needs an llvm_* or cuda_* variant, not {mi.variant()}")
        super().__init__(props)
        self.pattern = check_choice("pattern", str(props.get("pattern", "regular")),
                                    PATTERNS)
        self.n = self._side(self.sample_count())
        self.base_seed = int(props.get("seed", 0))
        self.first_sample = 0          # sample index offset of a pass
        self.pass_samples = 0          # samples per pixel in a pass; 0: all
        self._index = mi.UInt32(0)
        self._rng = mi.PCG32()
        self._dimension = 0

    @staticmethod
    def _side(count) -> int:
        n = math.isqrt(max(int(count), 0))
        if n < 1 or n * n != count:
            raise ParameterError(f"subpixel: sample_count must be a square (1, 4, 9, 16, "
                                 f"...), got {count}")
        return n

    def seed(self, seed, wavefront_size=1):
        # Renders may have changed the count since construction (mi.render(spp=...))
        self.n = self._side(self.sample_count())
        per_pass = self.pass_samples or self.sample_count()
        lane = dr.arange(mi.UInt32, int(wavefront_size))
        self._index = lane % per_pass + self.first_sample
        # One PCG32 stream per lane, decorrelated by the seed (as Mitsuba's independent)
        seed = mi.UInt32(seed) + self.base_seed
        self._rng = mi.PCG32(size=int(wavefront_size),
                             initstate=mi.sample_tea_64(seed, lane),
                             initseq=mi.sample_tea_64(lane, seed))
        self._dimension = 0

    def next_1d(self, active=True):
        self._dimension += 1
        return self._rng.next_float32(active)

    def next_2d(self, active=True):
        self._dimension += 1
        if self._dimension > 1:
            return mi.Point2f(self._rng.next_float32(active), self._rng.next_float32(active))
        # The film position: stratum (i % n, i // n) of sample i
        i = self._index
        n = self.n
        ix, iy = mi.Float(i % n), mi.Float((i // n) % n)
        if self.pattern == "regular":
            du = dv = mi.Float(0.5)
        else:
            du, dv = self._rng.next_float32(active), self._rng.next_float32(active)
        return mi.Point2f((ix + du) / n, (iy + dv) / n)

    def _props(self):
        # A new Properties: the one the plugin was built from does not outlive loading
        props = mi.Properties("subpixel")
        props["pattern"] = self.pattern
        props["sample_count"] = self.sample_count()
        props["seed"] = self.base_seed
        return props

    def fork(self):
        return SubpixelSampler(self._props())

    def clone(self):
        other = SubpixelSampler(self._props())
        other.first_sample, other.pass_samples = self.first_sample, self.pass_samples
        return other

    def schedule_state(self):
        dr.schedule(self._rng.state, self._rng.inc, self._index)

    def to_string(self):
        return (f"SubpixelSampler[pattern={self.pattern}, "
                f"sample_count={self.sample_count()}]")


mi.register_sampler("subpixel", lambda props: SubpixelSampler(props))
