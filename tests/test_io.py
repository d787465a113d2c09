"""Tests of gdmvs.io: exact round trips, pixel conventions, clear errors, atomic writes."""

from __future__ import annotations

import builtins
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gdmvs.errors import InputError
from gdmvs.io import (
    COLMAP_PIXEL_OFFSET,
    ColmapModel,
    DepthLine,
    PlyWriter,
    SceneFormatError,
    atomic_write,
    crop_with_intrinsics,
    detect_format,
    find_colmap_model,
    load_image,
    load_scene,
    read_cam,
    read_colmap_model,
    read_mvsnet_scene,
    read_pair,
    read_pfm,
    read_ply,
    resize_with_intrinsics,
    save_image,
    select_views_colmap,
    select_views_geometric,
    write_cam,
    write_colmap_model,
    write_colmap_text,
    write_mvsnet_scene,
    write_pair,
    write_pfm,
    write_ply,
)
from gdmvs.io import colmap as colmap_module

pycolmap = pytest.importorskip("pycolmap")
PIL_Image = pytest.importorskip("PIL.Image")


# --- helpers -------------------------------------------------------------------


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def random_pose(rng: np.random.Generator) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = random_rotation(rng)
    pose[:3, 3] = rng.normal(size=3) * 3.0
    return pose


def project(K: np.ndarray, pose: np.ndarray, X: np.ndarray) -> np.ndarray:
    cam = pose[:3, :3] @ X + pose[:3, 3]
    uvw = K @ cam
    return uvw[:2] / uvw[2]


def rig_looking_at_origin(n: int, radius: float = 4.0) -> np.ndarray:
    """Cameras on an arc, each looking at the world origin (OpenCV axes)."""
    poses = []
    for a in np.linspace(-0.6, 0.6, n):
        centre = np.array([radius * np.sin(a), 0.3 * a, -radius * np.cos(a)])
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, -R @ centre
        poses.append(pose)
    return np.stack(poses)


def assert_names_file(exc: pytest.ExceptionInfo[SceneFormatError], path: Path) -> None:
    assert str(exc.value).startswith(str(path)), str(exc.value)
    assert exc.value.path == str(path)


K_TEST = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])


# --- atomic writes -----------------------------------------------------------------


def test_atomic_write_keeps_old_content_and_leaves_no_temp(tmp_path: Path) -> None:
    dest = tmp_path / "x.bin"
    dest.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_write(dest) as tmp:
        tmp.write_bytes(b"partial")
        raise RuntimeError("boom")
    assert dest.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin"]


class _FailingFile:
    """A file object whose second write raises, as a disk filling up would."""

    def __init__(self, f: object) -> None:
        self._f, self._writes = f, 0

    def write(self, data: bytes) -> int:
        self._writes += 1
        if self._writes >= 2:
            raise OSError("No space left on device")
        return self._f.write(data)  # type: ignore[attr-defined]

    def __enter__(self) -> _FailingFile:
        return self

    def __exit__(self, *args: object) -> None:
        self._f.close()  # type: ignore[attr-defined]


def _failing_open(*args: object, **kwargs: object) -> _FailingFile:
    return _FailingFile(builtins.open(*args, **kwargs))  # type: ignore[call-overload]


def _failing_write_text(self: Path, data: str, *args: object, **kwargs: object) -> int:
    with builtins.open(self, "w") as f:
        f.write(data[: len(data) // 2])
    raise OSError("No space left on device")


def _failing_pil_save(self: object, fp: object, *args: object, **kwargs: object) -> None:
    with builtins.open(fp, "wb") as f:  # type: ignore[call-overload]
        f.write(b"\x89PNG half")
    raise OSError("No space left on device")


@pytest.mark.parametrize(
    "writer", ["pfm", "ply", "cam", "pair", "image", "colmap", "colmap-own-text"]
)
def test_writers_leave_no_partial_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, writer: str
) -> None:
    names = {"pfm": "d.pfm", "ply": "c.ply", "cam": "0_cam.txt", "pair": "pair.txt",
             "image": "i.png", "colmap": "cameras.txt",
             "colmap-own-text": "cameras.txt"}  # fmt: skip
    dest = tmp_path / names[writer]
    dest.write_bytes(b"previous")
    if writer == "pfm":
        monkeypatch.setattr("gdmvs.io.pfm.open", _failing_open, raising=False)
    elif writer == "ply":
        import plyfile

        def failing_write(self, stream):
            with open(stream, "wb") as f:
                f.write(b"half a cloud")
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(plyfile.PlyData, "write", failing_write)
    elif writer == "image":
        monkeypatch.setattr(PIL_Image.Image, "save", _failing_pil_save)
    elif writer == "colmap" and colmap_module._pycolmap_with_rigs() is not None:

        def failing_model_write(self, folder):
            (Path(folder) / "cameras.txt").write_bytes(b"half a model")
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(pycolmap.Reconstruction, "write_text", failing_model_write)
    else:
        if writer == "colmap-own-text":
            monkeypatch.setattr(colmap_module, "_pycolmap_with_rigs", lambda: None)
        monkeypatch.setattr(Path, "write_text", _failing_write_text)
    with pytest.raises(OSError, match="No space"):
        if writer == "pfm":
            write_pfm(dest, np.ones((4, 4)))
        elif writer == "ply":
            write_ply(dest, np.ones((5, 3)))
        elif writer == "cam":
            write_cam(dest, K_TEST, np.eye(4))
        elif writer == "pair":
            write_pair(dest, {0: [(1, 1.0)], 1: [(0, 1.0)]})
        elif writer == "image":
            save_image(dest, np.zeros((4, 4, 3), np.uint8))
        else:
            write_colmap_text(tmp_path, ["a.png"], K_TEST, np.eye(4)[None])
    assert dest.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == [dest.name]


# --- PFM ------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(5, 7), (3, 4, 3)])
def test_pfm_round_trip_exact(tmp_path: Path, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=shape).astype(np.float32)
    a.flat[0] = np.inf  # invalid depth markers survive
    write_pfm(tmp_path / "a.pfm", a)
    b = read_pfm(tmp_path / "a.pfm")
    assert b.dtype == np.float32 and b.shape == shape
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("endian", ["<", ">"])
def test_pfm_reads_both_byte_orders_bottom_row_first(tmp_path: Path, endian: str) -> None:
    rows = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], dtype=np.float32)  # top row first
    scale = "-1.0" if endian == "<" else "1.0"
    body = np.flipud(rows).astype(endian + "f4").tobytes()  # the spec: bottom row first
    path = tmp_path / "d.pfm"
    path.write_bytes(f"Pf\n3 2\n{scale}\n".encode() + body)
    np.testing.assert_array_equal(read_pfm(path), rows)
    # Our writer stores the bottom row first too, little endian (negative scale).
    write_pfm(path, rows)
    assert path.read_bytes() == b"Pf\n3 2\n-1.0\n" + np.flipud(rows).astype("<f4").tobytes()


def test_pfm_errors_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.pfm"
    path.write_bytes(b"P6\n3 2\n255\n")
    with pytest.raises(SceneFormatError) as exc:
        read_pfm(path)
    assert_names_file(exc, path)
    path.write_bytes(b"Pf\n3 2\n-1.0\n" + b"\0" * 10)
    with pytest.raises(SceneFormatError, match="truncated") as exc:
        read_pfm(path)
    assert_names_file(exc, path)
    with pytest.raises(InputError):
        write_pfm(path, np.ones((2, 2, 2)))


# --- MVSNet cams and pair files --------------------------------------------------


@pytest.mark.parametrize(
    "depth",
    [None, DepthLine(425.0, 2.5), DepthLine(425.0, 2.5, 192), DepthLine(425.1, 2.51, 192, 935.7)],
)
def test_cam_round_trip_exact(tmp_path: Path, depth: DepthLine | None) -> None:
    rng = np.random.default_rng(1)
    fx, fy, cx, cy = rng.uniform(300, 900), rng.uniform(300, 900), rng.uniform(300, 400), 250.3
    K = np.array([[fx, 0.1, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    pose = random_pose(rng)
    write_cam(tmp_path / "00000000_cam.txt", K, pose, depth)
    cam = read_cam(tmp_path / "00000000_cam.txt")
    np.testing.assert_array_equal(cam.K, K)
    np.testing.assert_array_equal(cam.pose, pose)
    assert cam.depth == depth
    lines = (tmp_path / "00000000_cam.txt").read_text().splitlines()
    assert lines[0] == "extrinsic" and lines[6] == "intrinsic"
    if depth is not None:  # line 11, where MVSNet's line-indexed readers look
        assert [float(x) for x in lines[11].split()] == [float(x) for x in depth.values()]


def test_cam_reads_files_as_mvsnet_writes_them(tmp_path: Path) -> None:
    path = tmp_path / "00000007_cam.txt"
    path.write_text(
        "extrinsic\n0.970263 0.00747983 0.241939 -191.02 \n-0.0147429 0.999493 0.0282234 3.28832\n"
        "-0.241605 -0.030951 0.969881 22.5401\n0.0 0.0 0.0 1.0\n\nintrinsic\n361.54 0.0 82.9\n"
        "0.0 360.39 66.38\n0.0 0.0 1.0\n\n425.0 2.5\n\n"
    )
    cam = read_cam(path)
    assert cam.K[0, 0] == 361.54 and cam.pose[0, 3] == -191.02
    assert cam.depth == DepthLine(425.0, 2.5)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n",
         "line 4: expected a number"),
        ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "no 'intrinsic'"),
        ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n5\n",
         "2, 3 or 4 numbers"),
        ("extrinsic\n2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n",
         "not a rotation"),
        ("extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n1 2 3.5\n",
         "DEPTH_NUM"),
    ],
)  # fmt: skip
def test_cam_malformed_names_file(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "00000000_cam.txt"
    path.write_text(text)
    with pytest.raises(SceneFormatError, match=match) as exc:
        read_cam(path)
    assert_names_file(exc, path)


def test_pair_round_trip_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    pairs = {v: [(int(s), float(rng.uniform(0, 1000))) for s in rng.permutation(
        [i for i in range(12) if i != v])[:10]] for v in range(12)}  # fmt: skip
    write_pair(tmp_path / "pair.txt", pairs)
    assert read_pair(tmp_path / "pair.txt") == pairs


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("2\n0\n1 1 5.0\n", "ends early"),
        ("1\n0\n2 1 5.0 x 3.0\n", "line 3: expected a number"),
        ("1\n0\n1 0 5.0\n", "its own source"),
        ("1\n0\n1 1 5.0\n7\n", "unexpected '7'"),
    ],
)
def test_pair_malformed_names_file(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "pair.txt"
    path.write_text(text)
    with pytest.raises(SceneFormatError, match=match) as exc:
        read_pair(path)
    assert_names_file(exc, path)


# --- MVSNet scenes -----------------------------------------------------------------


def _small_scene(root: Path, n: int = 4, with_depth: bool = False) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, size=(n, 12, 16, 3), dtype=np.uint8)
    poses = rig_looking_at_origin(n)
    depths = rng.uniform(1, 5, size=(n, 12, 16)).astype(np.float32) if with_depth else None
    write_mvsnet_scene(root, images, K_TEST, poses, depths=depths)
    return images, poses, depths  # type: ignore[return-value]


def test_mvsnet_scene_round_trip(tmp_path: Path) -> None:
    images, poses, depths = _small_scene(tmp_path, with_depth=True)
    scene = read_mvsnet_scene(tmp_path)
    assert scene.view_ids == [0, 1, 2, 3]
    np.testing.assert_array_equal(scene.poses, poses)
    np.testing.assert_array_equal(scene.K, np.broadcast_to(K_TEST, (4, 3, 3)))
    for i, p in enumerate(scene.image_paths):
        np.testing.assert_array_equal(load_image(p), images[i])  # PNG is lossless
        np.testing.assert_array_equal(read_pfm(tmp_path / "depths" / f"{i:08d}.pfm"), depths[i])
        dl = scene.depth_lines[i]
        assert dl is not None and dl.depth_min == depths[i].min() and dl.depth_num == 192
    # Neighbours on the arc come first, and nobody is its own source.
    assert scene.sources[0][0] == 1 and scene.sources[3][0] == 2
    assert all(i not in s for i, s in enumerate(scene.sources))


def test_mvsnet_scene_with_explicit_pairs_and_ignored_files(tmp_path: Path) -> None:
    poses = rig_looking_at_origin(3)
    write_mvsnet_scene(tmp_path, np.zeros((3, 8, 8, 3), np.uint8), K_TEST, poses,
                       pairs=[[2, 1], [(0, 9.0)], [0]])  # fmt: skip
    (tmp_path / "images" / "00000000_masked.png").write_bytes(b"not read")
    (tmp_path / "images" / "notes.txt").write_text("not a view")
    scene = read_mvsnet_scene(tmp_path)
    assert scene.sources == [[2, 1], [0], [0]]
    assert scene.scores[1] == [9.0]


def test_mvsnet_missing_cams_file_names_it(tmp_path: Path) -> None:
    _small_scene(tmp_path)
    missing = tmp_path / "cams" / "00000002_cam.txt"
    missing.unlink()
    with pytest.raises(SceneFormatError, match=r"00000002\.png") as exc:
        read_mvsnet_scene(tmp_path)
    assert_names_file(exc, missing)


def test_mvsnet_pair_naming_missing_view(tmp_path: Path) -> None:
    _small_scene(tmp_path)
    pair = tmp_path / "pair.txt"
    write_pair(pair, {0: [(1, 1.0), (9, 0.5)], 1: [(0, 1.0)]})
    with pytest.raises(SceneFormatError, match="view 9") as exc:
        read_mvsnet_scene(tmp_path)
    assert_names_file(exc, pair)


def test_mvsnet_lenient_read_leaves_out_only_the_broken_views(tmp_path: Path) -> None:
    _, poses, _ = _small_scene(tmp_path, n=5)
    write_pair(
        tmp_path / "pair.txt",
        {0: [(2, 1.0), (9, 0.5), (1, 0.2)], 1: [(2, 1.0)], 2: [(3, 1.0), (0, 0.5)],
         3: [(2, 1.0)], 4: [(3, 1.0)], 7: [(0, 1.0)]},
    )  # fmt: skip
    cam = tmp_path / "cams" / "00000002_cam.txt"
    cam.unlink()
    mv = read_mvsnet_scene(tmp_path, strict=False)
    assert mv.view_ids == [0, 1, 3, 4]
    np.testing.assert_array_equal(mv.poses, poses[[0, 1, 3, 4]])
    # Sources that were view 2 or had no image are gone; the rest keep their order.
    assert mv.sources == [[1], [], [], [2]]
    assert mv.scores[0] == [0.2]
    reasons = {str(f): r for f, r in mv.skipped}
    assert "no cams file" in reasons[str(tmp_path / "images" / "00000002.png")]
    assert [r for f, r in mv.skipped if f.name == "pair.txt"] == [
        f"names view {v}, which has no image in {tmp_path / 'images'}" for v in (7, 9)
    ]
    scene = load_scene(tmp_path, strict=False)
    assert scene.names == ["00000000.png", "00000001.png", "00000003.png", "00000004.png"]
    assert len(scene.skipped) == 3 and scene.sources == [[1], [], [], [2]]
    # Strict (the default) still refuses the scene, naming the first problem.
    with pytest.raises(SceneFormatError, match="no cams file"):
        load_scene(tmp_path)


def test_mvsnet_missing_pair_and_malformed_cam(tmp_path: Path) -> None:
    _small_scene(tmp_path)
    cam = tmp_path / "cams" / "00000001_cam.txt"
    cam.write_text(cam.read_text().replace("intrinsic\n", "intrinsic\nabc "))
    with pytest.raises(SceneFormatError, match="'abc'") as exc:
        read_mvsnet_scene(tmp_path)
    assert_names_file(exc, cam)
    (tmp_path / "pair.txt").unlink()
    write_cam(cam, K_TEST, np.eye(4))
    with pytest.raises(SceneFormatError, match=r"needs a pair\.txt") as exc:
        read_mvsnet_scene(tmp_path)
    assert_names_file(exc, tmp_path / "pair.txt")


def test_select_views_geometric_prefers_neighbours_with_parallax() -> None:
    poses = np.stack([np.eye(4)] * 4)
    poses[:, 0, 3] = [0.0, -1.0, -1.0, -2.0]  # view 2 duplicates view 1: no parallax
    poses[3, :3, :3] = np.diag([-1.0, 1.0, -1.0])  # view 3 looks backwards
    sel = select_views_geometric(poses, num_src=3)
    assert [j for j, _ in sel[0]] == [1, 2]  # view 3 (facing away) gets no score
    assert [j for j, _ in sel[1]] == [0]  # the duplicate (distance 0) scores 0
    assert all(score > 0 for s in sel for _, score in s)


# --- images ------------------------------------------------------------------------


def test_load_image_converts_to_rgb(tmp_path: Path) -> None:
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    PIL_Image.fromarray(grey).save(tmp_path / "g.png")
    rgba = np.zeros((3, 4, 4), np.uint8)
    rgba[..., 0], rgba[..., 3] = 200, 10
    PIL_Image.fromarray(rgba).save(tmp_path / "a.png")
    PIL_Image.fromarray(grey.astype(np.uint16) * 256).save(tmp_path / "g16.png")
    g = load_image(tmp_path / "g.png")
    assert g.shape == (3, 4, 3) and g.dtype == np.uint8
    np.testing.assert_array_equal(g[..., 1], grey)
    np.testing.assert_array_equal(load_image(tmp_path / "a.png")[..., 0], 200)
    np.testing.assert_array_equal(load_image(tmp_path / "g16.png")[..., 2], grey)


@pytest.mark.parametrize("content", [b"", b"not an image at all", "truncated-png"])
def test_load_image_that_does_not_decode(tmp_path: Path, content: bytes | str) -> None:
    path = tmp_path / "broken.png"
    if content == "truncated-png":
        save_image(path, np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8))
        path.write_bytes(path.read_bytes()[:200])
    else:
        assert isinstance(content, bytes)
        path.write_bytes(content)
    with pytest.raises(SceneFormatError, match="does not decode") as exc:
        load_image(path)
    assert_names_file(exc, path)
    with pytest.raises(FileNotFoundError):
        load_image(tmp_path / "absent.png")


@pytest.mark.parametrize("size", [(24, 32), (96, 128), (60, 100), (30, 50)])
def test_resize_adjusts_K_for_projection_and_pixels(size: tuple[int, int]) -> None:
    h, w = 48, 64
    # A linear ramp in pixel-centre coordinates: resampling filters reproduce it exactly
    # away from the borders, so the resized image reveals the coordinate mapping.
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = (0.7 * u + 0.3 * v + 5.0).astype(np.float32)
    out, K2 = resize_with_intrinsics(ramp, K_TEST, size)
    sy, sx = size[0] / h, size[1] / w
    X = np.array([0.3, -0.2, 2.0])
    u0, v0 = project(K_TEST, np.eye(4), X)
    u1, v1 = project(K2, np.eye(4), X)
    assert u1 == pytest.approx((u0 + 0.5) * sx - 0.5, abs=1e-9)
    assert v1 == pytest.approx((v0 + 0.5) * sy - 0.5, abs=1e-9)
    # The pixel content agrees with the same mapping.
    vv, uu = np.mgrid[0 : size[0], 0 : size[1]]
    u_src, v_src = (uu + 0.5) / sx - 0.5, (vv + 0.5) / sy - 0.5
    inner = (slice(3, size[0] - 3), slice(3, size[1] - 3))
    err = out[inner] - (0.7 * u_src + 0.3 * v_src + 5.0)[inner]
    # Bilinear reproduces a ramp exactly: kornia's antialiasing Gaussian is symmetric,
    # so it leaves a ramp as it is and shifts nothing (the plain u' = s u would shift
    # it by 0.5 (1 / s - 1) px, up to 0.3 px here, i.e. 0.2 in value).
    np.testing.assert_allclose(err, 0.0, atol=2e-3)


def test_resize_nearest_keeps_values_and_rgb_uint8() -> None:
    depth = np.arange(48 * 64, dtype=np.float32).reshape(48, 64)
    out, _ = resize_with_intrinsics(depth, K_TEST, (24, 32), "nearest")
    # Halving: output pixel i spans input edges [2i, 2i + 2]; its centre 2i + 1 starts
    # input pixel 2i + 1, which holds it.
    np.testing.assert_array_equal(out, depth[1::2, 1::2])
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    small, _ = resize_with_intrinsics(rgb, K_TEST, (12, 16), "bicubic")
    assert small.dtype == np.uint8 and small.shape == (12, 16, 3)
    with pytest.raises(InputError):
        resize_with_intrinsics(rgb, K_TEST, (12, 16), "cubic")  # type: ignore[arg-type]


def test_crop_adjusts_K_exactly() -> None:
    img = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    crop, K2 = crop_with_intrinsics(img, K_TEST, (5, 9, 30, 40))
    assert crop.shape == (30, 40, 3)
    np.testing.assert_array_equal(crop[0, 0], img[5, 9])
    X = np.array([-0.1, 0.25, 3.0])
    u0, v0 = project(K_TEST, np.eye(4), X)
    u1, v1 = project(K2, np.eye(4), X)
    assert (u1, v1) == pytest.approx((u0 - 9, v0 - 5), abs=1e-12)
    with pytest.raises(InputError, match="box"):
        crop_with_intrinsics(img, K_TEST, (20, 0, 30, 10))


# --- PLY ---------------------------------------------------------------------------


def test_ply_round_trip_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(50, 3), dtype=np.uint8)
    normals = rng.normal(size=(50, 3)).astype(np.float32)
    write_ply(tmp_path / "a.ply", xyz, rgb, normals)
    cloud = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(cloud["xyz"], xyz)
    np.testing.assert_array_equal(cloud["rgb"], rgb)
    np.testing.assert_array_equal(cloud["normals"], normals)
    assert b"format binary_little_endian 1.0" in (tmp_path / "a.ply").read_bytes()[:100]
    write_ply(tmp_path / "b.ply", xyz)
    assert set(read_ply(tmp_path / "b.ply")) == {"xyz"}
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)))
    assert read_ply(tmp_path / "e.ply")["xyz"].shape == (0, 3)


def test_ply_reads_ascii_and_big_endian(tmp_path: Path) -> None:
    path = tmp_path / "a.ply"
    path.write_text(
        "ply\nformat ascii 1.0\ncomment by hand\nelement vertex 2\nproperty float x\n"
        "property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
        "property uchar blue\nelement face 0\nproperty list uchar int vertex_indices\n"
        "end_header\n1 2 3 255 0 10\n-1.5 0 2e1 0 128 255\n"
    )
    cloud = read_ply(path)
    np.testing.assert_array_equal(cloud["xyz"], [[1, 2, 3], [-1.5, 0, 20]])
    np.testing.assert_array_equal(cloud["rgb"], [[255, 0, 10], [0, 128, 255]])
    big = tmp_path / "b.ply"
    header = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty double x\n" \
             b"property double y\nproperty double z\nend_header\n"  # fmt: skip
    big.write_bytes(header + np.array([1.0, 2.0, 3.0], ">f8").tobytes())
    np.testing.assert_array_equal(read_ply(big)["xyz"], [[1, 2, 3]])
    big.write_bytes(header + b"\0" * 7)
    with pytest.raises(SceneFormatError, match="truncated") as exc:
        read_ply(big)
    assert_names_file(exc, big)


# --- COLMAP ------------------------------------------------------------------------


def _colmap_scene(folder: Path, n: int = 5, n_points: int = 60) -> dict[str, object]:
    rng = np.random.default_rng(5)
    poses = rig_looking_at_origin(n)
    poses[:, :3, 3] += rng.normal(scale=0.05, size=(n, 3))
    K = np.stack([K_TEST] * n)
    K[:, 0, 0] += rng.uniform(0, 10, n)
    K[:, 1, 2] += rng.uniform(-1, 1, n)
    X = rng.uniform(-0.6, 0.6, size=(n_points, 3))
    names = [f"img_{i:02d}.png" for i in range(n)]
    write_colmap_text(folder, names, K, poses, X, image_size=(48, 64))
    return {"names": names, "K": K, "poses": poses, "X": X}


def test_colmap_text_round_trip_through_pycolmap(tmp_path: Path) -> None:
    truth = _colmap_scene(tmp_path / "sparse" / "0")
    model = read_colmap_model(tmp_path)
    assert model.path == tmp_path / "sparse" / "0"
    assert model.names == truth["names"]
    np.testing.assert_allclose(model.K, truth["K"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(model.poses, truth["poses"], atol=1e-9, rtol=0)
    assert (model.sizes == [48, 64]).all()
    # Binary models read the same.
    rec = pycolmap.Reconstruction(tmp_path / "sparse" / "0")
    (tmp_path / "bin").mkdir()
    rec.write_binary(tmp_path / "bin")
    binary = read_colmap_model(tmp_path / "bin")
    np.testing.assert_allclose(binary.poses, model.poses, atol=1e-12)
    np.testing.assert_array_equal(binary.K, model.K)
    assert [len(p) for p in binary.point_ids] == [len(p) for p in model.point_ids]


def test_colmap_pixel_convention_matches_pycolmap_projection(tmp_path: Path) -> None:
    truth = _colmap_scene(tmp_path)
    model = read_colmap_model(tmp_path)
    rec = pycolmap.Reconstruction(tmp_path)
    X = np.asarray(truth["X"])
    for i, name in enumerate(model.names):
        im = rec.find_image_with_name(name)
        cam = rec.cameras[im.camera_id]
        for pid in model.point_ids[i][:5]:
            xyz = X[pid - 1]
            colmap_uv = cam.img_from_cam(model.poses[i, :3, :3] @ xyz + model.poses[i, :3, 3])
            ours = project(model.K[i], model.poses[i], xyz)
            np.testing.assert_allclose(ours, np.ravel(colmap_uv) - COLMAP_PIXEL_OFFSET, atol=1e-9)
    assert all(len(p) > 10 for p in model.point_ids)


@pytest.mark.skipif(
    not hasattr(pycolmap.Reconstruction, "add_camera_with_trivial_rig"), reason="pycolmap < 3.12"
)
def test_colmap_image_centre_becomes_pixel_centre_convention(tmp_path: Path) -> None:
    # COLMAP puts the default principal point at the image centre, (W / 2, H / 2) in its
    # coordinates; with integer coordinates at pixel centres that centre is (W - 1) / 2.
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 100.0, 64, 48)
    assert (cam.principal_point_x, cam.principal_point_y) == (32.0, 24.0)
    rec.add_camera_with_trivial_rig(cam)
    image = pycolmap.Image(name="a.png", camera_id=1, image_id=1)
    rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    rec.write_text(tmp_path)
    model = read_colmap_model(tmp_path)
    assert model.K[0, :2, 2].tolist() == [31.5, 23.5]
    np.testing.assert_array_equal(model.poses[0], np.eye(4))


@pytest.mark.parametrize(
    ("model_name", "params"),
    [("OPENCV", "60 62 32 24 0.01 -0.002 0 0"), ("RADIAL", "60 32 24 0.01 0.001")],
)
def test_colmap_distorted_camera_is_refused(tmp_path: Path, model_name: str, params: str) -> None:
    _colmap_scene(tmp_path, n=2, n_points=5)
    cams = tmp_path / "cameras.txt"
    lines = cams.read_text().splitlines()
    lines[-1] = f"2 {model_name} 64 48 {params}"
    cams.write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneFormatError, match=model_name) as exc:
        read_colmap_model(tmp_path)
    assert_names_file(exc, cams)
    assert "image_undistorter" in str(exc.value)


def test_colmap_missing_and_unreadable_models(tmp_path: Path) -> None:
    with pytest.raises(SceneFormatError) as exc:
        find_colmap_model(tmp_path)
    assert_names_file(exc, tmp_path)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 64 48 not numbers\n")
    (tmp_path / "images.txt").write_text("")
    (tmp_path / "points3D.txt").write_text("")
    with pytest.raises(SceneFormatError, match="pycolmap cannot read") as exc:
        read_colmap_model(tmp_path)
    assert_names_file(exc, tmp_path)


def test_cam_from_world_method_or_property() -> None:
    m = np.hstack([random_rotation(np.random.default_rng(0)), [[1.0], [2.0], [3.0]]])
    rigid = SimpleNamespace(matrix=lambda: m)
    new_style = SimpleNamespace(cam_from_world=lambda: rigid)  # pycolmap >= 3.12: a method
    old_style = SimpleNamespace(cam_from_world=rigid)  # before: a property
    for image in (new_style, old_style):
        pose = colmap_module._cam_from_world(image)
        np.testing.assert_array_equal(pose[:3], m)
        np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])


def _brute_force_scores(
    m: ColmapModel, theta0: float = 5.0, s1: float = 1.0, s2: float = 10.0
) -> np.ndarray:
    """MVSNet's colmap2mvsnet calc_score, written as plainly as it is there."""
    n = len(m.names)
    centres = [-p[:3, :3].T @ p[:3, 3] for p in m.poses]
    xyz = {int(pid): x for pid, x in zip(m.point3d_ids, m.xyz, strict=True)}
    score = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            shared = set(m.point_ids[i].tolist()) & set(m.point_ids[j].tolist())
            for pid in shared:
                a, b = centres[i] - xyz[pid], centres[j] - xyz[pid]
                cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
                theta = np.degrees(np.arccos(np.clip(cos, -1, 1)))
                sigma = s1 if theta <= theta0 else s2
                score[i, j] += np.exp(-((theta - theta0) ** 2) / (2 * sigma**2))
    return score


def test_select_views_colmap_matches_colmap2mvsnet_score(tmp_path: Path) -> None:
    _colmap_scene(tmp_path, n=6, n_points=40)
    model = read_colmap_model(tmp_path)
    ref = _brute_force_scores(model)
    sel = select_views_colmap(model, num_src=3)
    for i, chosen in enumerate(sel):
        assert len(chosen) == 3
        js = [j for j, _ in chosen]
        assert i not in js
        np.testing.assert_allclose([s for _, s in chosen], ref[i, js], rtol=1e-10)
        assert [s for _, s in chosen] == sorted((s for _, s in chosen), reverse=True)
        assert min(s for _, s in chosen) >= np.sort(ref[i])[-3] - 1e-12


# --- scenes ------------------------------------------------------------------------


def test_detect_format_and_load_scene_mvsnet(tmp_path: Path) -> None:
    _small_scene(tmp_path, n=6)
    assert detect_format(tmp_path) == "mvsnet"
    scene = load_scene(tmp_path, num_src=2)
    full = read_mvsnet_scene(tmp_path)
    assert scene.sources == [s[:2] for s in full.sources]
    assert scene.names[0] == "00000000.png" and scene.K.shape == (6, 3, 3)
    assert scene.K.dtype == np.float64 and not scene.K.flags.writeable
    with pytest.raises(InputError):
        load_scene(tmp_path, num_src=0)


def test_load_scene_colmap(tmp_path: Path) -> None:
    truth = _colmap_scene(tmp_path / "sparse")
    assert detect_format(tmp_path) == "colmap"
    with pytest.raises(SceneFormatError, match="missing") as exc:
        load_scene(tmp_path)
    assert_names_file(exc, tmp_path / "images" / "img_00.png")
    for name in truth["names"]:  # type: ignore[attr-defined]
        save_image(tmp_path / "images" / name, np.zeros((48, 64, 3), np.uint8))
    scene = load_scene(tmp_path, "colmap", num_src=2)
    np.testing.assert_allclose(scene.poses, truth["poses"], atol=1e-9)
    model = read_colmap_model(tmp_path)
    assert scene.sources == [[j for j, _ in s] for s in select_views_colmap(model, 2)]
    assert scene.image_paths[0] == tmp_path / "images" / "img_00.png"


def test_load_scene_colmap_without_points_uses_geometry(tmp_path: Path) -> None:
    poses = rig_looking_at_origin(4)
    names = [f"{i}.png" for i in range(4)]
    write_colmap_text(tmp_path / "sparse" / "0", names, K_TEST, poses)
    for name in names:
        save_image(tmp_path / "images" / name, np.zeros((4, 4, 3), np.uint8))
    scene = load_scene(tmp_path, num_src=1)
    expect = [[j for j, _ in s] for s in select_views_geometric(poses, 1)]
    assert scene.sources == expect
    assert scene.sources[0] == [1] and scene.sources[3] == [2]


def test_detect_format_neither(tmp_path: Path) -> None:
    (tmp_path / "stuff").mkdir()
    with pytest.raises(SceneFormatError, match="neither") as exc:
        detect_format(tmp_path)
    assert_names_file(exc, tmp_path)
    with pytest.raises(FileNotFoundError):
        detect_format(tmp_path / "absent")


def test_colmap_quaternions_match_scipy_including_half_turns():
    from scipy.spatial.transform import Rotation

    from gdmvs.io.colmap import _rotmat_to_qvec

    rng = np.random.default_rng(3)
    mats = [random_rotation(rng) for _ in range(50)]
    mats += [np.diag(d) for d in ([1.0, -1, -1], [-1.0, 1, -1], [-1.0, -1, 1], [1.0, 1, 1])]
    for R in mats:
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        want = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        got = _rotmat_to_qvec(R)
        # q and -q are the same rotation; at w = 0 either sign is COLMAP-valid.
        assert np.allclose(got, want, atol=1e-9) or (abs(w) < 1e-9 and np.allclose(got, -want))


def test_ply_reads_list_properties_and_any_element_order(tmp_path: Path) -> None:
    path = tmp_path / "mesh.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
        "element vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "property list uchar float extra\nend_header\n3 0 1 2\n"
        "0 0 0 1 5.0\n1 0 0 2 5.0 6.0\n0 1 0 0\n"
    )
    cloud = read_ply(path)
    np.testing.assert_array_equal(cloud["xyz"], [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert set(cloud) == {"xyz"}


def test_resize_antialiases_when_shrinking() -> None:
    # A one-pixel checkerboard shrunk 4x: without a low-pass filter first, bilinear
    # sampling aliases it into a pattern of full contrast; kornia's Gaussian leaves grey.
    v, u = np.mgrid[0:64, 0:96]
    board = ((u + v) % 2).astype(np.float32)
    for resample in ("bilinear", "bicubic", "box"):
        out, _ = resize_with_intrinsics(board, K_TEST, (16, 24), resample)  # type: ignore[arg-type]
        inner = out[2:-2, 2:-2]
        assert abs(inner.mean() - 0.5) < 0.01 and inner.std() < 0.02, resample
    # uint8 RGB comes back as uint8, rounded, with the same size and channel count.
    rgb = np.repeat((board * 255).astype(np.uint8)[..., None], 3, axis=2)
    small, _ = resize_with_intrinsics(rgb, K_TEST, (16, 24))
    assert small.dtype == np.uint8 and small.shape == (16, 24, 3)
    assert np.abs(small[2:-2, 2:-2].astype(int) - 128).max() <= 6


def test_resize_rejects_unknown_filter_even_at_same_size() -> None:
    with pytest.raises(InputError, match="resample"):
        resize_with_intrinsics(np.zeros((4, 4)), K_TEST, (4, 4), "cubic")  # type: ignore[arg-type]


def test_ply_writer_in_chunks_equals_one_write(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(1000, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (1000, 3), dtype=np.uint8)
    nrm = rng.normal(size=(1000, 3)).astype(np.float32)
    write_ply(tmp_path / "one.ply", xyz, rgb, nrm)
    with PlyWriter(tmp_path / "chunks.ply", rgb=True, normals=True) as ply:
        for a, b in [(0, 1), (1, 1), (1, 400), (400, 1000)]:  # an empty chunk too
            ply.write(xyz[a:b], rgb[a:b], nrm[a:b])
    assert ply.count == 1000
    assert (tmp_path / "chunks.ply").read_bytes() == (tmp_path / "one.ply").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chunks.ply", "one.ply"]


def test_ply_writer_leaves_nothing_on_failure(tmp_path: Path) -> None:
    path = tmp_path / "c.ply"
    with pytest.raises(InputError, match="rgb"), PlyWriter(path, rgb=True) as ply:
        ply.write(np.zeros((2, 3)), np.zeros((2, 3), np.uint8))
        ply.write(np.zeros((2, 3)))  # colours were declared
    assert list(tmp_path.iterdir()) == []
    write_ply(path, np.ones((1, 3)))
    with pytest.raises(InputError, match="xyz"), PlyWriter(path) as ply:
        ply.write(np.full((1, 3), np.nan))
    assert read_ply(path)["xyz"].tolist() == [[1.0, 1.0, 1.0]]  # the old file stays
    assert [p.name for p in tmp_path.iterdir()] == ["c.ply"]
    with pytest.raises(InputError, match="normals"), PlyWriter(path) as ply:
        ply.write(np.zeros((1, 3)), normals=np.zeros((1, 3)))  # not declared


@pytest.mark.parametrize("binary", [False, True])
def test_write_colmap_model_through_pycolmap_reads_back(tmp_path: Path, binary: bool) -> None:
    if colmap_module._pycolmap_with_rigs() is None:
        pytest.skip("pycolmap without the rig/frame API (< 3.12)")
    truth = _colmap_scene(tmp_path / "text")  # the hand-written text files of the same scene
    with_hole = np.concatenate([truth["X"], [[0.0, 0.0, -50.0]], truth["X"][:3]])  # seen by none
    folder = tmp_path / "model"
    write_colmap_model(folder, truth["names"], truth["K"], truth["poses"], with_hole,
                       image_size=(48, 64), binary=binary)  # fmt: skip
    suffix = ".bin" if binary else ".txt"
    assert {"cameras", "images", "points3D"} <= {p.stem for p in folder.glob(f"*{suffix}")}
    model = read_colmap_model(folder)
    np.testing.assert_allclose(model.K, truth["K"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(model.poses, truth["poses"], atol=1e-9, rtol=0)
    assert model.names == truth["names"] and (model.sizes == [48, 64]).all()
    # Point ids are 1 + the row, the unseen point is left out, the others keep their xyz.
    n = len(truth["X"])
    assert n + 1 not in model.point3d_ids and n + 2 in model.point3d_ids
    np.testing.assert_allclose(model.xyz, with_hole[model.point3d_ids - 1], atol=1e-12)
    text = read_colmap_model(tmp_path / "text")
    for ours, theirs in zip(model.point_ids, text.point_ids, strict=True):
        assert set(theirs) <= set(ours)
    # Writing the other format over it leaves one model, not a mix.
    write_colmap_model(folder, truth["names"], truth["K"], truth["poses"], binary=not binary)
    assert not list(folder.glob(f"*{suffix}"))
    assert len(read_colmap_model(folder).point3d_ids) == 0


def test_write_colmap_model_without_pycolmap(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(colmap_module, "_pycolmap_with_rigs", lambda: None)
    truth = _colmap_scene(tmp_path / "a")
    with pytest.raises(ImportError, match="pycolmap"):
        write_colmap_model(tmp_path / "b", truth["names"], truth["K"], truth["poses"], binary=True)
    write_colmap_model(tmp_path / "b", truth["names"], truth["K"], truth["poses"], truth["X"],
                       image_size=(48, 64))  # fmt: skip
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == [
        "cameras.txt", "images.txt", "points3D.txt"
    ]  # fmt: skip
    monkeypatch.undo()
    np.testing.assert_allclose(
        read_colmap_model(tmp_path / "b").poses, truth["poses"], atol=1e-9, rtol=0
    )


def test_colmap_program_reads_the_binary_model(tmp_path: Path, colmap: str) -> None:
    truth = _colmap_scene(tmp_path / "unused")
    write_colmap_model(tmp_path / "bin", truth["names"], truth["K"], truth["poses"], truth["X"],
                       image_size=(48, 64), binary=True)  # fmt: skip
    (tmp_path / "txt").mkdir()
    subprocess.run(
        [colmap, "model_converter", "--input_path", str(tmp_path / "bin"),
         "--output_path", str(tmp_path / "txt"), "--output_type", "TXT"],
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    back = read_colmap_model(tmp_path / "txt")
    np.testing.assert_allclose(back.poses, truth["poses"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(back.K, truth["K"], atol=1e-9, rtol=0)
    assert len(back.point3d_ids) == len(truth["X"])
