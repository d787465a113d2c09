"""Analytic ray casting of the scene's primitives: hits and surface normals."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from gdmvs.data.synthetic._common import (
    _BACKGROUND,
    _BOX,
    _CYLINDER,
    _DISC,
    _EPS_T,
    _GROUND,
    _INF,
    _SPHERE,
)
from gdmvs.data.synthetic.cameras import _Cameras
from gdmvs.data.synthetic.scene import _Scene

# Rays: origins o (V, 3), directions d (V, S, 3) with unit z in the camera, so the
# ray parameter t of a hit is its z-depth. Every intersector returns t (M, V, S),
# +inf where there is no hit.


def _safe(x: Tensor) -> Tensor:
    return torch.where(x.abs() < 1e-12, torch.full_like(x, 1e-12), x)


def _hit_spheres(o: Tensor, d: Tensor, c: Tensor, r: Tensor, inside: bool = False) -> Tensor:
    oc = o[None] - c[:, None]  # (M, V, 3)
    a = (d * d).sum(-1)  # (V, S)
    # Solve about the point of closest approach: r^2 - |q|^2 does not cancel
    # catastrophically the way b^2 - a c does for small, distant spheres.
    t_mid = -torch.einsum("vsk,mvk->mvs", d, oc) / a
    q = oc[:, :, None] + t_mid[..., None] * d[None]
    disc = (r * r)[:, None, None] - (q * q).sum(-1)
    half = (disc.clamp(min=0) / a).sqrt()
    t_far = t_mid + half
    if inside:
        t = t_far
    else:
        t_near = t_mid - half
        t = torch.where(t_near > _EPS_T, t_near, t_far)
    return torch.where((disc >= 0) & (t > _EPS_T), t, _INF)


def _local(o: Tensor, d: Tensor, c: Tensor, rot: Tensor) -> tuple[Tensor, Tensor]:
    ol = torch.einsum("mvk,mkj->mvj", o[None] - c[:, None], rot)  # (M, V, 3)
    dl = torch.einsum("vsk,mkj->mvsj", d, rot)  # (M, V, S, 3)
    return ol, dl


def _hit_boxes(o: Tensor, d: Tensor, c: Tensor, rot: Tensor, h: Tensor) -> Tensor:
    ol, dl = _local(o, d, c, rot)
    inv = 1.0 / _safe(dl)
    hh = h[:, None, None, :]
    t1 = (-hh - ol[:, :, None]) * inv
    t2 = (hh - ol[:, :, None]) * inv
    t_in = torch.minimum(t1, t2).amax(-1)
    t_out = torch.maximum(t1, t2).amin(-1)
    t = torch.where(t_in > _EPS_T, t_in, t_out)
    return torch.where((t_out >= t_in) & (t > _EPS_T), t, _INF)


def _hit_cylinders(o: Tensor, d: Tensor, c: Tensor, rot: Tensor, r: Tensor, h: Tensor) -> Tensor:
    ol, dl = _local(o, d, c, rot)
    ox, oy, oz = (x[..., None] for x in ol.unbind(-1))  # (M, V, 1)
    dx, dy, dz = dl.unbind(-1)  # (M, V, S)
    rr, hh = r[:, None, None], h[:, None, None]
    a = (dx * dx + dy * dy).clamp(min=1e-12)
    t_mid = -(ox * dx + oy * dy) / a  # closest approach to the axis, as in _hit_spheres
    qx, qy = ox + t_mid * dx, oy + t_mid * dy
    disc = rr * rr - qx * qx - qy * qy
    half = (disc.clamp(min=0) / a).sqrt()
    t = torch.full_like(dx, _INF)
    for ts in (t_mid - half, t_mid + half):
        ok = (disc >= 0) & (ts > _EPS_T) & ((oz + ts * dz).abs() <= hh)
        t = torch.where(ok & (ts < t), ts, t)
    dz_safe = _safe(dz)
    for zc in (-hh, hh):
        tc = (zc - oz) / dz_safe
        x, y = ox + tc * dx, oy + tc * dy
        ok = (tc > _EPS_T) & (x * x + y * y <= rr * rr)
        t = torch.where(ok & (tc < t), tc, t)
    return t


def _hit_discs(o: Tensor, d: Tensor, c: Tensor, n: Tensor, r: Tensor) -> Tensor:
    oc = o[None] - c[:, None]  # (M, V, 3)
    denom = _safe(torch.einsum("vsk,mk->mvs", d, n))
    t = -(oc * n[:, None]).sum(-1)[..., None] / denom
    p = oc[:, :, None] + t[..., None] * d[None]
    ok = (t > _EPS_T) & ((p * p).sum(-1) <= (r * r)[:, None, None])
    return torch.where(ok, t, _INF)


def _hit_ground(o: Tensor, d: Tensor) -> Tensor:
    t = -o[:, 2:3] / _safe(d[..., 2])
    return torch.where(t > _EPS_T, t, _INF)[None]


def _cast_brute(scene: _Scene, o: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest hit of every ray against every primitive: t (V, S) and primitive index (V, S).

    The reference for :func:`_cast`, which gives the same answer faster.
    """
    ts: list[Tensor] = []
    if len(scene.sph_r):
        ts.append(_hit_spheres(o, d, scene.sph_c, scene.sph_r))
    if len(scene.box_h):
        ts.append(_hit_boxes(o, d, scene.box_c, scene.box_rot, scene.box_h))
    if len(scene.cyl_r):
        ts.append(_hit_cylinders(o, d, scene.cyl_c, scene.cyl_rot, scene.cyl_r, scene.cyl_h))
    if len(scene.disc_r):
        ts.append(_hit_discs(o, d, scene.disc_c, scene.disc_n, scene.disc_r))
    ts.append(_hit_ground(o, d))
    bg = torch.tensor([scene.bg_radius], dtype=torch.float32)
    ts.append(_hit_spheres(o, d, torch.zeros(1, 3), bg, inside=True))
    t, idx = torch.cat(ts).min(dim=0)
    return t, idx


def _bounding_spheres(scene: _Scene) -> tuple[Tensor, Tensor]:
    """Centres (M, 3) and radii (M,) enclosing each object, in primitive order."""
    centres = torch.cat([scene.sph_c, scene.box_c, scene.cyl_c, scene.disc_c])
    radii = torch.cat(
        [scene.sph_r, scene.box_h.norm(dim=-1), torch.hypot(scene.cyl_r, scene.cyl_h), scene.disc_r]
    )
    return centres.double(), radii.double()


def _pixel_box(
    centre_cam: Sequence[float],
    radius: float,
    k: Sequence[Sequence[float]],
    height: int,
    width: int,
) -> tuple[int, int, int, int] | None:
    """Pixel rows ``[y0, y1)`` and columns ``[x0, x1)`` that can see a sphere; None if none can.

    Conservative: bounds x/z and y/z over the sphere's bounding box in the camera.
    """
    x, y, z = centre_cam
    if z + radius <= 0:
        return None
    if z - radius <= 1e-6:
        return 0, height, 0, width
    near, far = z - radius, z + radius

    def span(a: float) -> tuple[float, float]:
        lo = (a - radius) / (near if a - radius <= 0 else far)
        hi = (a + radius) / (near if a + radius >= 0 else far)
        return lo, hi

    (ulo, uhi), (vlo, vhi) = span(x), span(y)
    x0 = max(0, math.floor(k[0][0] * ulo + k[0][2]) - 1)
    x1 = min(width, math.ceil(k[0][0] * uhi + k[0][2]) + 2)
    y0 = max(0, math.floor(k[1][1] * vlo + k[1][2]) - 1)
    y1 = min(height, math.ceil(k[1][1] * vhi + k[1][2]) + 2)
    if x0 >= x1 or y0 >= y1:
        return None
    return y0, y1, x0, x1


def _hit_one(scene: _Scene, p: int, o: Tensor, d: Tensor) -> Tensor:
    """Ray parameters (1, V, S) of object ``p`` (an index into the primitive tables)."""
    counts = [len(scene.sph_r), len(scene.box_h), len(scene.cyl_r)]
    j = slice(p, p + 1)
    if p < counts[0]:
        return _hit_spheres(o, d, scene.sph_c[j], scene.sph_r[j])
    p -= counts[0]
    j = slice(p, p + 1)
    if p < counts[1]:
        return _hit_boxes(o, d, scene.box_c[j], scene.box_rot[j], scene.box_h[j])
    p -= counts[1]
    j = slice(p, p + 1)
    if p < counts[2]:
        return _hit_cylinders(
            o, d, scene.cyl_c[j], scene.cyl_rot[j], scene.cyl_r[j], scene.cyl_h[j]
        )
    p -= counts[2]
    j = slice(p, p + 1)
    return _hit_discs(o, d, scene.disc_c[j], scene.disc_n[j], scene.disc_r[j])


def _cast(scene: _Scene, o: Tensor, d: Tensor, cams: _Cameras) -> tuple[Tensor, Tensor]:
    """Nearest hit of every ray: t (V, H, W) and primitive index (V, H, W).

    Rays d (V, H, W, 3) from origins o (V, 3) of cameras ``cams``. Each object is
    tested only on the pixels inside its projected bounding sphere, which keeps
    the cost near one pass over the image however many objects there are.
    """
    num_views, height, width, _ = d.shape
    flat = d.reshape(num_views, -1, 3)
    n_obj = len(scene.ptype) - 2
    t_ground = _hit_ground(o, flat)[0]
    bg = torch.tensor([scene.bg_radius], dtype=torch.float32)
    t_bg = _hit_spheres(o, flat, torch.zeros(1, 3), bg, inside=True)[0]
    ground_first = t_ground < t_bg
    t = torch.where(ground_first, t_ground, t_bg).reshape(num_views, height, width)
    idx = torch.where(ground_first, n_obj, n_obj + 1).reshape(num_views, height, width)
    if n_obj == 0:
        return t, idx
    centres, radii = _bounding_spheres(scene)
    centres_cam = torch.einsum("vij,vmj->vmi", cams.R, centres[None] - cams.centres[:, None])
    cam_list, radius_list, k_list = centres_cam.tolist(), radii.tolist(), cams.K.tolist()
    for p in range(n_obj):
        for v in range(num_views):
            box = _pixel_box(cam_list[v][p], radius_list[p], k_list[v], height, width)
            if box is None:
                continue
            y0, y1, x0, x1 = box
            rays = d[v, y0:y1, x0:x1].reshape(1, -1, 3)
            t_p = _hit_one(scene, p, o[v : v + 1], rays).reshape(y1 - y0, x1 - x0)
            t_crop = t[v, y0:y1, x0:x1]
            nearer = t_p < t_crop
            t[v, y0:y1, x0:x1] = torch.where(nearer, t_p, t_crop)
            idx[v, y0:y1, x0:x1] = torch.where(nearer, p, idx[v, y0:y1, x0:x1])
    return t, idx


def _normals(scene: _Scene, p: Tensor, idx: Tensor) -> Tensor:
    """Outward (geometric) normals (N, 3) at hit points p (N, 3) of primitives idx (N,)."""
    n = torch.zeros_like(p)
    ptype = scene.ptype[idx]
    start = 0
    for code, count in (
        (_SPHERE, len(scene.sph_r)),
        (_BOX, len(scene.box_h)),
        (_CYLINDER, len(scene.cyl_r)),
        (_DISC, len(scene.disc_r)),
    ):
        m = ptype == code
        if count == 0 or not bool(m.any()):
            start += count
            continue
        j = idx[m] - start
        pm = p[m]
        if code == _SPHERE:
            nm = (pm - scene.sph_c[j]) / scene.sph_r[j, None]
        elif code == _DISC:
            nm = scene.disc_n[j]
        else:
            c, rot = (scene.box_c, scene.box_rot) if code == _BOX else (scene.cyl_c, scene.cyl_rot)
            rot_j = rot[j]
            pl = torch.einsum("nk,nkj->nj", pm - c[j], rot_j)
            if code == _BOX:
                axis = (pl.abs() / scene.box_h[j]).argmax(-1, keepdim=True)
                nl = torch.zeros_like(pl).scatter_(-1, axis, pl.gather(-1, axis).sign())
            else:
                radial = pl[:, :2].norm(dim=-1)
                cap = pl[:, 2].abs() / scene.cyl_h[j] > radial / scene.cyl_r[j]
                side = torch.cat(
                    [
                        pl[:, :2] / radial.clamp(min=1e-12)[:, None],
                        torch.zeros_like(radial)[:, None],
                    ],
                    dim=-1,
                )
                top = torch.zeros_like(pl)
                top[:, 2] = pl[:, 2].sign()
                nl = torch.where(cap[:, None], top, side)
            nm = torch.einsum("nj,nkj->nk", nl, rot_j)
        n[m] = nm
        start += count
    n[ptype == _GROUND] = torch.tensor([0.0, 0.0, 1.0])
    bgm = ptype == _BACKGROUND
    n[bgm] = -p[bgm] / p[bgm].norm(dim=-1, keepdim=True)
    return n
