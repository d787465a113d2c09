"""Draw docs/figures/conventions.png: cameras, poses, epipolar geometry, pixel centres.

The geometry is computed with :mod:`gdmvs.geometry` itself (projection,
epipole, vanishing point, epipolar line and its positive-depth segment), so
the figure shows what the library does, not a drawing of it.

Run from the repository root::

    python docs/figures/make_conventions_figure.py            # writes the PNG beside this file
    python docs/figures/make_conventions_figure.py --out x.png
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.patches import FancyArrowPatch, Rectangle
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from gdmvs import geometry as G

HERE = Path(__file__).resolve().parent
AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")  # x, y, z

# Image size and intrinsics shared by both cameras (pixel centres at integers).
W, H = 64, 48
K = np.array([[48.0, 0.0, (W - 1) / 2], [0.0, 48.0, (H - 1) / 2], [0.0, 0.0, 1.0]])


def look_pose(centre: np.ndarray, yaw_deg: float) -> np.ndarray:
    """World-to-camera pose of a level camera at ``centre`` looking along yawed world +y.

    The world is z-up; the camera has OpenCV axes: x right, y down (world -z),
    z forward.
    """
    a = math.radians(yaw_deg)
    forward = np.array([-math.sin(a), math.cos(a), 0.0])
    right = np.array([math.cos(a), math.sin(a), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    R = np.stack([right, down, forward])  # rows: camera axes in world coordinates
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centre
    return T


REF_T_WORLD = look_pose(np.array([-1.2, -0.4, 0.9]), 0.0)
SRC_T_WORLD = look_pose(np.array([1.5, -1.75, 1.65]), 35.0)
POINT_WORLD = np.array([-0.45, 4.4, 1.35])


def t64(x: np.ndarray) -> torch.Tensor:
    """A float64 tensor: the figure's geometry is computed in double precision."""
    return torch.as_tensor(x, dtype=torch.float64)


def geometry() -> dict[str, np.ndarray]:
    """Every quantity the figure shows, from gdmvs.geometry."""
    src_T_ref = G.relative_pose(t64(REF_T_WORLD), t64(SRC_T_WORLD))
    X_ref = t64(REF_T_WORLD[:3, :3] @ POINT_WORLD + REF_T_WORLD[:3, 3])
    X_src = t64(SRC_T_WORLD[:3, :3] @ POINT_WORLD + SRC_T_WORLD[:3, 3])
    p_ref = G.project(X_ref[None], t64(K))  # (1, 2)
    p_src = G.project(X_src[None], t64(K))
    e = G.epipoles(t64(K), src_T_ref)
    v = G.vanishing_points(p_ref, t64(K), t64(K), src_T_ref)[0]
    lines = G.epipolar_lines(p_ref, t64(K), t64(K), src_T_ref, H, W)
    depths = t64([0.5, 1.0, 2.0, 4.0, 8.0])
    ticks, _ = G.match_from_depth(depths[:, None], lines.ray, lines.t, t64(K))
    return {
        "p_ref": p_ref[0].numpy(),
        "p_src": p_src[0].numpy(),
        "depth_ref": np.array(float(X_ref[2])),
        "epipole": (e[:2] / e[2]).numpy(),
        "vanishing": (v[:2] / v[2]).numpy(),
        "origin": lines.origin[0].numpy(),
        "direction": lines.direction[0].numpy(),
        "lam": np.array([float(lines.lam_min[0]), float(lines.lam_max[0])]),
        "tick_depths": depths.numpy(),
        "ticks": ticks[:, 0].numpy(),
        "centres": G.camera_centers(t64(np.stack([REF_T_WORLD, SRC_T_WORLD]))).numpy(),
    }


def draw_camera(
    ax, T: np.ndarray, name: str, colour: str, label_at: np.ndarray, size: float = 0.7
) -> None:
    """Frustum (image plane at depth ``size``), OpenCV axes, and the camera's name."""
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    Kinv = np.linalg.inv(K)
    corners = [(-0.5, -0.5), (W - 0.5, -0.5), (W - 0.5, H - 0.5), (-0.5, H - 0.5)]
    pts = [C + R.T @ (Kinv @ np.array([u, v, 1.0]) * size) for u, v in corners]
    for p in pts:
        ax.plot(*zip(C, p, strict=True), color=colour, lw=1.0)
    ax.add_collection3d(Poly3DCollection([pts], facecolor=colour, alpha=0.12, edgecolor="none"))
    ring = [*pts, pts[0]]
    ax.plot(*np.array(ring).T, color=colour, lw=1.4)
    # Mark the top edge (row v = -0.5), so that "y down" is visible on the frustum.
    ax.plot(*np.array(pts[:2]).T, color=colour, lw=3.0)
    for axis, (c, label) in enumerate(zip(AXIS_COLOURS, "xyz", strict=True)):
        d = R[axis] * 0.45
        ax.quiver(*C, *d, color=c, arrow_length_ratio=0.25, lw=1.8)
        ax.text(*(C + d * 1.25), label, color=c, fontsize=9, ha="center", va="center")
    ax.text(*(C + label_at), name, color=colour, fontsize=10, ha="center")


def draw_world(ax, g: dict[str, np.ndarray]) -> None:
    """The 3D panel: world frame, both cameras, pose arrows, the point and its rays."""
    ax.set_title("cameras and world-to-camera poses", fontsize=11)
    O = np.zeros(3)
    for axis, label in enumerate(("$X_w$", "$Y_w$", "$Z_w$")):
        d = np.eye(3)[axis] * 0.5
        ax.quiver(*O, *d, color="0.35", arrow_length_ratio=0.2, lw=1.2)
        ax.text(*(d * 1.25), label, color="0.35", fontsize=9, ha="center")
    ax.text(0.05, -0.25, -0.15, "world", color="0.35", fontsize=9)
    # Ground grid for depth cues.
    for x in np.linspace(-1.5, 2.0, 8):
        ax.plot([x, x], [-2.0, 5.0], [0.0, 0.0], color="0.88", lw=0.6, zorder=0)
    for y in np.linspace(-2.0, 5.0, 15):
        ax.plot([-1.5, 2.0], [y, y], [0.0, 0.0], color="0.88", lw=0.6, zorder=0)
    draw_camera(ax, REF_T_WORLD, "reference (view 0)", "tab:purple", np.array([-0.4, 0, 0.75]))
    draw_camera(ax, SRC_T_WORLD, "source (view 1)", "tab:orange", np.array([0.9, 0, 0.6]))
    C0, C1 = g["centres"]
    # Pose arrows: each pose maps world points into its camera (world -> camera).
    for C, label, colour, off in (
        (C0, "ref_T_world", "tab:purple", np.array([-0.3, 0.0, -0.4])),
        (C1, "src_T_world", "tab:orange", np.array([0.15, 0.0, -0.15])),
    ):
        ax.quiver(*O, *(0.93 * C), color=colour, lw=1.0, linestyle="--", arrow_length_ratio=0.08)
        ax.text(*(0.5 * C + off), label, color=colour, fontsize=9, family="monospace")
    ax.plot(*zip(C0, C1, strict=True), color="0.3", lw=0.9, ls=":")
    ax.text(*(0.5 * (C0 + C1) + np.array([-0.2, 0.0, 0.2])), "baseline", fontsize=8, color="0.3")
    # The reference ray through the point, continued far away, and the source's ray.
    far = C0 + 1.3 * (POINT_WORLD - C0)
    ax.plot(*zip(C0, far, strict=True), color="tab:purple", lw=1.0, alpha=0.8)
    ax.plot(*zip(C1, POINT_WORLD, strict=True), color="tab:orange", lw=1.0, alpha=0.8)
    ax.scatter(*POINT_WORLD, color="k", s=40, depthshade=False, zorder=5)
    ax.text(*(POINT_WORLD + np.array([0.1, 0.0, 0.12])), "$X$", fontsize=12)
    ax.text(
        *(far + np.array([0.1, 0.0, 0.1])), "$d_{ref} \\to \\infty$", fontsize=9, color="tab:purple"
    )
    ax.set_xlim(-1.8, 2.2)
    ax.set_ylim(-2.2, 5.0)
    ax.set_zlim(0.0, 2.2)
    ax.set_box_aspect((4.0, 7.2, 2.2), zoom=1.45)
    ax.view_init(elev=28, azim=-72)
    ax.set_axis_off()
    ax.text2D(
        0.02,
        0.02,
        "camera axes: x red, y green, z blue (OpenCV); the thick frustum edge is image row 0.\n"
        "Each pose T = [R | t] maps world points into its camera: X_cam = R X_world + t.",
        transform=ax.transAxes,
        fontsize=8.5,
        color="0.2",
    )


def image_axes(ax, title: str) -> None:
    """An image panel in pixel coordinates: u to the right, v downwards."""
    ax.set_title(title, fontsize=11)
    ax.add_patch(Rectangle((-0.5, -0.5), W, H, fill=False, lw=1.5, color="0.2"))
    ax.set_aspect("equal")
    ax.invert_yaxis()  # v grows downwards, as in the image
    ax.set_xlabel("u (column)  \u2192")
    ax.set_ylabel("\u2190 v (row)")


def draw_reference(ax, g: dict[str, np.ndarray]) -> None:
    """The reference image with the projection of X."""
    image_axes(ax, "reference image: projection of X")
    ax.set_xlim(-6, W + 5)
    ax.set_ylim(H + 5, -6)
    u, v = g["p_ref"]
    ax.scatter([u], [v], color="tab:purple", s=45, zorder=5)
    ax.annotate(
        f"$p_{{ref}}$ = ({u:.0f}, {v:.0f}), depth z = {float(g['depth_ref']):.1f}",
        (u, v),
        (4.0, v + 15.0),
        fontsize=9,
        arrowprops={"arrowstyle": "-", "color": "0.4"},
    )
    ax.add_patch(Rectangle((-0.5, -0.5), 3, 3, fill=False, lw=1.2, color="tab:red"))
    ax.annotate("zoomed on the right", (2.5, 1.0), (5.0, 4.5), fontsize=8, color="tab:red")


def draw_pixels(ax) -> None:
    """Zoom on the top-left 3x3 pixels: pixel (0, 0) is centred at (0, 0)."""
    ax.set_title("zoom: pixel centres at integers", fontsize=10)
    ax.set_xlim(-0.95, 2.55)
    ax.set_ylim(2.55, -0.95)
    ax.set_aspect("equal")
    for k in range(4):
        ax.plot([k - 0.5, k - 0.5], [-0.5, 2.55], color="0.6", lw=0.8)
        ax.plot([-0.5, 2.55], [k - 0.5, k - 0.5], color="0.6", lw=0.8)
    ax.add_patch(Rectangle((-0.5, -0.5), 1, 1, color="tab:purple", alpha=0.15))
    for r in range(3):
        for c in range(3):
            ax.plot(c, r, "o", color="k", ms=4)
    for c, r in ((0, 0), (1, 0), (0, 1), (1, 1)):
        ax.annotate(f"({c}, {r})", (c, r), (c - 0.28, r + 0.3), fontsize=8)
    ax.plot(-0.5, -0.5, "s", color="tab:red", ms=5, clip_on=False)
    ax.annotate(
        "(-0.5, -0.5): image corner", (-0.5, -0.5), (-0.9, -0.7), fontsize=8, color="tab:red"
    )
    ax.set_xticks([-0.5, 0, 1, 2])
    ax.set_yticks([-0.5, 0, 1, 2])
    ax.tick_params(labelsize=8)
    ax.set_xlabel("u", fontsize=9)
    ax.set_ylabel("v", fontsize=9)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.text(
        -0.9,
        3.25,
        "the image spans [-0.5, W-0.5] x [-0.5, H-0.5];\nCOLMAP puts this centre at (0.5, 0.5)",
        fontsize=7.5,
        color="0.25",
        va="top",
    )


def draw_source(ax, g: dict[str, np.ndarray]) -> None:
    """The source image: the epipolar line of p_ref, its epipole and vanishing point."""
    image_axes(ax, "source image: epipolar line of $p_{ref}$")
    e, vp, m = g["epipole"], g["vanishing"], g["p_src"]
    o, d = g["origin"], g["direction"]
    lo = min(-6.0, e[0] - 8, vp[0] - 8)
    hi = max(W + 5.0, e[0] + 8, vp[0] + 8)
    ax.set_xlim(lo, hi)
    top = min(-6.0, e[1] - 8, vp[1] - 8)
    bottom = max(H + 5.0, e[1] + 8, vp[1] + 8)
    ax.set_ylim(bottom, top)
    # The whole line, then the part with d_ref > 0 and d_src > 0 (from e to v).
    span = np.array([-200.0, 200.0])
    full = o[None] + span[:, None] * d[None]
    ax.plot(full[:, 0], full[:, 1], color="0.6", lw=1.0, ls="--", label="epipolar line")
    lam_min, lam_max = g["lam"]
    seg = o[None] + np.array([lam_min, lam_max])[:, None] * d[None]
    ax.plot(
        seg[:, 0], seg[:, 1], color="tab:orange", lw=3.0, alpha=0.8, label="positive-depth segment"
    )
    for z, p in zip(g["tick_depths"], g["ticks"], strict=True):
        ax.plot(*p, "|", color="tab:orange", ms=9, mew=1.5)
        ax.annotate(f"d={z:g}", p, (p[0] - 1.0, p[1] + 4.8), fontsize=7, color="0.3")
    ax.plot(*e, "s", color="tab:purple", ms=8, zorder=5)
    ax.annotate(
        "epipole $e$ = image of the ref. centre\n($d_{ref} \\to 0$)",
        e,
        (e[0] - 3, e[1] + 9.5),
        fontsize=8,
        color="tab:purple",
    )
    ax.plot(*vp, "^", color="tab:blue", ms=8, zorder=5)
    ax.annotate(
        "vanishing point $v$\n($d_{ref} \\to \\infty$)",
        vp,
        (vp[0] - 6, vp[1] - 8.5),
        fontsize=8,
        color="tab:blue",
    )
    ax.plot(*m, "*", color="k", ms=12, zorder=6)
    ax.annotate("match of X", m, (m[0] + 2.5, m[1] - 4.5), fontsize=8)
    mid = 0.5 * (seg[0] + seg[1])
    ax.add_patch(
        FancyArrowPatch(
            mid - 6 * d + np.array([0, -3.5]),
            mid + 6 * d + np.array([0, -3.5]),
            arrowstyle="-|>",
            mutation_scale=12,
            color="tab:orange",
        )
    )
    ax.annotate(
        "direction\n(growing depth)", mid + np.array([-7.0, -9.0]), fontsize=7, color="tab:orange"
    )
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)


def make_figure() -> plt.Figure:
    """The whole figure."""
    g = geometry()
    fig = plt.figure(figsize=(15, 8.2), layout="constrained")
    grid = fig.add_gridspec(2, 3, width_ratios=(1.35, 1.0, 0.6))
    draw_world(fig.add_subplot(grid[:, 0], projection="3d"), g)
    ref_ax = fig.add_subplot(grid[0, 1])
    draw_reference(ref_ax, g)
    draw_pixels(fig.add_subplot(grid[0, 2]))
    draw_source(fig.add_subplot(grid[1, 1:]), g)
    fig.suptitle(
        "gdmvs conventions: OpenCV camera axes (x right, y down, z forward), world-to-camera "
        "poses, pixel (0, 0) at the centre of the top-left pixel",
        fontsize=11,
    )
    return fig


def main(argv: list[str] | None = None) -> None:
    """Write the PNG."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=HERE / "conventions.png", help="PNG to write")
    p.add_argument("--dpi", type=int, default=110)
    args = p.parse_args(argv)
    fig = make_figure()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=args.dpi, metadata={"Software": None})
    plt.close(fig)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
