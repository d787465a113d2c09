"""Tests of gdmvs.data.datasets on small fake folders of a textured, tilted plane.

Each fake dataset is rendered analytically (ray-plane intersection) in the
layout of the real one, so the tests can check geometry, not just shapes:
back-projected depths land on the plane, pixel colours match the texture at
that point, and sources agree with the reference.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from gdmvs.data.datasets import (
    DTU_SPLITS,
    BlendedMVSDataset,
    DTUDataset,
    MVSDataset,
    TanksAndTemplesDataset,
    read_scene_list,
)
from gdmvs.errors import InputError, InputTypeError
from gdmvs.io import (
    SceneFormatError,
    load_image,
    save_image,
    write_cam,
    write_mvsnet_scene,
    write_pair,
    write_pfm,
)

PIL_Image = pytest.importorskip("PIL.Image")

H, W = 48, 64
K_IMG = np.array([[56.0, 0.0, 31.7], [0.0, 55.0, 23.2], [0.0, 0.0, 1.0]])
PLANE = (3.0, 0.15, -0.1)  # world z = z0 + a x + b y
WAVE = 1.2  # texture wavelength, world units (about 20 px)


def make_poses(n: int = 5) -> np.ndarray:
    rng = np.random.default_rng(0)
    poses = []
    for i in range(n):
        a = 0.08 * (i - n // 2)
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # small yaw
        centre = np.array([0.35 * (i - n // 2), 0.05 * rng.normal(), 0.05 * rng.normal()])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, -R @ centre
        poses.append(pose)
    return np.stack(poses)


def texture(X: np.ndarray) -> np.ndarray:
    """Smooth RGB in [0.1, 0.9] as a function of the world point, (..., 3) -> (..., 3)."""
    x, y = X[..., 0], X[..., 1]
    k = 2 * np.pi / WAVE
    return np.stack(
        [
            0.5 + 0.4 * np.sin(k * x + 0.3),
            0.5 + 0.4 * np.cos(k * y),
            0.5 + 0.4 * np.sin(k * (x + y)),
        ],
        axis=-1,
    )


def intersect(
    K: np.ndarray, pose: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points and depths (z in the camera) where pixels' rays meet the plane."""
    z0, a, b = PLANE
    rays_c = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T  # z = 1
    R, t = pose[:3, :3], pose[:3, 3]
    centre = -R.T @ t
    rays_w = rays_c @ R  # R^T d for each ray
    n = np.array([-a, -b, 1.0])
    depth = (z0 - n @ centre) / (rays_w @ n)
    return centre + depth[..., None] * rays_w, depth


def render(K: np.ndarray, pose: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    X, depth = intersect(K, pose, u, v)
    image = np.round(texture(X) * 255).astype(np.uint8)
    return image, depth.astype(np.float32)


def bilinear(image: torch.Tensor, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sample a (3, H, W) image at pixel-centre coordinates, (N,) -> (N, 3)."""
    img = image.numpy()
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    out = 0
    for du, dv, wgt in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                        (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):  # fmt: skip
        out = out + img[:, v0 + dv, u0 + du].T * wgt[:, None]
    return np.asarray(out)


def check_sample_geometry(sample: dict, tol_colour: float = 0.06, tol_plane: float = 0.03) -> None:
    """Depth on the plane, colours equal to the texture, sources agreeing with the reference."""
    K = sample["K"].double().numpy()
    poses = sample["poses"].double().numpy()
    images = sample["images"]
    _, h, w = images.shape[1:]
    v, u = np.mgrid[2 : h - 2, 2 : w - 2].astype(np.float64)
    u, v = u.ravel(), v.ravel()
    X, depth_true = intersect(K[0], poses[0], u, v)
    # The reference's colours are the texture where its rays meet the plane (exact K).
    ref_colour = images[0].numpy()[:, v.astype(int), u.astype(int)].T
    np.testing.assert_allclose(ref_colour, texture(X), atol=tol_colour)
    if "depths" in sample:
        d = sample["depths"][0].numpy()[v.astype(int), u.astype(int)]
        assert (d > 0).all()
        np.testing.assert_allclose(d, depth_true, atol=tol_plane)
    # Every source sees the same colour where the point projects.
    for s in range(1, len(K)):
        cam = X @ poses[s, :3, :3].T + poses[s, :3, 3]
        uv = cam @ K[s].T
        us, vs = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        inside = (us > 1) & (us < w - 2) & (vs > 1) & (vs < h - 2)
        assert inside.mean() > 0.25
        got = bilinear(images[s], us[inside], vs[inside])
        # Bilinear sampling of the sinusoids is off by up to 0.01 near their peaks.
        np.testing.assert_allclose(got, ref_colour[inside], atol=2 * tol_colour + 0.012)


def write_plane_scene(folder: Path, n: int = 5, with_depth: bool = True) -> np.ndarray:
    poses = make_poses(n)
    rendered = [render(K_IMG, p, H, W) for p in poses]
    write_mvsnet_scene(
        folder,
        [r[0] for r in rendered],
        K_IMG,
        poses,
        depths=[r[1] for r in rendered] if with_depth else None,
    )
    return poses


# --- MVSNet layout --------------------------------------------------------------------


def test_mvs_dataset_native_size_is_geometrically_exact(tmp_path: Path) -> None:
    write_plane_scene(tmp_path / "plane")
    data = MVSDataset(tmp_path, num_views=3)
    assert len(data) == 5
    sample = data[2]
    assert sample["images"].shape == (3, 3, H, W) and sample["images"].dtype == torch.float32
    assert sample["K"].shape == (3, 3, 3) and sample["poses"].shape == (3, 4, 4)
    assert sample["depths"].shape == (3, H, W) and sample["scene"] == "plane"
    assert sample["view_ids"][0] == 2
    assert 0.0 <= float(sample["images"].min()) and float(sample["images"].max()) <= 1.0
    check_sample_geometry(sample, tol_colour=0.003, tol_plane=1e-5)


@pytest.mark.parametrize(
    ("image_size", "crop"), [((24, 32), None), ((60, 80), (44, 70)), (None, (40, 50))]
)
def test_mvs_dataset_resize_and_crop_keep_geometry(
    tmp_path: Path, image_size: tuple[int, int] | None, crop: tuple[int, int] | None
) -> None:
    write_plane_scene(tmp_path / "plane")
    data = MVSDataset(tmp_path, num_views=3, image_size=image_size, crop=crop)
    sample = data[1]
    out_hw = crop or image_size
    assert tuple(sample["images"].shape[2:]) == out_hw
    assert tuple(sample["depths"].shape[1:]) == out_hw
    check_sample_geometry(sample)


def test_mvs_dataset_wrong_K_would_be_caught(tmp_path: Path) -> None:
    write_plane_scene(tmp_path / "plane")
    sample = MVSDataset(tmp_path, num_views=3, image_size=(24, 32))[1]
    sample["K"][:, :2, 2] -= 0.5  # the classic half-pixel mistake (plain scaling cx' = s cx)
    with pytest.raises(AssertionError):
        check_sample_geometry(sample)


def test_mvs_dataset_collates_and_skips_refs_without_enough_sources(tmp_path: Path) -> None:
    write_plane_scene(tmp_path / "a", n=4)
    write_plane_scene(tmp_path / "b", n=4)
    write_pair(tmp_path / "b" / "pair.txt", {0: [(1, 1.0), (2, 0.5)], 1: [(0, 1.0)]})
    data = MVSDataset(tmp_path, num_views=3)
    assert len(data) == 4 + 1  # b: only view 0 has two sources
    batch = next(iter(DataLoader(data, batch_size=5)))
    assert batch["images"].shape == (5, 3, 3, H, W)
    assert batch["scene"] == ["a", "a", "a", "a", "b"]
    assert MVSDataset(tmp_path, scenes=["b"], num_views=2).scenes[0].name == "b"


def test_mvs_dataset_errors(tmp_path: Path) -> None:
    write_plane_scene(tmp_path / "plane")
    missing = tmp_path / "plane" / "depths" / "00000003.pfm"
    missing.unlink()
    with pytest.raises(SceneFormatError, match="missing depth map") as exc:
        MVSDataset(tmp_path)
    assert str(exc.value).startswith(str(missing))
    data = MVSDataset(tmp_path, depth_dir=None, num_views=2)
    assert "depths" not in data[0]
    with pytest.raises(SceneFormatError, match="missing depth folder"):
        MVSDataset(tmp_path, depth_dir="nope")
    with pytest.raises(InputTypeError):
        MVSDataset(tmp_path, scenes="plane")  # type: ignore[arg-type]
    with pytest.raises(InputError):
        MVSDataset(tmp_path, num_views=1)
    with pytest.raises(InputError, match="crop"):
        MVSDataset(tmp_path, depth_dir=None, crop=(100, 10))[0]
    # One view of another size: named, with the way out.
    other = tmp_path / "plane" / "images" / "00000001.png"
    save_image(other, np.zeros((H, W + 2, 3), np.uint8))
    with pytest.raises(SceneFormatError, match="image_size") as exc:
        data[0]
    assert str(exc.value).startswith(str(other))
    assert data.__class__(tmp_path, depth_dir=None, num_views=2, image_size=(H, W))[0]


def test_mvs_dataset_depth_of_wrong_size(tmp_path: Path) -> None:
    write_plane_scene(tmp_path / "plane")
    bad = tmp_path / "plane" / "depths" / "00000000.pfm"
    write_pfm(bad, np.ones((H // 2, W // 2), np.float32))
    with pytest.raises(SceneFormatError, match="depth map is 24x32") as exc:
        MVSDataset(tmp_path, num_views=2)[0]
    assert str(exc.value).startswith(str(bad))


def test_invalid_depth_becomes_zero(tmp_path: Path) -> None:
    write_plane_scene(tmp_path / "plane")
    d = np.ones((H, W), np.float32)
    d[0, :4] = [np.nan, np.inf, -1.0, 0.0]
    write_pfm(tmp_path / "plane" / "depths" / "00000000.pfm", d)
    depth = MVSDataset(tmp_path, num_views=2)[0]["depths"][0]
    assert depth[0, :5].tolist() == [0.0, 0.0, 0.0, 0.0, 1.0]


# --- DTU --------------------------------------------------------------------------


def write_fake_dtu(root: Path, scan: str = "scan1", raw: bool = False) -> np.ndarray:
    """MVSNet's dtu_training layout, with 48x64 'crops' and 12x16 depth maps."""
    poses = make_poses(5)
    # Best first: the nearest views, the lower id first on ties.
    pairs = {v: [(s, 10.0 - abs(s - v)) for s in sorted(range(5), key=lambda s: (abs(s - v), s))
                 if s != v] for v in range(5)}  # fmt: skip
    write_pair(root / "Cameras" / "pair.txt", pairs)
    K_cam = K_IMG.copy()
    K_cam[:2] /= 4.0  # the stored cams are for the 1/4 depth maps (plain scaling)
    for v, pose in enumerate(poses):
        write_cam(root / "Cameras" / "train" / f"{v:08d}_cam.txt", K_cam, pose)
        image, _ = render(K_IMG, pose, H, W)
        for light in range(7):
            lit = np.clip(image.astype(np.int64) * (4 + light) // 7, 0, 255).astype(np.uint8)
            save_image(
                root / "Rectified" / f"{scan}_train" / f"rect_{v + 1:03d}_{light}_r5000.png", lit
            )
        if raw:
            # Depths_raw: the 2x originals, which images and cams were halved and cropped from.
            top, left = 4, 6
            K_raw = K_IMG.copy()
            K_raw[0, 2] += left
            K_raw[1, 2] += top
            K_raw[:2] *= 2.0
            _, depth = render(K_raw, pose, 2 * (H + 2 * top), 2 * (W + 2 * left))
            write_pfm(root / "Depths_raw" / scan / f"depth_map_{v:04d}.pfm", depth)
        else:
            _, depth = render(K_cam, pose, H // 4, W // 4)
            write_pfm(root / "Depths" / f"{scan}_train" / f"depth_map_{v:04d}.pfm", depth)
    return poses


def test_dtu_layout_lights_cams_and_quarter_depths(tmp_path: Path) -> None:
    poses = write_fake_dtu(tmp_path)
    data = DTUDataset(tmp_path, scenes=["scan1"], num_views=3)
    assert len(data) == 5 * 7
    sample = data[2 * 7 + 5]  # reference view 2, lighting 5
    assert sample["view_ids"].tolist() == [2, 1, 3]
    expect = load_image(tmp_path / "Rectified" / "scan1_train" / "rect_003_5_r5000.png")
    np.testing.assert_allclose(
        sample["images"][0].permute(1, 2, 0).numpy(), expect / 255.0, atol=1e-6
    )
    np.testing.assert_allclose(sample["K"][0].double().numpy(), K_IMG, rtol=1e-6)
    np.testing.assert_allclose(sample["poses"][0].double().numpy(), poses[2], atol=1e-6)
    # The quarter-size depth map on the image grid: image pixel (4i, 4j) and depth
    # pixel (i, j) see the same ray, and pixel (u, v) takes the nearest such one.
    depth = sample["depths"][0].numpy()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    u_near = 4 * np.minimum(np.floor(u / 4 + 0.5), W // 4 - 1)
    v_near = 4 * np.minimum(np.floor(v / 4 + 0.5), H // 4 - 1)
    _, truth = intersect(K_IMG, poses[2], u_near, v_near)
    np.testing.assert_allclose(depth, truth, rtol=1e-5)
    assert not np.allclose(depth, intersect(K_IMG, poses[2], u, v)[1], rtol=1e-5)
    # Lighting 3 alone (unscaled colours): the geometry holds (up to quarter-res depth).
    full = DTUDataset(tmp_path, scenes=["scan1"], num_views=3, lights=[3])
    assert len(full) == 5
    check_sample_geometry(full[2], tol_colour=0.01, tol_plane=0.05)


def test_dtu_raw_depths_are_halved_and_cropped(tmp_path: Path) -> None:
    poses = write_fake_dtu(tmp_path, raw=True)
    data = DTUDataset(tmp_path, scenes=["scan1"], num_views=2, lights=[3], depth_dir="Depths_raw")
    sample = data[1]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    _, truth = intersect(K_IMG, poses[1], u, v)
    np.testing.assert_allclose(sample["depths"][0].numpy(), truth, rtol=1e-5)
    check_sample_geometry(sample, tol_colour=0.01, tol_plane=1e-4)
    resized = DTUDataset(tmp_path, scenes=["scan1"], num_views=3, lights=[3],
                         depth_dir="Depths_raw", image_size=(36, 48), crop=(32, 40))  # fmt: skip
    check_sample_geometry(resized[2])


def test_dtu_splits_and_errors(tmp_path: Path) -> None:
    assert (len(DTU_SPLITS["train"]), len(DTU_SPLITS["val"]), len(DTU_SPLITS["test"])) == (
        79,
        18,
        22,
    )
    assert not set(DTU_SPLITS["train"]) & (set(DTU_SPLITS["val"]) | set(DTU_SPLITS["test"]))
    write_fake_dtu(tmp_path)
    with pytest.raises(SceneFormatError, match="scan2") as exc:
        DTUDataset(tmp_path, scenes=["scan1", "scan2"])
    assert str(exc.value).startswith(str(tmp_path / "Rectified" / "scan2_train"))
    (tmp_path / "Rectified" / "scan1_train" / "rect_004_3_r5000.png").unlink()
    with pytest.raises(SceneFormatError, match="missing image") as exc:
        DTUDataset(tmp_path, scenes=["scan1"])
    assert "rect_004_3_r5000.png" in exc.value.path
    assert len(DTUDataset(tmp_path, scenes=["scan1"], lights=[0, 1], num_views=2)) == 10
    with pytest.raises(InputError):
        DTUDataset(tmp_path, split="training")
    with pytest.raises(InputError):
        DTUDataset(tmp_path, scenes=["scan1"], lights=[7])
    (tmp_path / "Cameras" / "train" / "00000004_cam.txt").unlink()
    with pytest.raises(SceneFormatError, match="view 4") as exc:
        DTUDataset(tmp_path, scenes=["scan1"])
    assert exc.value.path.endswith("00000004_cam.txt")


def test_read_scene_list(tmp_path: Path) -> None:
    (tmp_path / "list.txt").write_text("scan2\n\n  scan6 \n# all\nscan7\n")
    assert read_scene_list(tmp_path / "list.txt") == ["scan2", "scan6", "scan7"]


# --- BlendedMVS and Tanks and Temples ------------------------------------------------


def test_blendedmvs_layout(tmp_path: Path) -> None:
    scene = tmp_path / "5a3ca9cb270f0e3f14d0eddb"
    poses = make_poses(4)
    for v, pose in enumerate(poses):
        image, depth = render(K_IMG, pose, H, W)
        jpg = scene / "blended_images" / f"{v:08d}.jpg"
        jpg.parent.mkdir(parents=True, exist_ok=True)
        PIL_Image.fromarray(image).save(jpg, quality=98, subsampling=0)
        save_image(scene / "blended_images" / f"{v:08d}_masked.jpg", image // 2)
        write_cam(scene / "cams" / f"{v:08d}_cam.txt", K_IMG, pose)
        write_pfm(scene / "rendered_depth_maps" / f"{v:08d}.pfm", depth)
    write_pair(
        scene / "cams" / "pair.txt", {v: [(s, 1.0) for s in range(4) if s != v] for v in range(4)}
    )
    data = BlendedMVSDataset(tmp_path, num_views=3)
    assert len(data) == 4 and data.scenes[0].view_ids == [0, 1, 2, 3]
    sample = data[0]
    assert sample["depths"].shape == (3, H, W)
    check_sample_geometry(sample, tol_colour=0.05, tol_plane=1e-5)  # JPEG


def test_tanks_and_temples_layout_has_no_depth(tmp_path: Path) -> None:
    write_plane_scene(tmp_path / "Family", with_depth=False)
    data = TanksAndTemplesDataset(tmp_path, num_views=4, image_size=(24, 32))
    sample = data[0]
    assert "depths" not in sample and sample["images"].shape == (4, 3, 24, 32)
    check_sample_geometry(sample)
