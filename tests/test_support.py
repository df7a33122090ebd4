"""Support modules: where volume files are looked for (``isomitsuba/data.py``)."""

import numpy as np

from isomitsuba.data import REPO_DATA, resolve_data_file, search_path


def test01_environment_folders_come_first(tmp_path, monkeypatch):
    """``$ISOMITSUBA_DATA`` (os.pathsep-separated) is searched before the repository's
    ``data/`` and Debian's examples: a file there wins over one of the same name in
    ``data/``, and a relative name found nowhere names every folder it tried."""
    first, second = tmp_path / "a", tmp_path / "b"
    first.mkdir(), second.mkdir()
    monkeypatch.setenv("ISOMITSUBA_DATA", f"{first}{__import__('os').pathsep}{second}")
    assert search_path()[:3] == [first, second, REPO_DATA]
    name = "brainsmall.den"                          # also in data/ after make setup
    np.save(second / "x.npy", np.zeros(2))
    (second / name).write_bytes(b"")
    assert resolve_data_file(name) == str(second / name)
    assert resolve_data_file("x.npy") == str(second / "x.npy")
    try:
        resolve_data_file("nowhere.npy")
    except FileNotFoundError as e:
        assert str(first) in str(e) and str(REPO_DATA) in str(e)
    else:
        raise AssertionError("no FileNotFoundError")


def test02_object_scene_meshes_lie_on_their_surfaces():
    """``objectscene.uv_sphere`` and ``torus`` (the multisampling study's meshes): every
    vertex on the analytic surface (|v| = r; (sqrt(x^2 + y^2) - R)^2 + z^2 = r^2) to
    1e-12, the rings cover the whole surface (z spans [-r, r]), and the faces with area
    are consistently wound (all one way; measured: the torus's normals point out, the
    sphere's in)."""
    from isomitsuba.objectscene import torus, uv_sphere
    v, f = uv_sphere(0.7, 24, 12)
    assert np.allclose(np.linalg.norm(v, axis=1), 0.7, atol=1e-12)
    assert np.isclose(v[:, 2].min(), -0.7) and np.isclose(v[:, 2].max(), 0.7)
    v2, f2 = torus(1.0, 0.3, 24, 12)
    rho = np.sqrt(v2[:, 0] ** 2 + v2[:, 1] ** 2)
    assert np.allclose((rho - 1.0) ** 2 + v2[:, 2] ** 2, 0.09, atol=1e-12)
    for verts, faces, centre_of in ((v, f, lambda p: 0 * p),
                                    (v2, f2, lambda p: p * [1, 1, 0] / np.linalg.norm(
                                        p * [1, 1, 0], axis=1, keepdims=True))):
        a, b, c = (verts[faces[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        big = np.linalg.norm(n, axis=1) > 1e-9
        mid = (a + b + c) / 3
        outward = ((mid - centre_of(mid)) * n).sum(1)
        assert big.sum() > len(faces) // 2
        assert (outward[big] > 0).all() or (outward[big] < 0).all()


def test03_grid_store_cell_of_inverts_node_index(mi):
    """``GridStore.cell_of`` recovers a cell from its node index (``prim_index``) on a
    grid with unequal axes (5 x 7 x 3 nodes; BrainSmall's 128 x 128 would not tell x's
    stride from y's)."""
    from isomitsuba.grid import GridStore
    g = GridStore(values=None, shape_xyz=(5, 7, 3))
    idx = np.stack(np.meshgrid(np.arange(4), np.arange(6), np.arange(2), indexing="ij"),
                   -1).reshape(-1, 3)
    cell = mi.Vector3i(idx.T.astype(np.int32))
    back = np.array(g.cell_of(g.node_index(cell)))
    assert np.array_equal(back.T, idx)


def test04_pyramid_brick_sizes(mi):
    """The documented min-max pyramids: ``octree`` depth 4 has nodes of 16, 8, 4 and 2
    cells (coarsest first), ``nested`` factors "4,4" grids of 16^3- and 4^3-cell bricks,
    "8,2" 16 and 2, "2,2,2" 8, 4 and 2 (isomitsuba/shape.py docstring)."""
    from isomitsuba.shape import IsoSurface
    data = np.random.default_rng(0).uniform(0, 1, (9, 9, 9)).astype(np.float32)
    sizes = lambda **kw: IsoSurface({"data": data, **kw}).grid_traversal.sizes()
    assert sizes(traversal="octree", depth=4) == (16, 8, 4, 2)
    assert sizes(traversal="octree", depth=1) == (2,)
    assert sizes(traversal="nested") == (16, 4)
    assert sizes(traversal="nested", factors="8,2") == (16, 2)
    assert sizes(traversal="nested", factors="2,2,2") == (8, 4, 2)
