import numpy as np
import pytest

from cmgpipe.core.data import PointCloud
from cmgpipe.core.errors import InputError
from cmgpipe.core.io import (
    atomic_path,
    is_mesh_file,
    read_cloud,
    read_indices,
    read_mesh,
    write_cloud,
    write_mesh,
    write_normals,
)
from cmgpipe.geometry.shapes import make_shape
from tests.conftest import sphere_points


def test_pointcloud_validates_shapes():
    with pytest.raises(InputError):
        PointCloud(np.zeros((4, 2)))
    with pytest.raises(InputError):
        PointCloud(np.zeros((4, 3)), normals=np.zeros((3, 3)))
    with pytest.raises(InputError):
        PointCloud(np.zeros((4, 3)), indices=[5])
    c = PointCloud(np.arange(12).reshape(4, 3), indices=[1, 3])
    assert c.points.dtype == np.float32
    sub = c.subset(np.array([False, True, True, True]))
    assert sub.indices.tolist() == [0, 2]


def test_ply_roundtrip_keeps_normals(tmp_path):
    p = sphere_points(500)
    write_cloud(tmp_path / "c.ply", PointCloud(p, normals=p))
    c = read_cloud(tmp_path / "c.ply")
    assert np.allclose(c.points, p, atol=1e-6) and np.allclose(c.normals, p, atol=1e-5)


def test_xyz_with_pcpnet_siblings(tmp_path):
    p = sphere_points(300)
    np.savetxt(tmp_path / "s.xyz", p)
    np.savetxt(tmp_path / "s.normals", p)
    np.savetxt(tmp_path / "s.pidx", np.array([0, 5, 7]), fmt="%d")
    c = read_cloud(tmp_path / "s.xyz")
    assert np.allclose(c.gt_normals, p, atol=1e-6)
    assert c.indices.tolist() == [0, 5, 7]


def test_pts_with_count_header_and_six_columns(tmp_path):
    p = sphere_points(50)
    f = tmp_path / "a.pts"
    f.write_text("50\n" + "\n".join(" ".join(f"{v:.6f}" for v in np.r_[x, x]) for x in p))
    c = read_cloud(f)
    assert len(c) == 50 and c.normals is not None


def test_pcd_organized_with_nans_drops_invalid(tmp_path):
    p = sphere_points(100).astype(np.float64)
    p[::10] = np.nan
    lines = [
        "VERSION .7",
        "FIELDS x y z",
        "SIZE 4 4 4",
        "TYPE F F F",
        "COUNT 1 1 1",
        "WIDTH 10",
        "HEIGHT 10",
        "VIEWPOINT 0 0 0 1 0 0 0",
        "POINTS 100",
        "DATA ascii",
    ] + [" ".join(map(str, r)) for r in p]
    f = tmp_path / "o.pcd"
    f.write_text("\n".join(lines) + "\n")
    c = read_cloud(f)
    assert len(c) == 90 and c.meta["dropped_invalid"] == 10
    assert np.array_equal(c.origin, np.zeros(3))  # the sensor position from VIEWPOINT


def test_las_reads_scaled_coordinates(tmp_path):
    laspy = pytest.importorskip("laspy")
    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales = np.array([0.001, 0.001, 0.001])
    hdr.offsets = np.array([1000.0, 2000.0, 0.0])
    las = laspy.LasData(hdr)
    p = sphere_points(200).astype(np.float64) + [1000, 2000, 5]
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    las.write(str(tmp_path / "a.las"))
    c = read_cloud(tmp_path / "a.las")
    assert np.abs(c.world_points() - p).max() < 0.001  # the file's own quantisation
    assert c.offset is not None and np.abs(c.points).max() < 2  # local float32 frame


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off", ".stl"])
def test_mesh_roundtrip_formats(tmp_path, suffix):
    m = make_shape("box")
    write_mesh(tmp_path / f"b{suffix}", m)
    back = read_mesh(tmp_path / f"b{suffix}")
    assert abs(back.face_areas.sum() - m.face_areas.sum()) < 1e-4
    assert is_mesh_file(tmp_path / f"b{suffix}")


def test_bad_inputs_raise_one_line(tmp_path):
    (tmp_path / "e.xyz").write_text("")
    (tmp_path / "nan.xyz").write_text("0 0 0\nnan 1 2\n1 1 1\n")
    (tmp_path / "bad.xyz").write_text("a b c\n")
    (tmp_path / "x.foo").write_text("1 2 3\n")
    for name, msg in [
        ("e.xyz", "empty"),
        ("nan.xyz", "NaN"),
        ("bad.xyz", "numeric"),
        ("x.foo", "unknown"),
        ("missing.ply", "no such file"),
    ]:
        with pytest.raises(InputError, match=msg) as e:
            read_cloud(tmp_path / name)
        assert "\n" not in str(e.value)
    write_cloud(tmp_path / "pc.ply", PointCloud(sphere_points(10)))
    with pytest.raises(InputError, match="no faces"):
        read_mesh(tmp_path / "pc.ply")
    with pytest.raises(InputError):
        read_indices(tmp_path / "none.pidx")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    write_normals(tmp_path / "n.normals", np.eye(3))
    assert np.allclose(np.loadtxt(tmp_path / "n.normals"), np.eye(3))


def test_ply_that_promises_more_vertices_than_it_holds_is_an_error(tmp_path):
    import open3d as o3d

    p = np.random.default_rng(0).random((1000, 3)).astype(np.float32)
    write_cloud(tmp_path / "ok.ply", PointCloud(p))
    data = (tmp_path / "ok.ply").read_bytes()
    (tmp_path / "short.ply").write_bytes(data.replace(b"element vertex 1000", b"element vertex 3000"))
    with pytest.raises(InputError, match="promises 3000 vertices, the file holds data for 1000"):
        read_cloud(tmp_path / "short.ply")
    o3d.io.write_point_cloud(str(tmp_path / "a.ply"), PointCloud(p).to_open3d(), write_ascii=True)
    text = (tmp_path / "a.ply").read_text()
    (tmp_path / "a_short.ply").write_text(text.replace("element vertex 1000", "element vertex 1200"))
    with pytest.raises(InputError, match="promises 1200 vertices, the file holds 1000"):
        read_cloud(tmp_path / "a_short.ply")
    lines = text.splitlines()
    lines[lines.index("end_header") + 5] = "abc 1 2"
    (tmp_path / "a_text.ply").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="not numeric"):
        read_cloud(tmp_path / "a_text.ply")
    assert len(read_cloud(tmp_path / "ok.ply")) == 1000 == len(read_cloud(tmp_path / "a.ply"))


def test_output_sets_replace_each_other_whole(tmp_path):
    from cmgpipe.core.io import atomic_folder

    out = tmp_path / "run"
    names = ("a.txt", "b.txt")
    with atomic_folder(out, names) as tmp:
        (tmp / "a.txt").write_text("1")
        (tmp / "b.txt").write_text("1")
    with pytest.raises(KeyboardInterrupt):  # killed half way through the second set
        with atomic_folder(out, names) as tmp:
            (tmp / "a.txt").write_text("2")
            raise KeyboardInterrupt
    assert (out / "a.txt").read_text() == "1" == (out / "b.txt").read_text()
    (tmp_path / ".run.tmp-stale").mkdir()  # what a kill -9 leaves
    with atomic_folder(out, names) as tmp:
        (tmp / "a.txt").write_text("3")
        (tmp / "b.txt").write_text("3")
    assert (out / "a.txt").read_text() == "3" == (out / "b.txt").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    (out / "user.txt").write_text("keep")  # a folder holding other files is not swapped: its files stay
    with atomic_folder(out, names) as tmp:
        (tmp / "a.txt").write_text("4")
    assert (out / "user.txt").read_text() == "keep" and (out / "a.txt").read_text() == "4"


def test_ply_keeps_float32_float32_and_colours_and_doubles_only_with_an_offset(tmp_path):
    p = sphere_points(500)
    c = PointCloud(p, normals=p, colors=np.random.default_rng(0).random((500, 3)))
    write_cloud(tmp_path / "a.ply", c)
    head = (tmp_path / "a.ply").read_bytes().split(b"end_header")[0]
    assert b"property float x" in head and b"uchar red" in head
    assert (tmp_path / "a.ply").stat().st_size < len(head) + 500 * (24 + 3) + 64  # 4-byte coordinates
    back = read_cloud(tmp_path / "a.ply")
    assert np.array_equal(back.points, p) and np.abs(back.colors - c.colors).max() <= 0.5 / 255 + 1e-6
    far = PointCloud(p, offset=[512_000.0, 4_100_000.0, 0.0])
    write_cloud(tmp_path / "b.ply", far)
    assert b"property double x" in (tmp_path / "b.ply").read_bytes()[:400]
    assert np.abs(read_cloud(tmp_path / "b.ply").world_points() - far.world_points()).max() < 1e-6


def test_point_colours_reach_the_poisson_mesh(tmp_path):
    from cmgpipe.core.data import State
    from cmgpipe.stages.reconstruct import Reconstruct

    p = sphere_points(6000)
    colours = np.where(p[:, 2:3] > 0, [[1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])  # red north, blue south
    state = State(cloud=PointCloud(p, normals=p, colors=colours))
    mesh = Reconstruct(params={"depth": 5}).apply(state).mesh
    v, col = mesh.vertices, mesh.vertex_colors
    far = np.abs(v[:, 2]) > 0.3
    assert np.all(col[far & (v[:, 2] > 0), 0] > 0.9) and np.all(col[far & (v[:, 2] < 0), 2] > 0.9)
    write_mesh(tmp_path / "m.ply", mesh)
    assert b"uchar red" in (tmp_path / "m.ply").read_bytes()[:600]


def test_a_short_binary_pcd_is_an_error_not_a_crash(tmp_path):
    p = sphere_points(64)
    write_cloud(tmp_path / "a.pcd", PointCloud(p, normals=p))
    data = (tmp_path / "a.pcd").read_bytes()
    (tmp_path / "short.pcd").write_bytes(data[: len(data) // 2])  # Open3D's reader ran past the end here
    with pytest.raises(InputError, match="promises 64 points"):
        read_cloud(tmp_path / "short.pcd")
    (tmp_path / "odd.pcd").write_bytes(data.replace(b"SIZE 4 4 4", b"SIZE 4 4 3", 1))
    with pytest.raises(InputError, match="invalid SIZE"):
        read_cloud(tmp_path / "odd.pcd")


def test_an_all_zero_las_rgb_is_no_colour_not_a_black_cloud(tmp_path):
    laspy = pytest.importorskip("laspy")
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    p = sphere_points(100).astype(np.float64)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    las.write(str(tmp_path / "zero.las"))  # point format 3 carries RGB, all zero here
    assert read_cloud(tmp_path / "zero.las").colors is None
    las.red = np.full(100, 65535, np.uint16)
    las.write(str(tmp_path / "red.las"))
    assert np.allclose(read_cloud(tmp_path / "red.las").colors, [1, 0, 0])
