"""Inputs people actually have (issue 10 section 1): PIL images, 3x4 extrinsics,
unambiguous K shapes, camera-to-world and OpenGL poses, weak sources, results
as numpy and world points, and a fuzz test that every call returns finite
positive depth or a clear error."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _tiny import API_H, API_W, TINY, api_scene
from gdmvs import GDPoseMVS, InputError, InputTypeError, estimate_depth
from gdmvs import geometry as G
from gdmvs.api import prepare_inputs, world_points

H, W = API_H, API_W
scene = api_scene


@pytest.fixture
def net(tiny_eval_net: GDPoseMVS) -> GDPoseMVS:
    return tiny_eval_net


def test_pil_images_are_read_as_rgb(net):
    Image = pytest.importorskip("PIL.Image")
    images, K, poses = scene()
    u8 = (images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    pil = [Image.fromarray(a) for a in u8]
    a = estimate_depth(pil[0], pil[1:], K, poses, model=net).depth
    b = estimate_depth(u8[0], u8[1:], K, poses, model=net).depth
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    # RGBA drops alpha; greyscale is replicated to three channels.
    rgba = [Image.fromarray(np.dstack([x, np.full(x.shape[:2], 7, np.uint8)])) for x in u8]
    torch.testing.assert_close(
        estimate_depth(rgba[0], rgba[1:], K, poses, model=net).depth, b, rtol=0, atol=0
    )
    grey = [p.convert("L") for p in pil]
    rep = [np.repeat(np.asarray(p)[..., None], 3, axis=2) for p in grey]
    torch.testing.assert_close(
        estimate_depth(grey[0], grey[1:], K, poses, model=net).depth,
        estimate_depth(rep[0], rep[1:], K, poses, model=net).depth,
        rtol=0,
        atol=0,
    )
    with pytest.raises(InputError, match=r"ref: .*PIL mode 'F'"):
        estimate_depth(Image.fromarray(u8[0, ..., 0].astype(np.float32)), pil[1:], K, poses)


def test_3x4_extrinsics_equal_4x4(net):
    images, K, poses = scene()
    a = estimate_depth(images[0], images[1:], K, poses, model=net).depth
    b = estimate_depth(images[0], images[1:], K, poses[:, :3].numpy(), model=net).depth
    torch.testing.assert_close(a, b, rtol=0, atol=0)


class _OnAnotherDevice(torch.Tensor):
    """Stands in for a CUDA tensor on a machine without one.

    Reading its metadata, detaching it and copying it to the CPU work; any other
    operation raises, as mixing a CUDA tensor with a CPU one would.
    """

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        if name in {"__get__", "dim", "size", "is_floating_point", "detach", "__len__"}:
            return super().__torch_function__(func, types, args, kwargs)
        if name == "to":
            devices = [
                torch.device(a)
                for a in (*args[1:], *kwargs.values())
                if isinstance(a, (str, torch.device))
            ]
            if not devices:  # a dtype change stays on the device
                return super().__torch_function__(func, types, args, kwargs)
            if all(d.type == "cpu" for d in devices):
                with torch._C.DisableTorchFunctionSubclass():
                    return func(*args, **kwargs)
        raise RuntimeError(f"Expected all tensors to be on the same device ({name})")


def test_K_and_poses_on_another_device_are_checked_on_the_cpu():
    # The checks copy K and poses to the CPU before any arithmetic, so poses on a
    # GPU never meet a CPU tensor (such as an identity built for the R R^T check).
    images, K, poses = scene()
    plain = prepare_inputs(images[0], images[1:], K, poses)
    other_K, other_P = K.as_subclass(_OnAnotherDevice), poses.as_subclass(_OnAnotherDevice)
    with pytest.raises(RuntimeError, match="same device"):
        other_P @ poses  # the stand-in behaves like a tensor elsewhere
    moved = prepare_inputs(images[0], images[1:], other_K, other_P)
    for a, b in zip(plain[:3], moved[:3], strict=True):
        assert type(b) is torch.Tensor and b.device.type == "cpu"
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_batched_calls_refuse_a_3d_K():
    images, K, poses = scene()
    batch = images[None].repeat(3, 1, 1, 1, 1)  # B == V == 3: the ambiguous case
    with pytest.raises(InputError, match=r"K: .*\(B, V, 3, 3\).*ambiguous"):
        prepare_inputs(batch[:, 0], batch[:, 1:], K.expand(3, 3, 3), poses)
    _, Kb, _, _ = prepare_inputs(batch[:, 0], batch[:, 1:], K.expand(3, 3, 3, 3), poses)
    assert Kb.shape == (3, 3, 3, 3)
    _, Ku, _, _ = prepare_inputs(images[0], images[1:], K.expand(3, 3, 3), poses)
    assert Ku.shape == (1, 3, 3, 3)


def test_camera_to_world_and_opengl_poses():
    """world_to_camera against an explicit construction in float64."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, generator=g, dtype=torch.float64)
    R = torch.linalg.matrix_exp(
        torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    )
    centre = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    # OpenCV camera with rotation R (world-to-camera) and centre c.
    w2c = torch.eye(4, dtype=torch.float64)
    w2c[:3, :3], w2c[:3, 3] = R, -R @ centre
    c2w_cv = torch.linalg.inv(w2c)
    torch.testing.assert_close(G.world_to_camera(c2w_cv), w2c)
    torch.testing.assert_close(G.world_to_camera(c2w_cv[:3]), w2c)
    # The same camera in OpenGL axes: y up, z backward.
    c2w_gl = c2w_cv.clone()
    c2w_gl[:3, 1:3] *= -1
    torch.testing.assert_close(G.world_to_camera(c2w_gl, "opengl"), w2c)
    X = torch.tensor([[0.3, 0.2, 4.0]], dtype=torch.float64)  # in front, OpenCV camera frame
    world = G.transform_points(c2w_cv, X)
    torch.testing.assert_close(G.transform_points(G.world_to_camera(c2w_gl, "opengl"), world), X)
    with pytest.raises(InputError, match="axes"):
        G.world_to_camera(c2w_cv, "blender-ish")
    # numpy in (what most tools write), a float64 tensor out: the same poses.
    np_out = G.world_to_camera(c2w_gl.numpy(), "opengl")
    assert isinstance(np_out, torch.Tensor) and np_out.dtype == torch.float64
    torch.testing.assert_close(np_out, w2c)
    torch.testing.assert_close(G.world_to_camera(c2w_cv[:3].tolist()), w2c.float())
    with pytest.raises(InputError, match=r"camera_to_world: expected shape \(\*, 4, 4\)"):
        G.world_to_camera(np.eye(3))
    with pytest.raises(InputTypeError, match="camera_to_world"):
        G.world_to_camera("poses.txt")


def test_a_weak_source_is_dropped_with_a_warning(net):
    images, K, poses = scene(4)
    bad = poses.clone()
    bad[3, :3, 3] = bad[1, :3, 3] * 1e-6 / bad[1, :3, 3].norm()  # 1e-6 baseline among 0.1s
    with pytest.warns(UserWarning, match=r"dropping source\(s\) \[2\]"):
        got = estimate_depth(images[0], images[1:], K, bad, model=net).depth
    want = estimate_depth(images[0], images[1:3], K, poses[:3], model=net).depth
    torch.testing.assert_close(got, want, rtol=1e-5, atol=0)


def test_a_source_just_under_the_weak_baseline_is_dropped_and_one_over_is_kept(net):
    from gdmvs.api import WEAK_BASELINE

    images, K, poses = scene(4)
    C = G.camera_centers(poses.double())
    longest = float((C[1:3] - C[:1]).norm(dim=-1).max())  # of the sources left in place
    for factor, dropped in ((0.9, True), (1.1, False)):
        near = poses.clone().double()
        # Source 2 moved beside the reference, `factor` x the threshold away.
        centre = C[0] + near[0, 0, :3] * factor * WEAK_BASELINE * longest
        near[3] = near[0]
        near[3, :3, 3] = -near[0, :3, :3] @ centre
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            estimate_depth(images[0], images[1:], K, near, model=net, refine=None)
        said = [str(w.message) for w in caught if "dropping source" in str(w.message)]
        assert bool(said) == dropped, (factor, said)


def test_every_source_at_zero_baseline_is_a_clear_error():
    images, K, _ = scene(3)
    same = torch.eye(4).repeat(3, 1, 1)
    with pytest.raises(InputError, match="every source at zero baseline"):
        prepare_inputs(images[0], images[1:], K, same)


def test_a_tiny_baseline_under_a_large_world_offset(net):
    """A 1e-3 baseline far from the origin: the reference frame keeps it exact."""
    images, K, poses = scene(3)
    offset = torch.eye(4)
    offset[:3, 3] = torch.tensor([1e4, -3e4, 2e4])
    small = poses.clone()
    small[:, :3, 3] *= 1e-2
    moved = small.double() @ torch.linalg.inv(offset.double())
    a = estimate_depth(images[0], images[1:], K, small, model=net).depth
    b = estimate_depth(images[0], images[1:], K, moved.numpy(), model=net).depth
    assert float(((a - b).abs() / a).max()) < 1e-4


def test_results_as_numpy_and_world_points(net):
    images, K, poses = scene()
    pose0 = poses[0].clone()
    pose0[:3, 3] = torch.tensor([0.5, -0.2, 1.0])
    shifted = poses.clone()
    shifted[:, :3, 3] += pose0[:3, 3]  # same rig, moved: the reference pose is pose0
    res = estimate_depth(images[0], images[1:], K, shifted, model=net, return_iterations=True)
    arr = res.to_numpy()
    assert arr["depth"].dtype == np.float32 and arr["depth"].shape == (H, W)
    assert arr["iterations"].shape == (TINY.coarse.iters + TINY.fine.iters, H, W)
    np.testing.assert_array_equal(arr["depth"], res.depth.numpy())
    pts, rgb = world_points(res.depth, K, pose0, image=images[0])
    assert pts.shape == (H * W, 3) and rgb is not None and rgb.dtype == np.uint8
    # Oracle: project the world points back with the pose and K in float64.
    cam = pts @ pose0[:3, :3].double().numpy().T + pose0[:3, 3].double().numpy()
    uv = cam @ K.double().numpy().T
    uv = uv[:, :2] / uv[:, 2:]
    grid = G.pixel_grid(H, W, torch.float64).numpy()
    np.testing.assert_allclose(uv, grid, atol=1e-6)
    np.testing.assert_allclose(cam[:, 2], res.depth.double().reshape(-1).numpy(), rtol=1e-6)
    keep = np.zeros((H, W), bool)
    keep[5:9, 10:20] = True
    assert world_points(res.depth, K, pose0[:3], mask=keep)[0].shape == (40, 3)


# --------------------------------------------------------------------------- fuzzing


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


@st.composite
def rigs(draw):
    views = draw(st.integers(2, 4))
    scale = 10 ** draw(st.floats(-4, 4))
    world = np.eye(4)
    world[:3, :3] = _rotation(
        np.array(draw(st.lists(st.floats(-1, 1), min_size=3, max_size=3))) + 1e-3,
        draw(st.floats(0, math.pi)),
    )
    world[:3, 3] = np.array(draw(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3))) * scale
    poses = []
    for v in range(views):
        P = np.eye(4)
        if v:
            kind = draw(st.sampled_from(["sideways", "forward", "random", "tiny"]))
            angle = draw(st.floats(0, math.pi))  # rotations up to 180 degrees
            axis = np.array(draw(st.lists(st.floats(-1, 1), min_size=3, max_size=3))) + 1e-3
            P[:3, :3] = _rotation(axis, angle if kind == "random" else 0.1 * angle)
            t = {
                "sideways": np.array([1.0, 0.0, 0.0]),
                "forward": np.array([0.0, 0.0, 1.0]),
                "random": np.array(draw(st.lists(st.floats(-1, 1), min_size=3, max_size=3))),
                "tiny": np.array([1e-12, 0.0, 0.0]),
            }[kind]
            P[:3, 3] = t * scale
        poses.append(P @ world)
    kind = draw(st.sampled_from(["noise", "constant", "stripes", "uint8"]))
    g = np.random.default_rng(draw(st.integers(0, 2**16)))
    h, w = draw(st.sampled_from([(32, 32), (33, 47), (48, 40)]))
    if kind == "noise":
        images = g.random((views, 3, h, w)).astype(np.float32)
    elif kind == "constant":
        images = np.full((views, 3, h, w), float(g.random()), np.float32)
    elif kind == "stripes":
        x = np.arange(w)[None, None, None] + 3 * np.arange(views)[:, None, None, None]
        images = np.broadcast_to((np.sin(x / 2.0) > 0).astype(np.float32), (views, 3, h, w))
    else:
        images = g.integers(0, 256, (views, h, w, 3), dtype=np.uint8)
    f = draw(st.floats(0.3, 3.0)) * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    if images.dtype != np.uint8:  # float images as torch (V, 3, H, W), uint8 as numpy (V, H, W, 3)
        images = torch.from_numpy(np.ascontiguousarray(images))
    return images, K, np.stack(poses)


@settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(rigs())
def test_fuzz_any_rig_gives_finite_positive_depth_or_a_clear_error(rig):
    images, K, poses = rig
    torch.manual_seed(0)
    net = _FUZZ_NET
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # dropped sources are fine
        try:
            res = estimate_depth(images[0], images[1:], K, poses, model=net)
        except (InputError, InputTypeError):
            return
    assert torch.isfinite(res.depth).all() and (res.depth > 0).all()
    assert torch.isfinite(res.confidence).all()


torch.manual_seed(0)
_FUZZ_NET = GDPoseMVS(TINY.replace(init="search")).eval()
with torch.no_grad():
    for _stage in (_FUZZ_NET.coarse, _FUZZ_NET.fine):  # trained-like: heads that move
        _stage.update.head[-1].weight.normal_(0, 0.1)
