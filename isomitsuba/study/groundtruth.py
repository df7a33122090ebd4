"""Ground-truth comparisons: the first hits of two scenes of one surface (an iso-surface
and Mitsuba's native shape), their depth and normal errors, and the figures.

Conventions: images and maps are (res, res[, 3]) numpy arrays, row-major as
``mi.render``; depth errors in world units (divide by the cell size for cells), angles
in degrees.
"""

from __future__ import annotations

import numpy as np

from .report import srgb
from .scenes import pixel_rays


def first_hits(mi, dr, scene, res):
    """(t, n, valid) numpy arrays (res, res[, 3]) of the closest hit per pixel centre."""
    from isomitsuba.integrators import bridge
    ray = pixel_rays(mi, dr, scene.sensors()[0], res)
    si = bridge.ray_intersect(scene, ray, bridge.isosurfaces(scene))
    valid = np.array(si.is_valid()).reshape(res, res)
    t = np.array(si.t).reshape(res, res)
    n = np.stack([np.array(si.n[i]) for i in range(3)], -1).reshape(res, res, 3)
    return t, n, valid


def compare_hits(a, b, cell):
    """Depth/normal error maps of hits a (iso) vs b (native), world cell size ``cell``."""
    ta, na, va = a
    tb, nb, vb = b
    both = va & vb
    with np.errstate(invalid="ignore"):
        dt = np.where(both, np.abs(ta - tb), np.nan)
    cos = np.clip(np.sum(na * nb, -1), -1.0, 1.0)
    ang = np.where(both, np.degrees(np.arccos(cos)), np.nan)
    d = dt[both]
    g = ang[both]
    stats = dict(both=int(both.sum()), only_iso=int((va & ~vb).sum()),
                 only_native=int((vb & ~va).sum()),
                 dt_med=float(np.median(d)), dt_p99=float(np.percentile(d, 99)),
                 dt_max=float(d.max()), dt_mean=float(d.mean()),
                 ang_mean=float(g.mean()), ang_p99=float(np.percentile(g, 99)),
                 ang_max=float(g.max()), cell=cell)
    return dt, ang, (va ^ vb), stats


def side_by_side(path, img_a, img_b, title_a, title_b, suptitle):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    a = np.asarray(img_a)[..., :3]
    b = np.asarray(img_b)[..., :3]
    diff = np.abs(a - b).mean(-1)
    fig, ax = plt.subplots(1, 3, figsize=(15, 5.3))
    ax[0].imshow(srgb(a)); ax[0].set_title(title_a)
    ax[1].imshow(srgb(b)); ax[1].set_title(title_b)
    vmax = max(float(np.percentile(diff, 99.5)), 1e-6)
    im = ax[2].imshow(diff, cmap="magma", vmin=0, vmax=vmax)
    ax[2].set_title("|difference| (mean over RGB, linear)")
    fig.colorbar(im, ax=ax[2], fraction=0.046)
    for x in ax:
        x.axis("off")
    fig.suptitle(suptitle)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return float(diff.mean()), float(np.percentile(diff, 99))


def error_maps_figure(path, dt, ang, mismatch, cell, suptitle):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(15, 5.0))
    d = dt / cell
    im = ax[0].imshow(d, cmap="viridis", vmin=0, vmax=np.nanpercentile(d, 99.5) or 1e-9)
    ax[0].set_title("|depth_iso - depth_native| (cells)"); fig.colorbar(im, ax=ax[0], fraction=0.046)
    im = ax[1].imshow(ang, cmap="inferno", vmin=0, vmax=np.nanpercentile(ang, 99.5) or 1e-9)
    ax[1].set_title("normal angle (degrees)"); fig.colorbar(im, ax=ax[1], fraction=0.046)
    ax[2].imshow(mismatch, cmap="gray_r"); ax[2].set_title(f"hit-mask mismatch ({int(mismatch.sum())} px)")
    for x in ax:
        x.axis("off")
    fig.suptitle(suptitle)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=80)
    plt.close(fig)
