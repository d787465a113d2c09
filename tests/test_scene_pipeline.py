"""Scenes in, point clouds out: gdmvs.scene_depth and the depth / fuse / eval commands."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gdmvs import GDPoseMVS, preset, save_model
from gdmvs.api import DepthPredictor
from gdmvs.cli import main
from gdmvs.data.synthetic import render_scene
from gdmvs.errors import InputError
from gdmvs.fusion import fuse_depth_maps
from gdmvs.io import (
    PlyWriter,
    load_image,
    load_scene,
    read_pfm,
    read_ply,
    resize_with_intrinsics,
    save_image,
    write_colmap_text,
    write_mvsnet_scene,
    write_pfm,
)
from gdmvs.metrics import DEPTH_METRIC_KEYS, pointcloud_metrics
from gdmvs.scene_depth import (
    SceneDepthError,
    estimate_scene_depths,
    evaluate_depth_maps,
    fuse_scene,
    shard_views,
    view_key,
)

pytest.importorskip("PIL.Image")
pytest.importorskip("pycolmap")
pytest.importorskip("scipy")

H, W, V = 64, 80, 5
ITERS = (2, 1)  # the network's quality is not under test here: keep it quick
SRC = Path(__file__).resolve().parents[1] / "src"


# --- fixtures -------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth():
    return render_scene(3, H, W, num_views=V, rig="ring", scale=1.0)


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "small.safetensors"
    net = GDPoseMVS(preset("small"))
    save_model(net, path, metadata={"purpose": "tests"})
    return path


def _images(s) -> np.ndarray:
    return (s.images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)


def _back_project(s, v: int, step: int = 1) -> np.ndarray:
    """World points of view ``v``'s ground-truth depth, every ``step``-th pixel, row-major."""
    d = s.depths[v].double().numpy()[::step, ::step]
    rows, cols = np.mgrid[0 : d.shape[0] * step : step, 0 : d.shape[1] * step : step]
    pix = np.stack([cols, rows, np.ones_like(cols)], -1).reshape(-1, 3).astype(np.float64)
    X = (pix @ np.linalg.inv(s.K[v].double().numpy()).T) * d.reshape(-1, 1)
    P = s.poses[v].double().numpy()
    return (X - P[:3, 3]) @ P[:3, :3]  # R^T (X - t)


def _world_points(s, step: int = 1) -> np.ndarray:
    """The ground-truth surface: every view's depth, back-projected."""
    return np.concatenate([_back_project(s, v, step) for v in range(len(s.depths))])


def _covisible_points(s, min_views: int) -> np.ndarray:
    """Ground-truth points that at least ``min_views`` other views see (nearest-pixel z test).

    Fusion can only recover these: a surface no source sees cannot be checked.
    """
    K, P, D = s.K.double().numpy(), s.poses.double().numpy(), s.depths.double().numpy()
    h, w = D.shape[1:]
    out = []
    for v in range(len(D)):
        X = _back_project(s, v)
        seen = np.zeros(len(X), dtype=int)
        for u in range(len(D)):
            if u == v:
                continue
            Xu = X @ P[u, :3, :3].T + P[u, :3, 3]
            z = Xu[:, 2]
            uv = Xu @ K[u].T
            with np.errstate(divide="ignore", invalid="ignore"):
                x, y = np.round(uv[:, 0] / z), np.round(uv[:, 1] / z)
            ok = (z > 0) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
            d = np.zeros_like(z)
            d[ok] = D[u][y[ok].astype(int), x[ok].astype(int)]
            seen += ok & (np.abs(d - z) < 0.02 * z)
        out.append(X[seen >= min_views])
    return np.concatenate(out)


def make_scene(root: Path, s, layout: str) -> Path:
    """Write ``s`` as an MVSNet scene (with GT depths/) or a COLMAP workspace."""
    images = _images(s)
    K, poses = s.K.double().numpy(), s.poses.double().numpy()
    if layout == "mvsnet":
        write_mvsnet_scene(root, images, K, poses, depths=s.depths.numpy())
        return root
    from gdmvs.io import save_image

    names = [f"img_{i}.png" for i in range(len(images))]
    for name, img in zip(names, images, strict=True):
        save_image(root / "images" / name, img)
    write_colmap_text(root / "sparse", names, K, poses, _world_points(s, 8), image_size=(H, W))
    return root


@pytest.fixture(params=["mvsnet", "colmap"])
def scene(request, tmp_path, synth) -> Path:
    return make_scene(tmp_path / request.param, synth, request.param)


@pytest.fixture
def mvsnet_scene(tmp_path, synth) -> Path:
    return make_scene(tmp_path / "mvsnet", synth, "mvsnet")


def run_depth(scene_dir: Path, out: Path, weights: Path, **kw) -> list[str]:
    kw.setdefault("iters", ITERS)
    return estimate_scene_depths(
        scene_dir, out, weights=weights, device="cpu", progress=False, **kw
    )


def files_of(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


def count_calls(monkeypatch, fail_after: int | None = None) -> list[tuple[int, ...]]:
    """Wrap DepthPredictor.__call__: record the reference's shape; raise after some calls."""
    calls: list[tuple[int, ...]] = []
    original = DepthPredictor.__call__

    def wrapper(self, ref, *args, **kwargs):
        if fail_after is not None and len(calls) >= fail_after:
            raise RuntimeError("simulated crash")
        calls.append(tuple(np.asarray(ref).shape))
        return original(self, ref, *args, **kwargs)

    monkeypatch.setattr(DepthPredictor, "__call__", wrapper)
    return calls


# --- depth for every view --------------------------------------------------------


def test_every_view_gets_depth_confidence_and_preview(scene, tmp_path, weights):
    out = tmp_path / "out"
    names = run_depth(scene, out, weights)
    expected = load_scene(scene).names
    assert names == expected
    for name in expected:
        key = view_key(name)
        depth = read_pfm(out / "depth" / f"{key}.pfm")
        conf = read_pfm(out / "confidence" / f"{key}.pfm")
        preview = load_image(out / "preview" / f"{key}.png")
        mask = load_image(out / "mask" / f"{key}.png")[..., 0]
        assert depth.shape == conf.shape == mask.shape == (H, W)
        assert preview.shape == (H, W, 3)
        seen = mask == 255
        assert set(np.unique(mask)) <= {0, 255} and seen.mean() > 0.5
        # Validity travels with the depth: positive where seen, 0 where no source sees.
        assert np.isfinite(depth).all() and (depth[seen] > 0).all() and (depth[~seen] == 0).all()
        assert ((conf >= 0) & (conf <= 1)).all()
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]


def test_refined_runs_write_normals_and_record_the_refinement(mvsnet_scene, tmp_path, weights):
    from gdmvs.scene_depth import read_colmap_array, write_colmap_workspace

    out = tmp_path / "out"
    run_depth(mvsnet_scene, out, weights)
    K = load_scene(mvsnet_scene).K
    for v in range(V):
        n = read_pfm(out / "normal" / f"{v:08d}.pfm")
        seen = load_image(out / "mask" / f"{v:08d}.png")[..., 0] == 255
        assert n.shape == (H, W, 3) and (n[~seen] == 0).all()
        assert np.allclose(np.linalg.norm(n[seen], axis=-1), 1, atol=1e-4)
        # Facing the camera: against the pixel's viewing ray.
        rays = np.stack([*np.meshgrid(np.arange(W), np.arange(H)), np.ones((H, W))], -1)
        rays = rays @ np.linalg.inv(K[v]).T
        assert ((n * rays).sum(-1)[seen] < 0).all()
        meta = json.loads((out / "meta" / f"{v:08d}.json").read_text())
        assert meta["settings"]["refine"] == "patchmatch"
    # The COLMAP workspace carries the refinement's normals where the depth is kept.
    ws = tmp_path / "ws"
    names = write_colmap_workspace(mvsnet_scene, out, ws)
    n0 = read_colmap_array(ws / "stereo" / "normal_maps" / f"{names[0]}.geometric.bin")
    d0 = read_colmap_array(ws / "stereo" / "depth_maps" / f"{names[0]}.geometric.bin")
    want = np.where(d0[..., None] > 0, read_pfm(out / "normal" / "00000000.pfm"), 0)
    np.testing.assert_allclose(n0, want, atol=1e-6)
    # The network's own output: a different setting, so every view is redone, without normals.
    assert len(run_depth(mvsnet_scene, out, weights, refine=None)) == V
    assert not list((out / "normal").glob("*.pfm"))
    meta = json.loads((out / "meta" / "00000000.json").read_text())
    assert meta["settings"]["refine"] is None
    with pytest.raises(InputError, match="refine"):
        run_depth(mvsnet_scene, tmp_path / "bad", weights, refine="sgbm")
    assert not (tmp_path / "bad").exists()


def test_max_size_runs_smaller_and_writes_the_input_resolution(
    mvsnet_scene, tmp_path, weights, monkeypatch
):
    calls = count_calls(monkeypatch)
    run_depth(mvsnet_scene, tmp_path / "out", weights, max_size=40)
    assert calls == [(32, 40, 3)] * V
    for v in range(V):
        assert read_pfm(tmp_path / "out" / "depth" / f"{v:08d}.pfm").shape == (H, W)
        assert read_pfm(tmp_path / "out" / "confidence" / f"{v:08d}.pfm").shape == (H, W)
        assert load_image(tmp_path / "out" / "preview" / f"{v:08d}.png").shape == (H, W, 3)
    with pytest.raises(InputError, match="max_size"):
        run_depth(mvsnet_scene, tmp_path / "out2", weights, max_size=8)


def test_interrupted_run_resumes_to_the_same_files(mvsnet_scene, tmp_path, weights, monkeypatch):
    clean = tmp_path / "clean"
    run_depth(mvsnet_scene, clean, weights)

    resumed = tmp_path / "resumed"
    with monkeypatch.context() as m:
        count_calls(m, fail_after=2)
        with pytest.raises(RuntimeError, match="simulated crash"):
            run_depth(mvsnet_scene, resumed, weights)
    done = sorted(p.name for p in (resumed / "depth").iterdir())
    assert done == ["00000000.pfm", "00000001.pfm"]
    assert not [p for p in resumed.rglob("*") if ".tmp" in p.name]
    # What SIGKILL would leave and atomic_write cannot clean up: temporary files of the
    # view being written, and a preview written before its depth.
    for folder, suffix in (("preview", ".png"), ("depth", ".pfm"), ("meta", ".json")):
        (resumed / folder).mkdir(exist_ok=True)
        (resumed / folder / f".00000002.a1b2c3d4e5f6.tmp{suffix}").write_bytes(b"half")
    (resumed / "preview" / "00000002.png").write_bytes(b"stale")

    names = run_depth(mvsnet_scene, resumed, weights)
    assert names == [f"{v:08d}.png" for v in range(2, V)]
    assert files_of(resumed) == files_of(clean)


def test_rerun_skips_finished_views(mvsnet_scene, tmp_path, weights, monkeypatch):
    out = tmp_path / "out"
    run_depth(mvsnet_scene, out, weights)
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    calls = count_calls(monkeypatch)
    assert run_depth(mvsnet_scene, out, weights) == []
    assert calls == []
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == mtimes

    # A view missing its confidence (or depth) is redone; a missing preview is redrawn.
    (out / "confidence" / "00000003.pfm").unlink()
    preview = (out / "preview" / "00000001.png").read_bytes()
    (out / "preview" / "00000001.png").unlink()
    assert run_depth(mvsnet_scene, out, weights) == ["00000003.png"]
    assert len(calls) == 1
    assert (out / "preview" / "00000001.png").read_bytes() == preview


def test_changed_cameras_or_images_redo_the_views_that_use_them(
    mvsnet_scene, tmp_path, weights, monkeypatch
):
    out = tmp_path / "out"
    run_depth(mvsnet_scene, out, weights, num_src=1)
    sources = load_scene(mvsnet_scene, num_src=1).sources
    record = json.loads((out / "meta" / "00000002.json").read_text())
    assert record["sources"] == [f"{sources[2][0]:08d}.png"] and len(record["inputs"]) == 64
    calls = count_calls(monkeypatch)
    assert run_depth(mvsnet_scene, out, weights, num_src=1) == [] and calls == []

    # SfM ran again: view 3's camera moved. Its own depth and every view using it are redone.
    cam = mvsnet_scene / "cams" / "00000003_cam.txt"
    lines = cam.read_text().splitlines()
    k = lines.index("extrinsic") + 1
    row = lines[k].split()
    row[3] = repr(float(row[3]) + 0.01)
    lines[k] = " ".join(row)
    cam.write_text("\n".join(lines) + "\n")
    users = sorted({3} | {v for v in range(V) if 3 in sources[v]})
    with pytest.warns(UserWarning, match=rf"{len(users)} view\(s\) redone: their cameras"):
        redone = run_depth(mvsnet_scene, out, weights, num_src=1)
    assert redone == [f"{v:08d}.png" for v in users]
    # An edited image: the same.
    image = mvsnet_scene / "images" / "00000000.png"
    save_image(image, 255 - load_image(image))
    users = sorted({0} | {v for v in range(V) if 0 in sources[v]})
    with pytest.warns(UserWarning, match="00000000.png"):
        assert run_depth(mvsnet_scene, out, weights, num_src=1) == [f"{v:08d}.png" for v in users]
    assert run_depth(mvsnet_scene, out, weights, num_src=1) == []


def test_other_settings_redo_the_views_and_overwrite_redoes_all(
    mvsnet_scene, tmp_path, weights, monkeypatch
):
    out = tmp_path / "out"
    run_depth(mvsnet_scene, out, weights)
    record = json.loads((out / "meta" / "00000002.json").read_text())
    assert record["image"] == "00000002.png" and record["settings"]["iters"] == list(ITERS)
    assert len(record["settings"]["weights_sha256"]) == 64
    calls = count_calls(monkeypatch)
    # Other iterations: every view is redone, not silently reused.
    assert estimate_scene_depths(
        mvsnet_scene, out, weights=weights, device="cpu", iters=(1, 1), progress=False
    ) == [f"{v:08d}.png" for v in range(V)]
    # Other weights: redone too.
    torch.manual_seed(5)
    other = tmp_path / "other.safetensors"
    save_model(GDPoseMVS(preset("small")), other)
    assert len(run_depth(mvsnet_scene, out, other)) == V
    assert run_depth(mvsnet_scene, out, other) == []
    n = len(calls)
    assert (
        len(
            estimate_scene_depths(
                mvsnet_scene,
                out,
                weights=other,
                device="cpu",
                iters=ITERS,
                progress=False,
                overwrite=True,
            )
        )
        == V
    )
    assert len(calls) == n + V
    # Another precision: redone, and recorded.
    args = ["depth", str(mvsnet_scene), "--out", str(out), "--weights", str(other)]
    args += ["--device", "cpu", "--iters", *map(str, ITERS), "--no-progress"]
    assert main([*args, "--dtype", "bfloat16"]) == 0
    assert len(calls) == n + 2 * V
    record = json.loads((out / "meta" / "00000002.json").read_text())
    assert record["settings"]["dtype"] == "bfloat16"


def test_a_camera_that_does_not_fit_its_image_fails_that_view_only(
    tmp_path, synth, weights, capsys
):
    root = make_scene(tmp_path / "mvsnet", synth, "mvsnet")
    cam = root / "cams" / "00000001_cam.txt"
    lines = cam.read_text().splitlines()
    k = lines.index("intrinsic") + 1
    fx, _, cx = lines[k].split()
    lines[k] = f"{fx} 0 {4 * float(cx)}"  # the camera of an image 4x as wide
    cam.write_text("\n".join(lines) + "\n")
    args = ["depth", str(root), "--out", str(tmp_path / "out"), "--weights", str(weights)]
    code = main([*args, "--device", "cpu", "--iters", "1", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1
    assert "00000001" in err and "principal point" in err and "outside it" in err
    # The other views are written, without view 1 as a source.
    written = sorted(p.stem for p in (tmp_path / "out" / "depth").glob("*.pfm"))
    assert written == [f"{v:08d}" for v in range(V) if v != 1]
    with pytest.raises(SceneDepthError) as info:
        estimate_scene_depths(
            root, tmp_path / "out2", weights=weights, device="cpu", iters=(1, 1), progress=False
        )
    assert info.value.failed and all("principal point" in r for _, r in info.value.failed)
    assert sorted(view_key(n) for n in info.value.written) == written


def test_an_image_of_another_size_than_its_colmap_camera_fails_that_view(tmp_path, synth, weights):
    pytest.importorskip("pycolmap")
    root = make_scene(tmp_path / "colmap", synth, "colmap")
    image = root / "images" / "img_2.png"
    h, w = round(0.8 * H), round(0.8 * W)  # shrunk, with the principal point still on it
    small, _ = resize_with_intrinsics(load_image(image), np.eye(3), (h, w))
    save_image(image, small)  # the model still says H x W
    with pytest.raises(SceneDepthError) as info:
        run_depth(root, tmp_path / "out", weights)
    ((name, reason),) = info.value.failed
    assert name == "img_2.png"
    assert f"the image is {w}x{h} but its camera was calibrated on {W}x{H}" in reason
    assert len(info.value.written) == V - 1


def test_shards_cover_every_view_once(mvsnet_scene, tmp_path, weights, monkeypatch):
    out = tmp_path / "out"
    a = run_depth(mvsnet_scene, out, weights, shard=(0, 2))
    b = run_depth(mvsnet_scene, out, weights, shard=(1, 2))
    assert a == ["00000000.png", "00000002.png", "00000004.png"]
    assert b == ["00000001.png", "00000003.png"]
    assert sorted(p.name for p in (out / "depth").iterdir()) == [f"{v:08d}.pfm" for v in range(V)]

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert shard_views(V) == [1, 3]
    assert shard_views(V, (0, 1)) == list(range(V))
    with pytest.raises(InputError, match="shard"):
        shard_views(V, (2, 2))


def test_view_key_keeps_subfolders_and_refuses_escapes():
    assert view_key("a/b/c.jpg") == "a/b/c"
    with pytest.raises(InputError):
        view_key("../x.png")


# --- clear errors through the CLI ------------------------------------------------


def _break_cams(root: Path) -> str:
    (root / "cams" / "00000002_cam.txt").unlink()
    return "00000002_cam.txt"


def _break_pair(root: Path) -> str:
    (root / "images" / "00000004.png").unlink()
    return "pair.txt"


def _break_image(root: Path) -> str:
    (root / "images" / "00000001.png").write_bytes(b"not a png at all")
    return "00000001.png"


def _break_colmap_camera(root: Path) -> str:
    cams = root / "sparse" / "cameras.txt"
    lines = [
        line if line.startswith("#") else line.replace(" PINHOLE ", " OPENCV ") + " 0 0 0 0"
        for line in cams.read_text().splitlines()
    ]
    cams.write_text("\n".join(lines) + "\n")
    return "cameras.txt"


@pytest.mark.parametrize(
    ("layout", "breaker"),
    [
        ("mvsnet", _break_cams),
        ("mvsnet", _break_pair),
        ("mvsnet", _break_image),
        ("colmap", _break_colmap_camera),
    ],
)
def test_malformed_scene_gives_a_clear_error(
    layout, breaker, tmp_path, synth, weights, capsys, recwarn
):
    root = make_scene(tmp_path / layout, synth, layout)
    culprit = breaker(root)
    args = ["depth", str(root), "--out", str(tmp_path / "out"), "--weights", str(weights)]
    code = main([*args, "--device", "cpu", "--iters", "1", "1", "--no-progress"])
    err = capsys.readouterr().err
    if breaker is not _break_colmap_camera:
        # One bad view (its image, its cams file, or pair.txt naming a view without an
        # image) does not abort the run: the rest are written, the exit code says so.
        assert code == 1, err
        assert err.startswith("gdmvs depth: 1 view(s) failed and were skipped"), err
        assert culprit in err
        assert len(list((tmp_path / "out" / "depth").glob("*.pfm"))) == len(synth.images) - 1
        if breaker is _break_pair:
            assert "names view 4, which has no image" in err
        if breaker is not _break_image:
            return
        # Every other view uses it as a source: one warning, naming it, not one per view.
        skipped = [str(w.message) for w in recwarn if "as a source" in str(w.message)]
        assert len(skipped) == 1 and skipped[0].startswith(f"{culprit}: "), skipped
        # A failed view does not cancel the COLMAP workspace of the others.
        ws = tmp_path / "ws"
        assert (
            main([*args, "--iters", "1", "1", "--no-progress", "--colmap-workspace", str(ws)]) == 1
        )
        out, err = capsys.readouterr()
        assert f"of {len(synth.images) - 1} views" in out
        assert f"the workspace lacks the failed views: {culprit}" in err
        assert "1 view(s) failed" in err
        maps = sorted(p.name for p in (ws / "stereo" / "depth_maps").iterdir())
        assert len(maps) == len(synth.images) - 1 and f"{culprit}.geometric.bin" not in maps
        return
    assert code == 2
    assert err.startswith("gdmvs depth: error: ")
    assert culprit in err
    if breaker is _break_colmap_camera:
        assert "OPENCV" in err and "undistort" in err


def test_missing_scene_folder_is_an_error_not_a_traceback(tmp_path, capsys):
    assert main(["depth", str(tmp_path / "nope"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gdmvs depth: error: ") and "nope" in err


def test_threads_option_sets_torchs_threads_and_refuses_nonsense(mvsnet_scene, tmp_path, capsys):
    before = torch.get_num_threads()
    ply = str(tmp_path / "c.ply")
    args = ["fuse", str(mvsnet_scene), str(mvsnet_scene / "depths"), "--out", ply, "--no-progress"]
    try:
        assert main([*args, "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    for bad in ("0", "-2", "two"):
        with pytest.raises(SystemExit) as exc:
            main([*args, "--threads", bad])
        assert exc.value.code == 2
    assert "--threads" in capsys.readouterr().err


def test_bad_shard_argument_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["depth", str(tmp_path), "--out", str(tmp_path), "--shard", "3/2"])
    assert exc.value.code == 2
    assert "i/n" in capsys.readouterr().err


def test_python_m_gdmvs_depth(mvsnet_scene, tmp_path, weights):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(SRC)}
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "gdmvs", "depth", str(mvsnet_scene), "--out", str(out)]
    cmd += ["--weights", str(weights), "--device", "cpu", "--iters", "1", "1", "--shard", "1/2"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "wrote 2 depth maps" in res.stdout
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["00000001.pfm", "00000003.pfm"]
    assert sorted(p.name for p in (out / "normal").iterdir()) == ["00000001.pfm", "00000003.pfm"]


def test_gdmvs_depth_refine_none_writes_the_networks_output(mvsnet_scene, tmp_path, weights):
    out = tmp_path / "out"
    args = ["depth", str(mvsnet_scene), "--out", str(out), "--weights", str(weights)]
    args += ["--device", "cpu", "--iters", "1", "1", "--no-progress", "--refine", "none"]
    assert main(args) == 0
    assert not (out / "normal").exists()
    meta = json.loads((out / "meta" / "00000000.json").read_text())
    assert meta["settings"]["refine"] is None


# --- fusion ----------------------------------------------------------------------


def _check_cloud(xyz: np.ndarray, s, min_consistent: int) -> None:
    """Fused points lie on the surface and cover what enough views see.

    Cameras stand 2 to 5 units from the objects (scale 1) and a pixel spans
    about 0.03 at 80 px wide; a 0.25 px slip of the principal point would
    move points by about 0.01. Coarser depth maps get proportionally more room.
    """
    coarse = W / s.depths.shape[-1]
    acc = pointcloud_metrics(xyz, _world_points(s), downsample=None, max_dist=1.0)
    comp = pointcloud_metrics(
        xyz, _covisible_points(s, min_consistent), downsample=None, max_dist=1.0
    )
    assert acc["accuracy"] < 5e-3 * coarse, acc
    assert comp["completeness"] < 1e-2 * coarse, comp


def test_fusing_ground_truth_depth_recovers_the_surface(scene, tmp_path, synth):
    depth_dir = scene / "depths"
    if not depth_dir.is_dir():  # COLMAP: put the GT depths where estimate would
        for v, name in enumerate(load_scene(scene).names):
            write_pfm(tmp_path / "gt" / "depth" / f"{view_key(name)}.pfm", synth.depths[v].numpy())
        depth_dir = tmp_path / "gt"
    ply = tmp_path / "cloud.ply"
    fused = fuse_scene(scene, depth_dir, ply, min_consistent=2, progress=False)
    data = read_ply(ply)
    assert fused.path == ply and len(fused) > 0.5 * V * H * W
    assert data["xyz"].shape == (len(fused), 3) and data["rgb"].shape == (len(fused), 3)
    assert "normals" not in data
    _check_cloud(data["xyz"], synth, min_consistent=2)
    # The streamed file holds what the in-memory fusion gives, point for point.
    cams = load_scene(scene, num_src=10)
    whole = fuse_depth_maps(
        [synth.depths[v].numpy() for v in range(V)],
        [load_image(p) for p in cams.image_paths],
        cams.K,
        cams.poses,
        dict(enumerate(cams.sources)),
        min_consistent=2,
        max_reproj_px=2.0,  # fuse_scene's defaults, not gdmvs.fusion's classic ones
        max_rel_depth=0.02,
        progress=False,
    )
    np.testing.assert_allclose(data["xyz"], whole.xyz, atol=1e-4)
    np.testing.assert_array_equal(data["rgb"], whole.rgb)
    assert fused.points_per_view == {v: int((whole.view_index == v).sum()) for v in range(V)}


def test_fusing_depth_at_another_resolution(mvsnet_scene, tmp_path):
    # The same scene rendered at half size: exact depth maps for the halved cameras.
    half = render_scene(3, H // 2, W // 2, num_views=V, rig="ring", scale=1.0)
    for v in range(V):
        write_pfm(tmp_path / "half" / f"{v:08d}.pfm", half.depths[v].numpy())
    fused = fuse_scene(
        mvsnet_scene, tmp_path / "half", tmp_path / "c.ply", min_consistent=2, progress=False
    )
    assert len(fused) > 0.5 * V * (H // 2) * (W // 2)
    _check_cloud(read_ply(fused.path)["xyz"], half, min_consistent=2)


def test_fuse_reads_confidence_and_writes_normals(mvsnet_scene, tmp_path, synth):
    out = tmp_path / "out"
    for v in range(V):
        write_pfm(out / "depth" / f"{v:08d}.pfm", synth.depths[v].numpy())
        write_pfm(out / "confidence" / f"{v:08d}.pfm", np.full((H, W), 0.0 if v == 0 else 0.9))
    ply = tmp_path / "c.ply"
    fused = fuse_scene(
        mvsnet_scene, out, ply, min_consistent=1, min_confidence=0.5, normals=True, progress=False
    )
    assert fused.normals and fused.points_per_view[0] == 0
    assert all(fused.points_per_view[v] > 0 for v in range(1, V))
    normals = read_ply(ply)["normals"]
    assert normals.shape == (len(fused), 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)


def test_fuse_with_nothing_consistent_writes_an_empty_cloud(mvsnet_scene, tmp_path):
    # Every view has V - 1 sources, so demanding V consistent ones keeps nothing.
    ply = tmp_path / "empty.ply"
    fused = fuse_scene(mvsnet_scene, mvsnet_scene / "depths", ply, min_consistent=V, progress=False)
    assert len(fused) == 0
    assert read_ply(ply)["xyz"].shape == (0, 3)


def test_fuse_cli(mvsnet_scene, tmp_path, capsys):
    ply = tmp_path / "c.ply"
    args = ["fuse", str(mvsnet_scene), str(mvsnet_scene / "depths"), "--out", str(ply)]
    assert main([*args, "--min-consistent", "2", "--normals", "--no-progress"]) == 0
    assert "points to" in capsys.readouterr().out
    assert read_ply(ply)["xyz"].shape[0] > 0

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["fuse", str(mvsnet_scene), str(empty), "--out", str(ply), "--no-progress"]) == 2
    assert "no depth map for any view" in capsys.readouterr().err
    assert main([*args, "--min-confidence", "0.5", "--no-progress"]) == 2
    assert "confidence" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("missing", "command", "extra"),
    [
        ("plyfile", "fuse", "gdmvs[io]"),
        ("scipy", "eval", "gdmvs[eval]"),
        ("matplotlib", "demo", "gdmvs[io]"),
    ],
)
def test_a_missing_extra_is_said_before_any_work(
    missing, command, extra, mvsnet_scene, tmp_path, monkeypatch, capsys
):
    import gdmvs.demo
    import gdmvs.scene_depth

    def no_work(*args, **kwargs):
        raise AssertionError("work started before the dependency check")

    monkeypatch.setattr(gdmvs.scene_depth, "iter_fused_clouds", no_work)
    monkeypatch.setattr(gdmvs.scene_depth, "load_scene", no_work)
    monkeypatch.setattr(gdmvs.demo, "render_scene", no_work)
    monkeypatch.setitem(sys.modules, missing, None)  # import now raises ImportError
    ply = str(tmp_path / "c.ply")
    argv = {
        "fuse": ["fuse", str(mvsnet_scene), str(mvsnet_scene / "depths"), "--out", ply],
        "eval": ["eval", "--cloud", ply, "--gt", ply],
        "demo": ["demo", "--out", str(tmp_path / "demo")],
    }[command]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"gdmvs {command}: error: ") and missing in err and extra in err, err
    assert not (tmp_path / "c.ply").exists() and not (tmp_path / "demo").exists()
    # The library says it as early: a PLY writer, before any vertex; the demo, before rendering.
    if command == "fuse":
        with pytest.raises(ImportError, match="plyfile"):
            PlyWriter(ply)
        assert not list(tmp_path.glob("c*"))  # no file, no temporary
    if command == "demo":
        with pytest.raises(ImportError, match="matplotlib"):
            gdmvs.demo.run_demo(tmp_path / "demo")


# --- evaluation ------------------------------------------------------------------


def test_eval_depth_maps_perfect_for_ground_truth(mvsnet_scene, capsys):
    depths = str(mvsnet_scene / "depths")
    assert main(["eval", "--depth", depths, "--gt", depths]) == 0
    out = capsys.readouterr().out
    header, *rows = out.strip().splitlines()
    assert header.split() == ["view", *DEPTH_METRIC_KEYS]
    mean = next(r for r in rows if r.startswith("mean")).split()[1:]
    values = dict(zip(DEPTH_METRIC_KEYS, map(float, mean), strict=True))
    assert values["abs_rel"] == values["rmse"] == values["mae"] == 0.0
    assert values["delta_1.05"] == values["delta_1.25"] == 1.0
    assert f"{V} depth maps scored" in out


def test_evaluate_depth_maps_scores_by_name(tmp_path):
    write_pfm(tmp_path / "gt" / "a.pfm", np.full((4, 6), 2.0))
    write_pfm(tmp_path / "gt" / "b.pfm", np.full((4, 6), 2.0))
    write_pfm(tmp_path / "pred" / "depth" / "a.pfm", np.full((2, 3), 2.5))  # other size
    res = evaluate_depth_maps(tmp_path / "pred", tmp_path / "gt")
    assert list(res) == ["a"]
    assert res["a"]["abs_rel"] == pytest.approx(0.25)


def test_eval_cloud_perfect_for_ground_truth(tmp_path, synth, capsys):
    from gdmvs.io import write_ply

    ply = tmp_path / "gt.ply"
    write_ply(ply, _world_points(synth, 4))
    assert main(["eval", "--cloud", str(ply), "--gt", str(ply), "--threshold", "0.01"]) == 0
    lines = dict(line.split() for line in capsys.readouterr().out.strip().splitlines())
    assert float(lines["accuracy"]) == float(lines["completeness"]) == 0.0
    assert float(lines["overall"]) == 0.0
    assert float(lines["fscore"]) == 1.0


def test_eval_json_and_dtu_style_names(tmp_path, capsys):
    for v in range(3):
        write_pfm(tmp_path / "gt" / f"{v:08d}.pfm", np.full((4, 6), 2.0))
        write_pfm(tmp_path / "pred" / f"depth_map_{v:04d}.pfm", np.full((4, 6), 2.0 + v))
    res = evaluate_depth_maps(tmp_path / "pred", tmp_path / "gt")
    assert list(res) == ["0", "1", "2"]
    assert [round(r["abs_rel"], 6) for r in res.values()] == [0.0, 0.5, 1.0]
    assert (
        main(["eval", "--depth", str(tmp_path / "pred"), "--gt", str(tmp_path / "gt"), "--json"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["count"] == 3 and out["mean"]["abs_rel"] == pytest.approx(0.5)
    assert out["views"]["2"]["abs_rel"] == pytest.approx(1.0)


def test_eval_cloud_with_dtu_masks_and_outlier_discard(tmp_path, capsys):
    from scipy.io import savemat

    from gdmvs.io import write_ply
    from gdmvs.metrics import dtu_ground_plane, dtu_observation_mask, pointcloud_metrics

    g = np.random.default_rng(0)
    gt = g.uniform(0, 10, (2000, 3))
    pred = gt + np.array([0.0, 0.0, 0.1])
    pred[:100] += [0.0, 0.0, 50.0]  # far outliers
    # Observed: the voxels of x < 5 (1-unit voxels over [0, 10]^3).
    obs = np.zeros((10, 10, 10), bool)
    obs[:5] = True
    savemat(
        tmp_path / "ObsMask1_10.mat",
        {"ObsMask": obs, "BB": np.array([[0, 0, 0], [10, 10, 10.0]]), "Res": 1.0},
    )
    savemat(tmp_path / "Plane1.mat", {"P": np.array([[0.0], [0.0], [1.0], [-5.0]])})  # z > 5
    inside = dtu_observation_mask(tmp_path / "ObsMask1_10.mat")(pred)
    np.testing.assert_array_equal(inside, (pred[:, 0] < 5) & (pred[:, 2] < 10))
    above = dtu_ground_plane(tmp_path / "Plane1.mat")(gt)
    np.testing.assert_array_equal(above, gt[:, 2] > 5)
    write_ply(tmp_path / "pred.ply", pred)
    write_ply(tmp_path / "gt.ply", gt)
    args = [
        "eval",
        "--cloud",
        str(tmp_path / "pred.ply"),
        "--gt",
        str(tmp_path / "gt.ply"),
        "--json",
    ]
    assert (
        main(
            [
                *args,
                "--obs-mask",
                str(tmp_path / "ObsMask1_10.mat"),
                "--ground-plane",
                str(tmp_path / "Plane1.mat"),
                "--outliers",
                "discard",
            ]
        )
        == 0
    )
    got = json.loads(capsys.readouterr().out)
    want = pointcloud_metrics(pred, gt, obs_mask=inside, gt_mask=above, outliers="discard")
    assert got["accuracy"] == pytest.approx(want["accuracy"])
    assert got["completeness"] == pytest.approx(want["completeness"])
    # The outliers lie outside the observed box (z > 10): accuracy is at most the 0.1 offset,
    # while capping them at 20 (no mask) costs 100 / 2000 * 20 = 1 at least.
    assert 0.05 < got["accuracy"] <= 0.1 + 1e-9
    # The library and the CLI share the default: no thinning.
    assert main(args) == 0
    plain = json.loads(capsys.readouterr().out)
    assert plain["accuracy"] == pytest.approx(pointcloud_metrics(pred, gt)["accuracy"])
    assert plain["accuracy"] > 1.0


def _gt_output(root: Path, scene_dir: Path, synth) -> Path:
    """An output folder as `gdmvs depth` writes it, holding the ground-truth depth."""
    for v, name in enumerate(load_scene(scene_dir).names):
        key = view_key(name)
        write_pfm(root / "depth" / f"{key}.pfm", synth.depths[v].numpy())
        write_pfm(root / "confidence" / f"{key}.pfm", np.ones((H, W), np.float32))
    return root


def test_colmap_arrays_round_trip_in_colmaps_layout(tmp_path):
    from gdmvs.scene_depth import read_colmap_array, write_colmap_array

    a = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "a.bin", a)
    raw = (tmp_path / "a.bin").read_bytes()
    assert raw.startswith(b"7&5&3&")
    # Column fastest, then row, then channel (COLMAP's Mat layout).
    body = np.frombuffer(raw[len(b"7&5&3&") :], "<f4")
    assert body[1] == a[0, 1, 0] and body[7] == a[1, 0, 0] and body[35] == a[0, 0, 1]
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "a.bin"), a)
    write_colmap_array(tmp_path / "d.bin", a[..., 0])
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "d.bin"), a[..., 0])


def test_colmap_dense_workspace_round_trip_and_stereo_fusion(tmp_path, synth, colmap):
    from gdmvs.io import read_colmap_model
    from gdmvs.scene_depth import read_colmap_array, write_colmap_workspace

    scene_dir = make_scene(tmp_path / "mvsnet", synth, "mvsnet")
    out = _gt_output(tmp_path / "out", scene_dir, synth)
    # One pixel no source sees, one of low confidence: both become 0 in the workspace.
    mask = np.full((H, W), 255, np.uint8)
    mask[3, 4] = 0
    save_image(out / "mask" / "00000000.png", mask)
    conf = np.ones((H, W), np.float32)
    conf[5, 6] = 0.1
    write_pfm(out / "confidence" / "00000001.pfm", conf)
    ws = tmp_path / "ws"
    names = write_colmap_workspace(scene_dir, out, ws, min_confidence=0.5)
    assert names == [f"{v:08d}.png" for v in range(V)]
    for v, name in enumerate(names):
        d = read_colmap_array(ws / "stereo" / "depth_maps" / f"{name}.geometric.bin")
        n = read_colmap_array(ws / "stereo" / "normal_maps" / f"{name}.geometric.bin")
        assert d.shape == (H, W) and n.shape == (H, W, 3)
        want = synth.depths[v].numpy().copy()
        if v == 0:
            want[3, 4] = 0
        if v == 1:
            want[5, 6] = 0
        np.testing.assert_array_equal(d, want)
        length = np.linalg.norm(n, axis=-1)
        assert np.allclose(length[d > 0][length[d > 0] > 0], 1, atol=1e-5)
        assert (ws / "images" / name).read_bytes() == (scene_dir / "images" / name).read_bytes()
    model = read_colmap_model(ws / "sparse")
    # The workspace's cameras follow COLMAP's dense code (integer pixel coordinates), so
    # the sparse reader, which undoes COLMAP's +0.5, sees principal points 0.5 lower.
    K = synth.K.double().numpy().copy()
    K[:, :2, 2] -= 0.5
    np.testing.assert_allclose(model.K, K, atol=1e-6)
    np.testing.assert_allclose(model.poses, synth.poses.double().numpy(), atol=1e-5)
    assert (ws / "stereo" / "fusion.cfg").read_text().split() == names

    fused = tmp_path / "fused.ply"
    cloud = _stereo_fusion(colmap, ws, fused, "--StereoFusion.min_num_pixels", "3")
    assert len(cloud) > 1000
    m = pointcloud_metrics(cloud, _world_points(synth, 1), threshold=0.01)
    # Ground-truth depth in, so COLMAP's fused points lie on the true surface, up to its
    # fusion's own 1% depth tolerance (depths here are about 4). With COLMAP's sparse
    # +0.5 principal point in the workspace, accuracy was 0.022 and precision 0.05.
    assert m["accuracy"] < 0.01 and m["precision"] > 0.7

    # COLMAP's Poisson mesher runs on it. Its default trim (10) left no face of a
    # 12,000-point cloud of 8 views, so the docs (and this test) use 5 (docs/quickstart.md).
    mesh = tmp_path / "meshed-poisson.ply"
    cmd = [colmap, "poisson_mesher", "--input_path", str(fused), "--output_path", str(mesh)]
    cmd += ["--PoissonMeshing.trim", "5", "--PoissonMeshing.depth", "8"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    ply = read_ply(mesh)
    assert len(ply["xyz"]) > 500
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(_world_points(synth, 1)).query(ply["xyz"])
    assert np.median(dist) < 0.05  # on the true surface (depths about 4), up to smoothing


def _stereo_fusion(colmap: str, ws: Path, ply: Path, *options: str) -> np.ndarray:
    """``colmap stereo_fusion`` on a workspace (COLMAP's defaults but ``options``); its points."""
    cmd = [colmap, "stereo_fusion", "--workspace_path", str(ws), "--workspace_format", "COLMAP"]
    cmd += ["--input_type", "geometric", "--output_path", str(ply), *options]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    return read_ply(ply)["xyz"]


@pytest.mark.slow
def test_colmap_stereo_fusion_keeps_the_network_depth_with_plane_fit_normals(tmp_path, colmap):
    """The network's own depth (bundled weights, no refinement) through COLMAP's fusion.

    With normals from central differences of that depth, COLMAP's 10 degree normal
    check kept 602 points of this scene; the plane-fit normals keep about 5,500
    (docs/design.md#normals-for-colmap).
    """
    from gdmvs.geometry import depth_normals
    from gdmvs.scene_depth import read_colmap_array, write_colmap_array, write_colmap_workspace

    s = render_scene(11, 240, 320, num_views=8, rig="ring", photo_textures=True)
    scene_dir = tmp_path / "scene"
    write_mvsnet_scene(scene_dir, _images(s), s.K.double().numpy(), s.poses.double().numpy())
    out = tmp_path / "out"
    estimate_scene_depths(scene_dir, out, refine=None, progress=False)
    assert not (out / "normal").exists()  # the network writes no normals: they are derived
    ws = tmp_path / "ws"
    names = write_colmap_workspace(scene_dir, out, ws)
    cloud = _stereo_fusion(colmap, ws, tmp_path / "fused.ply")
    m = pointcloud_metrics(cloud, _world_points(s, 4), threshold=0.01 * float(s.depths.mean()))
    assert len(cloud) > 4000 and m["precision"] > 0.8, (len(cloud), m)
    # The same depth with central-difference normals: COLMAP keeps a fraction.
    for v, name in enumerate(names):
        d = read_colmap_array(ws / "stereo" / "depth_maps" / f"{name}.geometric.bin")
        n = depth_normals(torch.from_numpy(d.astype(np.float64)), s.K[v].double()).numpy()
        write_colmap_array(ws / "stereo" / "normal_maps" / f"{name}.geometric.bin", n)
    assert len(_stereo_fusion(colmap, ws, tmp_path / "plain.ply")) < len(cloud) / 3


def _quickstart_sfm_commands() -> list[str]:
    """The photos-to-cloud block of docs/quickstart.md, minus its install line."""
    text = (Path(__file__).parents[1] / "docs" / "quickstart.md").read_text()
    section = text[text.index("## From your photos to a point cloud") :]
    start = section.index("```bash\n") + len("```bash\n")
    block = section[start : section.index("\n```", start)]
    return [line for line in block.splitlines() if line.strip() and not line.startswith("pip ")]


def _similarity(A: np.ndarray, B: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The least-squares similarity ``B ~ s R A + t`` of two (N, 3) point sets (Umeyama)."""
    a, b = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(b.T @ a / len(A))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(1).mean())
    return s, R, B.mean(0) - s * R @ A.mean(0)


@pytest.mark.slow
def test_from_photos_to_a_cloud_through_colmap_sfm(tmp_path, colmap):
    """docs/quickstart.md's photos-to-cloud commands, verbatim, on photos of one camera."""
    commands = _quickstart_sfm_commands()
    assert [c.split()[:2] for c in commands] == [
        ["colmap", "feature_extractor"], ["colmap", "exhaustive_matcher"], ["mkdir", "sparse"],
        ["colmap", "image_undistorter"], ["gdmvs", "depth"], ["gdmvs", "fuse"],
    ]  # fmt: skip
    # One camera at one zoom, as the command's --ImageReader.single_camera 1 says. With the
    # ring's per-view intrinsics instead, the cameras' centres were 5.0% of the rig's
    # extent off after alignment; with one camera 0.57%.
    s = render_scene(11, 240, 320, num_views=8, rig="ring", photo_textures=True, one_camera=True)
    for v in range(8):
        save_image(tmp_path / "photos" / f"img_{v}.png", _images(s)[v])
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen", "PATH": path}
    for command in commands:
        run = subprocess.run(
            ["bash", "-ec", command], cwd=tmp_path, env=env, capture_output=True, text=True
        )
        assert run.returncode == 0, command + run.stdout[-2000:] + run.stderr[-2000:]
    assert len(read_ply(tmp_path / "cloud.ply")["xyz"]) > 1000

    model = load_scene(tmp_path / "dense")
    views = [int(name.split("_")[1].split(".")[0]) for name in model.names]
    assert sorted(views) == list(range(8))  # every photo registered
    P = s.poses.double().numpy()
    true_centres = np.stack([-P[v, :3, :3].T @ P[v, :3, 3] for v in views])
    centres = np.stack([-T[:3, :3].T @ T[:3, 3] for T in np.asarray(model.poses, np.float64)])
    extent = np.linalg.norm(true_centres.max(0) - true_centres.min(0))
    scale, R, t = _similarity(centres, true_centres)
    residual = np.sqrt(((scale * centres @ R.T + t - true_centres) ** 2).sum(1).mean())
    assert residual < 0.02 * extent, residual / extent

    # The fused cloud, moved by that similarity into the true frame, lies on the surface.
    cloud = scale * read_ply(tmp_path / "cloud.ply")["xyz"].astype(np.float64) @ R.T + t
    # Measured: median distance 1.4% of the mean depth, precision 0.90 within 5% (0.59-0.63
    # within 2%: SfM's cameras are 0.6% of the rig off, and the undistorter resamples).
    from scipy.spatial import cKDTree

    mean_depth = float(s.depths.mean())
    dist, _ = cKDTree(_world_points(s, 2)).query(cloud)
    assert np.median(dist) < 0.03 * mean_depth, np.median(dist) / mean_depth
    assert np.mean(dist < 0.05 * mean_depth) > 0.8


def test_geometric_scene_run_is_each_views_second_pass(tmp_path, synth, weights):
    """`geometric=True` writes, per view, the second pass against its sources' first passes."""
    from gdmvs.patchmatch import PatchMatchConfig, patchmatch_refine

    scene_dir = make_scene(tmp_path / "scene", synth, "mvsnet")
    out = tmp_path / "out"
    kw = {"weights": weights, "device": "cpu", "iters": ITERS, "progress": False}
    written = estimate_scene_depths(scene_dir, out, geometric=True, **kw)
    assert written == [f"{v:08d}.png" for v in range(V)]
    record = json.loads((out / "meta" / "00000000.json").read_text())
    assert record["settings"]["geometric"] is True
    # The oracle: the same network and refinement by hand, then the library's second pass.
    scene = load_scene(scene_dir, num_src=4)
    pred = DepthPredictor(weights=weights, device="cpu")
    firsts, confs = [], []
    for v in range(V):
        idx = [v, *scene.sources[v]]
        K, P = torch.from_numpy(np.asarray(scene.K[idx])), torch.from_numpy(scene.poses[idx])
        imgs = torch.from_numpy(_images(synth)[idx]).permute(0, 3, 1, 2).float() / 255
        net = pred(imgs[0], imgs[1:], K, P, iters=ITERS, refine=None)
        pm = patchmatch_refine(imgs, K.float(), P, net.depth, net.confidence)
        firsts.append(torch.where(pm.hidden, torch.zeros_like(pm.depth), pm.depth))
        confs.append(net.confidence)
    imgs = torch.from_numpy(_images(synth)).permute(0, 3, 1, 2).float() / 255
    K, P = torch.from_numpy(np.asarray(scene.K)).float(), torch.from_numpy(scene.poses)
    # The pass reads unknown (hidden) source pixels as 0 and seeds each view from its own
    # first pass, hidden pixels included, so seed with the unmasked maps.
    sources = [list(scene.sources[v]) for v in range(V)]
    cfg = PatchMatchConfig()
    for v in (0, 3):
        idx = [v, *sources[v]]
        seed = patchmatch_refine(
            imgs[idx], K[idx], P[idx],
            pred(imgs[v], imgs[idx[1:]], K[idx], P[idx], iters=ITERS, refine=None).depth,
            confs[v],
        ).depth  # fmt: skip
        want = patchmatch_refine(
            imgs[idx], K[idx], P[idx], seed, confs[v], cfg.replace(iters=cfg.geometric_iters),
            source_depths=torch.stack([firsts[s] for s in sources[v]]),
        )  # fmt: skip
        got = read_pfm(out / "depth" / f"{v:08d}.pfm")
        mask = got > 0
        np.testing.assert_allclose(got[mask], want.depth.numpy()[mask], rtol=1e-5)
        assert np.array_equal(mask, ~want.hidden.numpy())
    # Done views are skipped with the same settings; a run without the pass redoes them.
    assert estimate_scene_depths(scene_dir, out, geometric=True, **kw) == []
    assert len(estimate_scene_depths(scene_dir, out, **kw)) == V
    with pytest.raises(InputError, match="geometric"):
        estimate_scene_depths(scene_dir, out, geometric=True, refine=None, **kw)
    with pytest.raises(InputError, match="geometric"):
        estimate_scene_depths(scene_dir, out, geometric=True, shard=(0, 2), **kw)


def test_geometric_first_pass_drops_weak_sources_as_estimate_depth_does(tmp_path, synth, weights):
    """The refinement beside the network sees the sources the network keeps."""
    import dataclasses

    from gdmvs.scene_depth import _first_pass

    poses = synth.poses.clone()
    poses[4] = poses[0]
    poses[4, 0, 3] += 1e-3  # beside the reference: far below 5% of the longest baseline
    scene_dir = make_scene(tmp_path / "scene", dataclasses.replace(synth, poses=poses), "mvsnet")
    scene = load_scene(scene_dir, num_src=4)
    assert 4 in scene.sources[0]
    pred = DepthPredictor(weights=weights, device="cpu")
    with pytest.warns(UserWarning, match="dropping source"):
        first = _first_pass(pred, scene, 0, None, ITERS, torch.float32, {})
    assert first.views[0] == 0 and 4 not in first.views and len(first.views) == 4
