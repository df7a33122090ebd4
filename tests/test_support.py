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
