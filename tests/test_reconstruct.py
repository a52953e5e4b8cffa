"""Point clouds, Catmull-Clark-style densification, PLY round trip, renders."""

from __future__ import annotations

import numpy as np
import pytest

from iimdepth.errors import InputError
from iimdepth.io.ply import PointCloud, read_ply, write_ply
from iimdepth.reconstruct import _subdivide_axis, auto_z_exaggeration, point_cloud, render, render_views, subdivide


def _surface(h=24, w=30, step=True):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    z = 0.05 * (xx - w / 2) ** 2 / w + 0.3 * yy / h  # smooth
    if step:
        z = z + np.where(xx >= w // 2, 5.0, 0.0)  # a depth discontinuity
    xyz = np.dstack([xx, yy, z])
    img = np.dstack([xx / w, yy / h, np.full_like(xx, 0.5)])
    return xyz, img


def test_point_cloud_basic_and_mask():
    xyz, img = _surface()
    xyz[3, 4, 2] = np.nan
    mask = np.ones(xyz.shape[:2], bool)
    mask[0] = False
    pc = point_cloud(xyz, img, mask=mask, unit="um")
    assert len(pc) == xyz.shape[0] * xyz.shape[1] - xyz.shape[1] - 1
    assert pc.points.dtype == np.float32 and pc.colours.dtype == np.uint8
    assert np.all(np.isfinite(pc.points))
    # normals face the viewer (-z)
    assert np.all(pc.normals[:, 2] <= 0)
    # colours come from the image
    assert pc.colours[0].tolist() == [0, round(1 / 24 * 255), 128]


def test_subdivision_rule_hand_values():
    a = np.array([0.0, 8.0, 0.0, 8.0])
    out = _subdivide_axis(a, 0)
    # ends kept; vertices (1, 6, 1)/8; edges midpoints
    np.testing.assert_allclose(out, [0, 4, 6, 4, 2, 4, 8])
    # linear data is reproduced exactly (B-spline subdivision reproduces linear functions)
    lin = np.arange(6.0)
    np.testing.assert_allclose(_subdivide_axis(lin, 0), np.arange(11) / 2.0)


def test_grid_subdivision_is_the_1d_rule_along_both_axes():
    """The 2-D filter form (planes first, ghost rows) equals the 1-D rule applied along rows then columns."""
    from iimdepth.reconstruct import _subdivide_grid

    rng = np.random.default_rng(2)
    planes = rng.random((3, 7, 9))
    want = np.stack([_subdivide_axis(_subdivide_axis(p, 0), 1) for p in planes])
    got = _subdivide_grid(planes)
    assert got.shape == (3, 13, 17) and got.dtype == np.float64
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(_subdivide_grid(planes.astype(np.float32)), want, atol=1e-5)


def test_subdivide_density_and_accuracy_on_smooth_surface():
    xyz, img = _surface(step=False)
    pc = point_cloud(xyz, img)
    dense = subdivide(xyz, img, levels=2)
    ratio = len(dense) / len(pc)
    assert 10 <= ratio <= 20, ratio  # the paper's 10-20x
    # the densified points lie on the original smooth surface (within the B-spline smoothing)
    x, y, z = dense.points.T.astype(np.float64)
    w = xyz.shape[1]
    z_true = 0.05 * (x - w / 2) ** 2 / w + 0.3 * y / xyz.shape[0]
    assert np.max(np.abs(z - z_true)) < 0.01
    assert subdivide(xyz, img, levels=1).points.shape[0] == (2 * 24 - 1) * (2 * 30 - 1)


def test_subdivide_drops_points_across_a_discontinuity():
    xyz, img = _surface(step=True)
    dense = subdivide(xyz, img, levels=2)
    z = dense.points[:, 2]
    # no "flying" points between the two sides of the 5-unit jump
    x = dense.points[:, 0]
    near_jump = np.abs(x - 14.5) < 1.0
    zs = z[near_jump]
    assert not np.any((zs > 1.0) & (zs < 4.5))
    # but with the edge test disabled they appear
    z_all = subdivide(xyz, img, levels=2, edge_threshold=np.inf).points[:, 2]
    assert np.any((z_all > 1.0) & (z_all < 4.5))


def test_subdivide_respects_invalid_pixels():
    xyz, img = _surface(step=False)
    xyz[10, 10] = np.nan
    dense = subdivide(xyz, img, levels=2)
    assert np.all(np.isfinite(dense.points))
    d = np.hypot(dense.points[:, 0] - 10, dense.points[:, 1] - 10)
    assert d.min() >= 0.5  # nothing interpolated from the hole


def test_ply_round_trip(tmp_path):
    xyz, img = _surface()
    pc = subdivide(xyz, img, levels=1, unit="um")
    path = write_ply(tmp_path / "c.ply", pc)
    head = path.read_bytes()[:400]
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert f"element vertex {len(pc)}".encode() in head
    back = read_ply(path)
    np.testing.assert_array_equal(back.points, pc.points)
    np.testing.assert_array_equal(back.colours, pc.colours)
    np.testing.assert_array_equal(back.normals, pc.normals)
    assert back.unit == "um"
    assert not list(tmp_path.glob(".*part*"))


def test_ply_reads_ascii_and_rejects_garbage(tmp_path):
    p = tmp_path / "a.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
                 "end_header\n0 0 0\n1 2 3\n")
    back = read_ply(p)
    np.testing.assert_array_equal(back.points[1], [1, 2, 3])
    bad = tmp_path / "b.ply"
    bad.write_bytes(b"not a ply")
    with pytest.raises(InputError, match="not a PLY"):
        read_ply(bad)
    xyz, img = _surface()
    good = write_ply(tmp_path / "t.ply", point_cloud(xyz, img))
    trunc = tmp_path / "trunc.ply"
    trunc.write_bytes(good.read_bytes()[:-10])
    with pytest.raises(InputError, match="truncated"):
        read_ply(trunc)


def test_ply_vertices_after_another_element_and_a_non_ascii_comment(tmp_path):
    # PLY files of other tools may put e.g. a camera element first; its bytes must be skipped, not read
    # as vertices (x read as 7.8e-21 before)
    cam = np.array([(1.0, 2.0, 3.0)], dtype=[("px", "<f4"), ("py", "<f4"), ("pz", "<f4")])
    verts = np.array([(1.0, 2.0, 3.0, 10, 20, 30), (4.0, 5.0, 6.0, 40, 50, 60)],
                     dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    head = ("ply\nformat binary_little_endian 1.0\nelement camera 1\nproperty float px\nproperty float py\n"
            "property float pz\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    p = tmp_path / "cam_first.ply"
    p.write_bytes(head.encode() + cam.tobytes() + verts.tobytes())
    back = read_ply(p)
    np.testing.assert_array_equal(back.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(back.colours[1], [40, 50, 60])
    a = tmp_path / "cam_first_ascii.ply"
    a.write_text("ply\nformat ascii 1.0\nelement camera 1\nproperty float px\nelement vertex 1\n"
                 "property float x\nproperty float y\nproperty float z\nend_header\n9\n1 2 3\n")
    np.testing.assert_array_equal(read_ply(a).points, [[1, 2, 3]])
    lists = tmp_path / "list_first.ply"
    lists.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int v\n"
                      b"element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n")
    with pytest.raises(InputError, match="before the vertices holds a list"):
        read_ply(lists)
    # the header is ASCII: an optics or scene name with x or micro signs is escaped, not a crash at the end
    xyz, img = _surface()
    w = write_ply(tmp_path / "u.ply", point_cloud(xyz, img), comment="optics Zeiss 20\u00d7/0.5 \u00b5-lens")
    assert b"comment optics Zeiss 20\\xd7/0.5 \\xb5-lens" in w.read_bytes()[:300]
    assert len(read_ply(w)) == len(point_cloud(xyz, img))


def test_render_top_view_reproduces_the_image():
    """From the top, an orthographic render of a flat cloud is the colour image itself (resampled)."""
    h, w = 40, 40
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    xyz = np.dstack([xx, yy, np.zeros_like(xx)])
    img = np.zeros((h, w, 3))
    img[:, : w // 2, 0] = 1.0  # left half red
    img[:, w // 2 :, 2] = 1.0  # right half blue
    out = render(point_cloud(xyz, img), size=(100, 100), shading=0.0)
    assert out.shape == (100, 100, 3) and out.dtype == np.uint8
    assert out[50, 25].tolist() == [255, 0, 0]
    assert out[50, 75].tolist() == [0, 0, 255]
    assert out[2, 2].tolist() == [255, 255, 255]  # background margin


def test_render_z_buffer_keeps_the_nearest():
    pts = np.array([[0, 0, 5.0], [0, 0, -5.0], [1, 1, 0], [-1, -1, 0]], np.float32)
    col = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 0], [0, 0, 0]], np.uint8)
    out = render(PointCloud(pts, col), size=(21, 21), point_px=0, shading=0.0)
    assert out[10, 10].tolist() == [0, 255, 0]  # z = -5 is nearer the viewer


def test_render_views_and_exaggeration():
    xyz, img = _surface()
    pc = point_cloud(xyz, img)
    views, zx = render_views(pc, size=(64, 80))
    assert set(views) == {"top", "oblique", "side"}
    assert all(v.shape == (64, 80, 3) for v in views.values())
    assert not np.array_equal(views["top"], views["side"])
    from iimdepth.reconstruct import VIEWPOINTS

    for name, (az, el) in VIEWPOINTS.items():  # rendered in threads: each the one-thread render, in order
        np.testing.assert_array_equal(views[name], render(pc, azimuth_deg=az, elevation_deg=el, size=(64, 80),
                                                          z_exaggeration=zx))
    flat = PointCloud(np.array([[0, 0, 0], [100, 100, 1e-3]], np.float32), np.zeros((2, 3), np.uint8))
    assert auto_z_exaggeration(flat) >= 1000
    # depth 5.5 over 29 px: 0.3 x 29 / 5.5 = 1.6, rounded down to the "nice" 1; half the depth: 3.2 -> 2
    assert zx == auto_z_exaggeration(pc) == 1.0
    half = PointCloud((pc.points * np.float32([1, 1, 0.5])).astype(np.float32), pc.colours)
    assert auto_z_exaggeration(half) == 2.0


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: point_cloud(np.zeros((4, 4)), np.zeros((4, 4))), "xyz must be an"),
        (lambda: point_cloud(np.zeros((4, 4, 3)), np.zeros((5, 4))), "image must be"),
        (lambda: point_cloud(np.zeros((4, 4, 3)), np.zeros((4, 4)), mask=np.ones((3, 3))), "mask must be"),
        (lambda: subdivide(np.zeros((4, 4, 3)), np.zeros((4, 4)), levels=7), "levels must be"),
        (lambda: subdivide(np.zeros((4, 4, 3)), np.zeros((4, 4)), edge_threshold=-1), "edge_threshold"),
        (lambda: render("cloud"), "PointCloud"),
        (lambda: PointCloud(np.zeros((3, 3)), np.zeros((3, 3))), "uint8"),
        (lambda: write_ply("/tmp/x.ply", np.zeros((3, 3))), "PointCloud"),
    ],
)
def test_bad_input(call, message):
    with pytest.raises(InputError, match=message):
        call()
