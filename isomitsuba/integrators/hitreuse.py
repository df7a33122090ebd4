"""Candidate sets for the study's hit-reuse multisampling, and the direct intersection of
rays with them (never with the whole scene).

A pixel's primary ray hits a triangle of a native mesh or a cell of an iso-surface. The
sub-pixel rays of that pixel are then intersected only with

* **meshes**: the triangles hit by the primary rays of the pixel and its neighbours
  (a (2r+1)^2 pixel neighbourhood; optionally also the triangles across their edges;
  a per-pixel list of the distinct ones, built once per frame, that each sub-ray loops
  over), Moller-Trumbore in float32 on a world-space copy of the scene's triangles;
* **iso-surfaces**: the (2r+1)^3 cells around the cell its own primary ray hit (or, if
  that ray missed the iso-surface, the first neighbour's that did, centre first), by
  the shape's own traversal limited to that block
  (:meth:`~isomitsuba.shape.IsoSurface.ray_intersect_block`).

Only mesh triangles and iso-surface cells are candidates: a native analytic shape
(``sphere``, ``rectangle``, ...) cannot be hit by a sub-ray except through the
fallback traversal.

Pixel buffers are flat, row-major (index ``x + width * y``), as the film's.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

MISS = 0xFFFFFFFF          # "no candidate" in UInt32 buffers
EDGE_MARGIN = 1e-5         # barycentric slack of the triangle test (closes float32 cracks)


def registry_id(shape) -> mi.UInt32:
    """Dr.Jit's registry index of a shape (or a ``ShapePtr`` array): the value a
    ``ShapePtr`` holds in JIT variants."""
    ptr = shape if isinstance(shape, mi.ShapePtr) else mi.ShapePtr(shape)
    return dr.reinterpret_array(mi.UInt32, ptr)


@dataclass
class TriangleTable:
    """World-space triangles of every mesh of a scene, one global index per triangle.

    ``first[r]`` is the global index of the first triangle of the mesh whose registry
    index is ``r`` (``MISS`` for shapes that are not candidate meshes); triangle ``g``
    belongs to mesh number ``owner[g]``, whose first triangle is ``start[owner[g]]``."""
    vertices: mi.Float         # (x, y, z) per vertex, flat
    faces: mi.UInt32           # 3 global vertex indices per triangle, flat
    first: mi.UInt32           # by registry index
    owner: mi.UInt32           # mesh number of each triangle
    start: mi.UInt32           # by mesh number
    shapes: mi.ShapePtr        # by mesh number
    count: int
    edges: object = None       # 3 edge-adjacent triangles per triangle (or MISS), if built

    @classmethod
    def of_scene(cls, scene, edges: bool = False) -> TriangleTable:
        """The table of ``scene``'s meshes; with ``edges``, also every triangle's
        neighbours across its three edges (shared vertex indices; none across seams of
        duplicated vertices)."""
        meshes = [s for s in scene.shapes()
                  if s.is_mesh() and not hasattr(s, "isosurface") and s.face_count() > 0]
        verts, faces, owner, start, first_by_reg = [], [], [], [], {}
        n_verts = n_faces = 0
        for number, mesh in enumerate(meshes):
            params = mi.traverse(mesh)
            v = np.array(params["vertex_positions"], dtype=np.float32)
            f = np.array(params["faces"], dtype=np.uint32).reshape(-1, 3)
            verts.append(v)
            faces.append(f.ravel() + n_verts)
            owner.append(np.full(len(f), number, dtype=np.uint32))
            first_by_reg[int(registry_id(mesh)[0])] = n_faces
            start.append(n_faces)
            n_verts += len(v) // 3
            n_faces += len(f)
        size = max(first_by_reg, default=0) + 1
        first = np.full(size, MISS, dtype=np.uint32)
        for reg, offset in first_by_reg.items():
            first[reg] = offset

        def cat(parts, dtype):
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(1, dtype)
        table = cls(vertices=dr.copy(mi.Float(cat(verts, np.float32))),
                    faces=dr.copy(mi.UInt32(cat(faces, np.uint32))),
                    first=dr.copy(mi.UInt32(first)),
                    owner=dr.copy(mi.UInt32(cat(owner, np.uint32))),
                    start=dr.copy(mi.UInt32(np.array(start or [0], dtype=np.uint32))),
                    shapes=mi.ShapePtr(meshes) if meshes else dr.zeros(mi.ShapePtr, 1),
                    count=n_faces)
        if edges and faces:
            table.edges = dr.copy(mi.UInt32(edge_neighbours(
                np.concatenate(faces).reshape(-1, 3))))
        dr.eval(table.vertices, table.faces, table.first, table.owner, table.start,
                table.edges)
        return table

    def index_of(self, si) -> mi.UInt32:
        """Global triangle index of the mesh hits in ``si`` (``MISS`` elsewhere)."""
        reg = registry_id(si.shape)
        known = si.is_valid() & (reg < dr.width(self.first))
        first = dr.gather(mi.UInt32, self.first, reg, known)
        return dr.select(known & (first != MISS), first + si.prim_index, MISS)

    def intersect(self, ray, tri, active):
        """Moller-Trumbore intersection of ``ray`` with triangle ``tri`` (global index):
        ``(hit, t, b1, b2)`` with barycentrics as Mitsuba's meshes define them."""
        active = mi.Bool(active) & (tri != MISS)
        p = [mi.Point3f([dr.gather(mi.Float, self.vertices,
                                   3 * dr.gather(mi.UInt32, self.faces, 3 * tri + k, active)
                                   + a, active) for a in range(3)]) for k in range(3)]
        e1, e2 = p[1] - p[0], p[2] - p[0]
        pv = dr.cross(ray.d, e2)
        det = dr.dot(e1, pv)
        inv = dr.rcp(det)
        tv = ray.o - p[0]
        b1 = dr.dot(tv, pv) * inv
        qv = dr.cross(tv, e1)
        b2 = dr.dot(ray.d, qv) * inv
        t = dr.dot(e2, qv) * inv
        # Moller-Trumbore is not watertight (Embree is): a ray on an edge that two
        # candidates share can fail both tests by rounding, so edges get a margin
        e = EDGE_MARGIN
        hit = (active & (det != 0) & (b1 >= -e) & (b2 >= -e) & (b1 + b2 <= 1 + e)
               & (t > 0) & (t <= ray.maxt))
        return hit, t, b1, b2

    def preliminary(self, t, tri, b1, b2, hit):
        """A ``PreliminaryIntersection3f`` on triangle ``tri``, so that the mesh itself
        computes the surface interaction (normals, UVs, BSDF) as for a scene hit."""
        pi = dr.zeros(mi.PreliminaryIntersection3f)
        mesh = dr.gather(mi.UInt32, self.owner, tri, hit)
        first = dr.gather(mi.UInt32, self.start, mesh, hit)
        pi.valid = hit
        pi.t = dr.select(hit, t, dr.inf)
        pi.prim_uv = mi.Point2f(b1, b2)
        pi.prim_index = dr.select(hit, tri - first, 0)
        pi.shape = dr.gather(mi.ShapePtr, self.shapes, mesh, hit)
        return pi


def edge_neighbours(faces: np.ndarray) -> np.ndarray:
    """For each triangle of ``faces`` (F, 3), the triangles across its edges (v0 v1,
    v1 v2, v2 v0), flat (3 F,), ``MISS`` on a border edge. An edge shared by more than
    two triangles keeps one of the others."""
    f = np.asarray(faces, dtype=np.int64)
    n = len(f)
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    key = np.minimum(a, b) * (f.max() + 1) + np.maximum(a, b)
    tri = np.tile(np.arange(n), 3)
    slot = np.repeat(np.arange(3), n)
    order = np.argsort(key, kind="stable")
    key_s, tri_s = key[order], tri[order]
    out = np.full(3 * n, MISS, dtype=np.uint32)
    # Neighbouring entries with the same key are the two sides of one edge
    same = np.flatnonzero(key_s[1:] == key_s[:-1])
    i, j = order[same], order[same + 1]
    out[tri[i] * 3 + slot[i]] = tri_s[same + 1]
    out[tri[j] * 3 + slot[j]] = tri_s[same]
    return out


def neighbourhood(width: int, height: int, pixel, radius: int):
    """Flat indices of the pixels within ``radius`` (Chebyshev) of ``pixel``, clamped to
    the image, centre first (a list of ``(2 radius + 1)^2`` UInt32 arrays)."""
    x, y = mi.Int32(pixel % width), mi.Int32(pixel // width)
    offsets = [(0, 0)] + [(dx, dy) for dy in range(-radius, radius + 1)
                          for dx in range(-radius, radius + 1) if (dx, dy) != (0, 0)]
    return [mi.UInt32(dr.clip(x + dx, 0, width - 1) + width * dr.clip(y + dy, 0, height - 1))
            for dx, dy in offsets]


def candidate_lists(triangles, width: int, height: int, radius: int, edges=None):
    """Per pixel, the distinct triangles its neighbourhood's primary rays hit (and,
    with ``edges``, those across their edges): ``slots`` lists, slot-major (entry j of
    pixel p at ``j * pixels + p``), filled from the front, and the count. Built once per frame, so that each
    sub-ray loops over the distinct candidates only (masked duplicates would still
    cost a test in a SIMD lane)."""
    pixel = dr.arange(mi.UInt32, width * height)
    hits = [dr.gather(mi.UInt32, triangles, q)
            for q in neighbourhood(width, height, pixel, radius)]
    found = list(hits)
    if edges is not None:
        for tri in hits:
            found += [dr.gather(mi.UInt32, edges, 3 * tri + k, tri != MISS)
                      for k in range(3)]
    slots = len(found)
    # Compaction in registers: slot j takes the j-th distinct candidate (its position is
    # the count of distinct ones before it); one kernel, no scatters into one list
    # (each of those would be a kernel of its own)
    count, out = mi.UInt32(0), [mi.UInt32(MISS) for _ in range(slots)]
    for i, tri in enumerate(found):
        keep = tri != MISS
        for earlier in found[:i]:
            keep &= tri != earlier
        for j in range(i + 1):
            out[j] = dr.select(keep & (count == j), tri, out[j])
        count += dr.select(keep, 1, 0)
    lists = dr.concat(out)               # slot-major: slot j of pixel p at j * pixels + p
    dr.eval(lists, count)
    return lists, count, slots


@dr.syntax
def nearest_triangle(table: TriangleTable, ray, lists, count, slots: int, pixel, active):
    """Closest hit of ``ray`` over the ``count[pixel]`` candidate triangles of its
    pixel (:func:`candidate_lists`), as a ``PreliminaryIntersection3f``."""
    best_t, best_tri = mi.Float(dr.inf), mi.UInt32(MISS)
    best_b1, best_b2 = mi.Float(0), mi.Float(0)
    n = dr.gather(mi.UInt32, count, pixel, active)
    pixels = dr.opaque(mi.UInt32, dr.width(count))    # opaque: no kernel per resolution
    i = mi.UInt32(0)
    while dr.hint(i < n, max_iterations=slots, label="hitreuse_candidates"):
        tri = dr.gather(mi.UInt32, lists, i * pixels + pixel)
        hit, t, b1, b2 = table.intersect(ray, tri, True)
        closer = hit & (t < best_t)
        best_t = dr.select(closer, t, best_t)
        best_tri = dr.select(closer, tri, best_tri)
        best_b1 = dr.select(closer, b1, best_b1)
        best_b2 = dr.select(closer, b2, best_b2)
        i += 1
    return table.preliminary(best_t, best_tri, best_b1, best_b2, best_tri != MISS)
