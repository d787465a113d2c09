"""Range-free, full-resolution PatchMatch refinement seeded by the network.

Multi-view PatchMatch on per-pixel planes (depth and normal), in the family of
Gipuma (Galliani et al., ICCV 2015), ACMM (Xu and Tao, CVPR 2019) and COLMAP's
``patch_match_stereo`` (Schönberger et al., ECCV 2016), written in plain,
vectorised torch: red-black (checkerboard) updates batched over pixels, on the
CPU and CUDA alike, ending with a colour-weighted median of the neighbours'
planes (:mod:`gdmvs.plane_median`). docs/design.md ("The PatchMatch refinement") has the
algorithm, the reasons behind each default and the measured effect of each
part.

Range-free: nothing here takes a depth bound. Random hypotheses are drawn on
each pixel's visible epipolar segment (from the cameras alone, as the
network's initialisation is), perturbations are measured in pixels along the
epipolar line, the prior in relative (log) depth, so scaling every
translation by ``s`` scales the depth by ``s``.

Conventions: one scene at a time; view 0 is the reference; ``K`` in pixels
with integer coordinates at pixel centres; poses world-to-camera (OpenCV
axes). Normals are unit vectors in the reference camera's frame, facing the
camera (``n . ray < 0``), as COLMAP's normal maps are.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from gdmvs import geometry as G
from gdmvs.errors import InputError
from gdmvs.plane_median import plane_median

__all__ = [
    "PatchMatchConfig",
    "PatchMatchResult",
    "geometric_consistency_pass",
    "occluded_in_all",
    "patchmatch_refine",
    "plane_costs",
    "plane_depth_at",
    "small_segments",
]

# How far (pixels along the epipolar line) the visible segment's ends stay
# from the epipole and the vanishing point, so that its inverse depths are
# finite and positive.
_SEGMENT_EDGE_PX = 0.5
# A plane is usable at a pixel when it faces the camera by more than this
# cosine (about 84 degrees from the viewing ray at most).
_MIN_FACING = 0.1
# Cost of a candidate that can never be kept (behind the camera, not facing it):
# worse than any 1 - NCC. A source that merely does not see a plane costs
# PatchMatchConfig.outside_cost instead.
_UNSEEN_COST = 2.0
# The background fill marches this many pixels per pass, for this many pixels at once.
_FILL_STEPS, _FILL_CHUNK = 32, 1 << 16
# Its last resort dilates 3x3 at most this many times, then fills by pyramid blocks.
_FILL_DILATIONS = 8
# The smallest side a pyramid level may have.
_MIN_LEVEL_SIZE = 16
# The most window samples scored at once (PatchMatchConfig.chunk): 32768 pixels
# of the default 25-sample window, 16718 of a 49-sample one.
_CHUNK_SAMPLES = 25 << 15


@dataclass(frozen=True)
class PatchMatchConfig:
    """Settings of :func:`patchmatch_refine`; docs/design.md gives the reason for each default.

    Attributes:
        iters: red-black iterations (each updates every pixel once) per level
            of a pyramid, from the coarsest to the input's resolution; each
            level halves the resolution of the next. ``(4, 2, 2)``: four at a
            quarter of the resolution, two at half, then two at full
            (``(2, 2, 2)`` until this release).
        window_radius: half-size of the matching window, pixels.
        window_step: distance between window samples along the rows and
            columns (2: every other pixel, so radius 4 gives 5 x 5 samples
            over 9 x 9 pixels, the previous default).
        window_pattern: ``"checkerboard"``, the samples of the grid whose
            offsets ``du + dv`` are even (radius 3, step 1: 25 samples over
            7 x 7 pixels, the default), or ``"grid"``, all of them (radius
            3, step 1: the dense 7 x 7 window, 49 samples). With an even
            step every offset's sum is even: the two are the same window.
        sigma_color: bilateral weight's intensity scale (grey levels in
            [0, 1]); 0 weights the window by distance only.
        sigma_space: the window weight's spatial scale, pixels.
        colour: match the three colour channels (mean NCC) instead of grey
            levels at every level; 1.6x the time of grey (3.7x the network's
            at 640x480 with 2 views, over the 3x budget).
        colour_coarse: match the colour channels at every level but the
            finest (on by default since this release: the coarse levels
            hold a quarter of the pixels, so it costs about 10% more time;
            with ``coarse_prior_cost`` it keeps colour-only texture's
            matches through the grey finest level).
        view_selection: how the sources' costs combine: ``"weighted"``,
            per-pixel view weights shared by every candidate of an iteration
            (soft ACMM-style view selection), or ``"topk"``, the mean of each
            candidate's ``top_k`` best sources.
        view_sigma: ``"weighted"``: the cost scale of the view weights
            (0.15; 0.2 until this release).
        top_k: ``"topk"``: the sources kept per pixel and candidate.
        prior_weight: weight of the network prior ``w c huber(log(d / d_net),
            prior_scale)``, ``c`` the network's confidence; 0 turns it off.
            Without texture every candidate costs the same, so there the
            prior alone decides whatever its weight; elsewhere the weight
            trades it against the match (0.05; 0.25 until this release,
            when the plane median took over keeping weak matches from
            running off).
        prior_scale: relative depth error where the prior turns from
            quadratic to linear (0.2; 0.1 until this release).
        coarse_prior_cost: at each level but the coarsest, the prior's depth
            is the coarser level's plane where that level's window had
            texture and its plane's photometric cost (``1 - NCC``, view
            weighted) is below this; the network's elsewhere. 0 keeps the
            network's depth as the prior at every level (the behaviour until
            this release).
        perturb_px: first perturbation radius, pixels along the epipolar
            line of the source where the match moves fastest; halves every
            iteration of a level.
        perturb_normal: first normal perturbation, radians; halves likewise.
        perturb_normal_finest: perturb the normals at the finest level too
            (when there are several levels; a single level always does).
            Off by default: the coarser levels have found the normals, and
            the finest level's time goes to its second iteration instead
            (on until this release).
        random_per_iter: random planes drawn on the visible epipolar segment
            per pixel and iteration, at the coarsest level.
        min_texture: reference windows whose intensity standard deviation is
            below this are not matched (the prior decides there).
        outside_cost: the cost of a plane in a source that does not see it
            (the window's centre lands outside that image or behind the
            camera): no evidence, so about what a wrong plane's best chance
            match costs (NCC 0.5), not a penalty; 2 (worse than any match)
            was the previous default.
        speckle_size: after the search, segments of at most this many pixels
            are removed and filled like the occluded pixels (OpenCV's speckle
            filter, which SGBM pipelines run, for any number of views); 0
            turns it off. Two 4-neighbours are in one segment when one's
            plane, continued to the other, puts its match within
            ``speckle_px`` pixels of the other's, along the epipolar line of
            the source where the match moves fastest (:func:`small_segments`
            with normals).
        speckle_px: see ``speckle_size``.
        fill_occluded: fill the pixels no source sees (by the final depth,
            :func:`occluded_in_all`) from the surface behind them.
        edge_fill: with ``fill_occluded``, a pixel to fill whose nearest kept
            neighbour on one side of its epipolar line, that neighbour's
            depth continued to the pixel, lands outside every source image is
            at the edge of the sources' view, not behind an occluder: it is
            filled from that neighbour (not from the farther one) and the
            weak-match rule leaves it alone (the seed of such a pixel is a
            guess no source checked).
        occlusion_tol: relative depth margin of an occluder.
        weak_match_cost: a pixel whose seed no source sees (the seed's own
            occlusion estimate) keeps the seed unless the refined match there
            costs less than this (0.3: NCC above 0.7); 2 or more, the default,
            turns it off.
        use_network_seed: start from the network's depth (else from random
            planes on the visible segment: the ablation's "no seed").
        use_propagation: try the neighbours' planes (else perturbations and
            random planes only: the ablation's "no propagation").
        geometric_weight: with ``source_depths`` (the geometric-consistency
            pass), each source's cost grows by this times the forward-backward
            reprojection error through its depth map, in pixels, capped at
            ``geometric_max_px`` (COLMAP's 0.3 and 3 px).
        geometric_max_px: the cap of that error.
        geometric_iters: the ``iters`` of :func:`geometric_consistency_pass`'s
            second pass (one level at full resolution: it starts from the
            first pass's depth).
        subpixel_px: after the last iteration, fit a parabola to each
            pixel's cost at its plane and this many pixels either side along
            the epipolar line, and keep the vertex where it costs less
            (0: off).
        propagate_best: how many of the 8 neighbours' planes each pixel tries
            per iteration: all 8 (Gipuma's pattern), or those whose own planes
            cost least at their own pixels (fewer to score).
        median_passes: after the fills, replace each pixel's plane by the
            colour-weighted median of its neighbours' planes continued to it
            (:func:`gdmvs.plane_median.plane_median`, guided by the reference
            image) this many times; 0 turns it off.
        median_radius: that window's half-size in samples (a checkerboard of
            the ``(2 r + 1)^2`` grid: 2 gives 13 samples, 3 25).
        median_step: pixels between its samples (radius 2, step 4: 17 x 17
            pixels).
        median_sigma: colour scale of its weights (the Euclidean distance of
            two pixels' colours in [0, 1]).
        median_levels: apply it once at the end of every level but the finest
            too (with that level's image), so that each finer level starts
            from the filtered planes (the coarse prior's costs stay the
            search's).
        median_between: apply it once between the finest level's
            iterations too, each plane it changed then scored afresh, so
            that its later iterations start from filtered planes (new in
            this release; docs/design.md, step 9).
        median_cost_scale: a neighbour's vote in the median is also weighted
            ``exp(-cost / median_cost_scale)``, ``cost`` its plane's
            photometric cost (``PatchMatchResult.cost``: 1 without texture),
            so that well-matched planes outvote poorly matched ones; 0 turns
            it off (the colour weights alone). ``median_cost_scale=0,
            median_passes=1, median_radius=3, median_step=2`` are the
            previous release's settings (docs/design.md, step 9).
        chunk_pixels: pixels evaluated at once; bounds the memory. A window
            of more than 25 samples scores proportionally fewer at once
            (:attr:`chunk`), so that a chunk's sample arrays stay as large.
        seed: seed of the random planes (the result is deterministic).

    Example:
        >>> cfg = PatchMatchConfig()
        >>> cfg.window_samples, cfg.iters
        (25, (4, 2, 2))
        >>> PatchMatchConfig(top_k=0)
        Traceback (most recent call last):
        ...
        gdmvs.errors.InputError: PatchMatchConfig.top_k: expected an int >= 1, got 0
    """

    iters: tuple[int, ...] = (4, 2, 2)
    window_radius: int = 3
    window_step: int = 1
    window_pattern: str = "checkerboard"
    sigma_color: float = 0.1
    sigma_space: float = 4.0
    colour: bool = False
    colour_coarse: bool = True
    view_selection: str = "weighted"
    view_sigma: float = 0.15
    top_k: int = 2
    prior_weight: float = 0.05
    prior_scale: float = 0.2
    coarse_prior_cost: float = 0.3
    perturb_px: float = 2.0
    perturb_normal: float = 0.3
    perturb_normal_finest: bool = False
    random_per_iter: int = 1
    min_texture: float = 2e-3
    outside_cost: float = 0.5
    speckle_size: int = 100
    speckle_px: float = 1.0
    fill_occluded: bool = True
    edge_fill: bool = True
    occlusion_tol: float = 0.02
    weak_match_cost: float = 2.0
    use_network_seed: bool = True
    use_propagation: bool = True
    geometric_weight: float = 0.3
    geometric_max_px: float = 3.0
    geometric_iters: tuple[int, ...] = (1,)
    subpixel_px: float = 0.0
    propagate_best: int = 2
    median_passes: int = 2
    median_radius: int = 2
    median_step: int = 4
    median_sigma: float = 0.1
    median_levels: bool = True
    median_between: bool = True
    median_cost_scale: float = 0.7
    chunk_pixels: int = 1 << 16
    seed: int = 0

    def __post_init__(self) -> None:
        if (
            not isinstance(self.iters, tuple)
            or not self.iters
            or not all(
                isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in self.iters
            )
        ):
            raise InputError(
                "PatchMatchConfig.iters", "a non-empty tuple of ints >= 0", repr(self.iters)
            )
        ints = {
            "window_radius": 1,
            "window_step": 1,
            "top_k": 1,
            "random_per_iter": 0,
            "propagate_best": 1,
            "speckle_size": 0,
            "median_passes": 0,
            "median_radius": 1,
            "median_step": 1,
            "chunk_pixels": 1,
            "seed": 0,
        }
        for name, low in ints.items():
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise InputError(f"PatchMatchConfig.{name}", f"an int >= {low}", repr(v))
        if (
            not isinstance(self.geometric_iters, tuple)
            or not self.geometric_iters
            or not all(
                isinstance(i, int) and not isinstance(i, bool) and i >= 0
                for i in self.geometric_iters
            )
        ):
            raise InputError(
                "PatchMatchConfig.geometric_iters",
                "a non-empty tuple of ints >= 0",
                repr(self.geometric_iters),
            )
        for name in (
            "geometric_weight",
            "sigma_color",
            "prior_weight",
            "perturb_px",
            "perturb_normal",
            "min_texture",
            "outside_cost",
            "occlusion_tol",
            "weak_match_cost",
            "subpixel_px",
            "coarse_prior_cost",
            "median_cost_scale",
        ):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not v >= 0 or not math.isfinite(v):
                raise InputError(f"PatchMatchConfig.{name}", "a finite number >= 0", repr(v))
        if self.window_pattern not in ("grid", "checkerboard"):
            raise InputError(
                "PatchMatchConfig.window_pattern",
                "'grid' or 'checkerboard'",
                repr(self.window_pattern),
            )
        if self.view_selection not in ("weighted", "topk"):
            raise InputError(
                "PatchMatchConfig.view_selection", "'weighted' or 'topk'", repr(self.view_selection)
            )
        for name in (
            "sigma_space",
            "prior_scale",
            "view_sigma",
            "geometric_max_px",
            "speckle_px",
            "median_sigma",
        ):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not v > 0 or not math.isfinite(v):
                raise InputError(f"PatchMatchConfig.{name}", "a finite number > 0", repr(v))

    @property
    def window_samples(self) -> int:
        """Samples in the matching window.

        Example:
            >>> PatchMatchConfig(window_pattern="grid").window_samples
            49
        """
        return len(_window_offsets(self, torch.device("cpu")))

    @property
    def chunk(self) -> int:
        """Pixels whose grey planes are scored at once: :meth:`chunk_for` one channel."""
        return self.chunk_for(1)

    def chunk_for(self, channels: int) -> int:
        """Pixels scored at once with ``channels`` image channels: fewer for large windows.

        A chunk's ``(pixels, channels, samples)`` arrays are capped at
        :data:`_CHUNK_SAMPLES` (32768 pixels of a 25-sample grey window):
        larger ones outgrow the CPU's cache (on a 32 MB L3, the real pair's
        refinement took 2.20 s with 65536 pixels of 25 samples at a time,
        1.38 s with 32768; with 49 samples 2.90 s at 33436 and 1.93 s at
        16718; colour at 640x480 4.2 s with 32768 pixels, 2.3 s with 10922;
        docs/performance.md).

        Example:
            >>> cfg = PatchMatchConfig()
            >>> cfg.chunk, cfg.chunk_for(3), PatchMatchConfig(window_pattern="grid").chunk
            (32768, 10922, 16718)
        """
        return max(1, min(self.chunk_pixels, _CHUNK_SAMPLES // (self.window_samples * channels)))

    def replace(self, **changes: object) -> PatchMatchConfig:
        """A copy with some fields changed (configs are never mutated)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


class PatchMatchResult(NamedTuple):
    """What :func:`patchmatch_refine` returns, at the input resolution.

    Attributes:
        depth: ``(H, W)`` refined z-depth, in the unit of the poses.
        normals: ``(H, W, 3)`` unit normals in the reference camera's frame,
            facing the camera.
        cost: ``(H, W)`` the photometric cost ``1 - NCC`` averaged over the
            best sources, in [0, 2]; ``1`` where the window has no texture.
            It is the search's plane's, before the fills and the plane
            median (``median_passes``) move the depth.
        matched: ``(H, W)`` bool, the window had texture and some source saw
            the final plane unoccluded: the depth there is the photometric match.
        hidden: ``(H, W)`` bool, no source sees the pixel's point (outside
            every source image, behind it, or occluded by a nearer reference
            pixel, :func:`occluded_in_all`); with ``fill_occluded`` its depth
            was filled in from the surface behind, or, at the edge of the
            sources' view (``edge_fill``), from the surface running out of it.
        speckle: ``(H, W)`` bool, pixels some source sees whose match was a
            small segment (``speckle_size``, :func:`small_segments`),
            removed and filled like the hidden ones.
    """

    depth: Tensor
    normals: Tensor
    cost: Tensor
    matched: Tensor
    hidden: Tensor
    speckle: Tensor


def plane_depth_at(inv_depth: Tensor, normal: Tensor, ray_from: Tensor, ray_to: Tensor) -> Tensor:
    """Inverse depth at another pixel of the plane through a pixel's point.

    The plane through ``X = ray_from / inv_depth`` with normal ``normal`` meets
    the ray ``ray_to`` (both rays ``K^-1 [u, v, 1]``) at inverse depth
    ``inv_depth (n . ray_to) / (n . ray_from)``.

    Args:
        inv_depth: ``(*)`` inverse z-depth at the first pixel.
        normal: ``(*, 3)`` plane normals.
        ray_from: ``(*, 3)`` the first pixel's ray.
        ray_to: ``(*, 3)`` the second pixel's ray.

    Returns:
        ``(*)`` inverse depth at the second pixel; ``<= 0`` (or not finite) where
        the plane does not meet that ray in front of the camera.

    Example:
        >>> n = torch.tensor([0.0, 0.0, -1.0])  # fronto-parallel
        >>> ray, other = torch.tensor([0.0, 0, 1]), torch.tensor([0.3, 0, 1])
        >>> plane_depth_at(torch.tensor(0.5), n, ray, other)
        tensor(0.5000)
    """
    num = (normal * ray_to).sum(-1)
    den = (normal * ray_from).sum(-1)
    return inv_depth * num / den


class _Scene(NamedTuple):
    """Per-level precomputation of :func:`patchmatch_refine` (a plain object, never stored).

    Pixels are held in checkerboard order: every pixel of colour 0 (``u + v``
    even), then every pixel of colour 1, so that each half of a red-black
    update and each chunk of it is a contiguous slice. ``order[i]`` is the
    raster index of position ``i``, ``pos`` the inverse. ``N = H W`` pixels,
    ``n`` window samples, ``S`` sources. Source positions are homogeneous in
    grid units (``[-1, 1]`` across the image), as ``grid_sample`` reads them.
    """

    size: tuple[int, int]
    order: Tensor  # (N,) raster index of each position
    pos: Tensor  # (N,) position of each raster index
    half: int  # positions [0, half) are colour 0
    uv: Tensor  # (N, 2) integer pixel coordinates
    ref_centered: Tensor  # (N, C, n) float16 w (I - mu) / sigma, zero where untextured
    ref_centered_sum: Tensor  # (N, C) the sum of each pixel's ref_centered (about 0)
    ref_weights: Tensor  # (N, n) float16 window weights; (1, n) float32 when shared
    ref_weight_norm: Tensor  # (N,) 1 / the sum of each pixel's ref_weights; (1,) when shared
    textured: Tensor  # (N,) bool: the window has texture (else the prior decides)
    rays: Tensor  # (N, 3) K_ref^-1 [u, v, 1]
    ray_norms: Tensor  # (N,) their lengths
    k_inv_cols: Tensor  # (3, 2) the first two columns of K_ref^-1
    window: Tensor  # (3, n) [1, du, dv] of each window sample
    base: Tensor  # (S, N, 3) K_s R_s K_ref^-1 [u, v, 1], grid units
    step: Tensor  # (S, 2, 3) K_s R_s K_ref^-1 [1, 0, 0] and [0, 1, 0], grid units
    epipole: Tensor  # (S, 3) K_s t_s, grid units
    px_per_grid: Tensor  # (2,) ((W - 1) / 2, (H - 1) / 2)
    sources: Tensor  # (S, C, H, W) grey (C = 1) or colour source images
    inv_lo: Tensor | None  # (N,) smallest inverse depth seen by some source (None: not needed)
    inv_hi: Tensor | None  # (N,) largest
    prior_inv: Tensor  # (N,) the network's inverse depth
    prior_conf: Tensor  # (N,) the network's confidence
    geo: _Geometric | None  # the sources' depth maps, for the geometric-consistency term
    outside_cost: float  # a source's cost of a plane it does not see
    chunk: int  # positions scored at once (PatchMatchConfig.chunk_for this level's channels)


class _Geometric(NamedTuple):
    """What the geometric-consistency term needs (scene units: translations / scale)."""

    depth: Tensor  # (S, 1, H, W) the sources' depth maps, 0 where unknown
    R: Tensor  # (S, 3, 3) src_R_ref
    t: Tensor  # (S, 3) src_t_ref
    K_src: Tensor  # (S, 3, 3)
    K_src_inv: Tensor  # (S, 3, 3)
    K_ref: Tensor  # (3, 3)
    weight: float
    max_px: float


Pixels = slice | Tensor
"""A set of positions: a contiguous slice, or an index tensor."""


def _grey(images: Tensor, colour: bool) -> Tensor:
    """``(V, 3, H, W)`` RGB in [0, 1] -> ``(V, 1, H, W)`` luma (ITU-R BT.601), or the RGB itself.

    The weights are written out rather than taken from kornia, whose first
    import costs half a second, a tenth of the refinement's budget at 640 px.
    """
    if colour:
        return images
    r, g, b = images.unbind(1)
    return (0.299 * r + 0.587 * g + 0.114 * b)[:, None]


def _window_offsets(cfg: PatchMatchConfig, device: torch.device) -> Tensor:
    """``(n, 2)`` integer ``(du, dv)`` offsets of the window, row-major.

    Example:
        >>> cfg = PatchMatchConfig(window_radius=1, window_step=1)
        >>> _window_offsets(cfg, torch.device("cpu")).tolist()
        [[-1, -1], [1, -1], [0, 0], [-1, 1], [1, 1]]
    """
    r = torch.arange(-cfg.window_radius, cfg.window_radius + 1, cfg.window_step, device=device)
    dv, du = torch.meshgrid(r, r, indexing="ij")
    offsets = torch.stack([du, dv], dim=-1).reshape(-1, 2)
    if cfg.window_pattern == "checkerboard":
        offsets = offsets[offsets.sum(-1) % 2 == 0]
    return offsets


def _reference_windows(
    ref: Tensor, offsets: Tensor, cfg: PatchMatchConfig, pos: Tensor, chunk: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Window weights and standardised intensities of the reference, in position order.

    The two ``(N, n)`` arrays are most of the refinement's memory, so they are
    kept in float16 (half of float32's bytes; a 49-sample window then takes
    what 25 samples took in float32), each with a float32 correction
    that keeps the NCC exact for the rounded values: the weights' ``1 /
    sum`` (the sources' window means and variances use the rounded weights,
    renormalised) and the centred values' sum (``sum_i a_i (v_i - m) = sum_i
    a_i v_i - m sum_i a_i``, so the rounding never lets a source's mean leak
    into the covariance).

    Args:
        ref: ``(C, H, W)`` the reference, grey (``C = 1``) or colour.
        offsets: ``(n, 2)`` window offsets.
        cfg: the settings.
        pos: ``(N,)`` the position of each raster pixel (written there
            directly: no reordered copy of the ``(N, n)`` arrays is made).
        chunk: pixels whose windows are built at once
            (:meth:`PatchMatchConfig.chunk_for` the reference's channels).

    Returns:
        ``(centered (N, C, n) float16, centered_sum (N, C), weights (N, n)
        float16 or (1, n), weight_norm (N,) or (1,), textured (N,))``: the
        weights are shared by every pixel (float32, summing to 1) when
        ``sigma_color`` is 0; ``centered`` is ``w (I - mu) / sigma`` with
        ``w`` the renormalised rounded weights, divided by the number of
        textured channels, so that its dot product with source samples,
        centred and normalised by their spread, is the mean NCC.
    """
    C, H, W = ref.shape
    r, n = cfg.window_radius, len(offsets)
    dev, half = ref.device, torch.float16
    pad = F.pad(ref[None], (r, r, r, r), mode="replicate")[0]
    logw0 = (-(offsets.to(ref.dtype) ** 2).sum(-1) / (2 * cfg.sigma_space**2))[None]
    shared = cfg.sigma_color == 0
    centered = torch.empty(H * W, C, n, dtype=half, device=dev)
    centered_sum = torch.empty(H * W, C, dtype=ref.dtype, device=dev)
    if shared:
        weights, weight_norm = torch.softmax(logw0, -1), torch.ones(1, device=dev)
    else:
        weights = torch.empty(H * W, n, dtype=half, device=dev)
        weight_norm = torch.empty(H * W, dtype=ref.dtype, device=dev)
    textured = torch.empty(H * W, dtype=torch.bool, device=dev)
    # Rows in blocks of about chunk pixels: the (pixels, n) temporaries stay small.
    rows = max(1, chunk // W)
    for y0 in range(0, H, rows):
        y1 = min(y0 + rows, H)
        vals = torch.stack(
            [pad[:, r + dv + y0 : r + dv + y1, r + du : r + du + W] for du, dv in offsets.tolist()],
            -1,
        )
        vals = vals.reshape(C, -1, n).transpose(0, 1)  # (P, C, n)
        block = pos[y0 * W : y1 * W]
        if shared:
            w = weights
        else:
            centre = ref[:, y0:y1].reshape(C, -1).T[..., None]
            logw = logw0 - (vals - centre).square().mean(1) / (2 * cfg.sigma_color**2)
            w_half = torch.softmax(logw, dim=-1).to(half)  # (P, n)
            norm = w_half.sum(-1, dtype=ref.dtype).reciprocal()
            weights[block], weight_norm[block] = w_half, norm
            w = w_half * norm[:, None]  # the weights the sources' statistics use
        mu = (w[:, None] * vals).sum(-1, keepdim=True)
        sigma = (w[:, None] * (vals - mu) ** 2).sum(-1).clamp_min(0).sqrt()  # (P, C)
        ok = sigma >= max(cfg.min_texture, 1e-6)
        c = torch.where(
            ok[..., None],
            w[:, None] * (vals - mu) / sigma.clamp_min(1e-6)[..., None],
            torch.zeros_like(vals),
        )
        # Each channel's NCC counts by its share of the textured channels.
        c = (c / ok.sum(-1).clamp_min(1)[:, None, None]).to(half)
        centered[block] = c
        centered_sum[block] = c.sum(-1, dtype=ref.dtype)
        textured[block] = ok.any(-1)
    return centered, centered_sum, weights, weight_norm, textured


def _visible_inverse_depth(
    pix: Tensor, K: Tensor, src_T_ref: Tensor, H: int, W: int
) -> tuple[Tensor, Tensor]:
    """Union over sources of the inverse depths whose match lies in the source image.

    Each source's segment is the positive-depth part of the epipolar line
    (kept :data:`_SEGMENT_EDGE_PX` from the epipole and the vanishing point)
    inside its image; it is mapped to inverse depth by eq. 3-4. No depth
    bound is involved.

    Args:
        pix: ``(N, 2)`` reference pixels.
        K: ``(V, 3, 3)`` intrinsics, reference first.
        src_T_ref: ``(S, 4, 4)``.
        H: image height.
        W: image width.

    Returns:
        ``(inv_lo (N,), inv_hi (N,))``; both 0 where no source sees the ray.
    """
    lines = G.epipolar_lines(pix[None], K[:1], K[1:], src_T_ref, H, W)  # (S, N, ...)
    lam_in, lam_out = G.clip_line_to_image(lines.origin, lines.direction, H, W)
    lo = torch.maximum(lines.lam_min + _SEGMENT_EDGE_PX, lam_in)
    hi = torch.minimum(lines.lam_max - _SEGMENT_EDGE_PX, lam_out)
    ok = lines.valid & (hi > lo)
    zero = torch.zeros_like(lo)
    lo, hi = torch.where(ok, lo, zero), torch.where(ok, hi, zero)
    d_near = G.depth_from_lam(lo, lines, K[1:])[0]
    d_far = G.depth_from_lam(hi, lines, K[1:])[0]
    ok = ok & (d_near > 0) & (d_far > d_near) & torch.isfinite(d_far)
    inv_near = torch.where(ok, 1.0 / d_near.clamp_min(1e-30), zero)
    inv_far = torch.where(ok, 1.0 / d_far.clamp_min(1e-30), torch.full_like(lo, math.inf))
    seen = ok.any(0)
    inv_hi = inv_near.amax(0)
    inv_lo = torch.where(seen, inv_far.amin(0), torch.zeros_like(inv_hi))
    return inv_lo, inv_hi


def _prepare(
    images: Tensor,
    K: Tensor,
    src_T_ref: Tensor,
    prior_depth: Tensor,
    prior_conf: Tensor,
    cfg: PatchMatchConfig,
    src_depth: Tensor | None = None,
    segments: bool = True,
    colour: bool = False,
) -> _Scene:
    """One pyramid level's :class:`_Scene`.

    ``segments``: find each pixel's visible inverse-depth segment (only the
    random planes read it, so only the coarsest level needs it).
    """
    H, W = images.shape[-2:]
    dev = images.device
    grey = _grey(images, colour)
    offsets = _window_offsets(cfg, dev)
    pix = G.pixel_grid(H, W, torch.float32, dev)
    black = (pix.sum(-1).long() % 2).bool()
    order = torch.cat([(~black).nonzero().squeeze(1), black.nonzero().squeeze(1)])
    pos = torch.empty_like(order)
    pos[order] = torch.arange(H * W, device=dev)
    pix = pix[order]
    centered, centered_sum, weights, weight_norm, textured = _reference_windows(
        grey[0], offsets, cfg, pos, cfg.chunk_for(grey.shape[1])
    )
    K_inv = torch.linalg.inv(K[0])
    rays = G._apply(K_inv, G._homogeneous(pix))
    window = torch.cat([torch.ones_like(offsets[:, :1]), offsets], -1).T.float()
    to_grid = torch.tensor(
        [[2.0 / max(W - 1, 1), 0, -1], [0, 2.0 / max(H - 1, 1), -1], [0, 0, 1]], device=dev
    )
    M = to_grid @ K[1:] @ src_T_ref[:, :3, :3] @ K_inv  # (S, 3, 3)
    # In chunks of pixels: the lines are a dozen (S, N, 3) tensors at once.
    inv_lo = inv_hi = None
    if segments:
        parts = [
            _visible_inverse_depth(part, K, src_T_ref, H, W)
            for part in torch.split(pix, cfg.chunk_pixels)
        ]
        inv_lo = torch.cat([lo for lo, _ in parts])
        inv_hi = torch.cat([hi for _, hi in parts])
    return _Scene(
        size=(H, W),
        order=order,
        pos=pos,
        half=int((~black).sum()),
        uv=pix.long(),
        ref_centered=centered,
        ref_centered_sum=centered_sum,
        ref_weights=weights,
        ref_weight_norm=weight_norm,
        textured=textured,
        rays=rays,
        ray_norms=rays.norm(dim=-1),
        k_inv_cols=K_inv[:, :2],
        window=window,
        base=G._apply(M, G._homogeneous(pix).expand(len(M), -1, -1)),
        step=M[:, :, :2].transpose(1, 2),
        epipole=(to_grid @ K[1:] @ src_T_ref[:, :3, 3:]).squeeze(-1),
        px_per_grid=torch.tensor([max(W - 1, 1) / 2.0, max(H - 1, 1) / 2.0], device=dev),
        sources=grey[1:].contiguous(),
        inv_lo=inv_lo,
        inv_hi=inv_hi,
        prior_inv=1.0 / prior_depth.reshape(-1)[order],
        prior_conf=prior_conf.reshape(-1)[order],
        geo=None
        if src_depth is None
        else _Geometric(
            depth=src_depth[:, None].contiguous(),
            R=src_T_ref[:, :3, :3],
            t=src_T_ref[:, :3, 3],
            K_src=K[1:],
            K_src_inv=torch.linalg.inv(K[1:]),
            K_ref=K[0],
            weight=cfg.geometric_weight,
            max_px=cfg.geometric_max_px,
        ),
        outside_cost=cfg.outside_cost,
        chunk=cfg.chunk_for(grey.shape[1]),
    )


def _source_costs(sc: _Scene, px: Pixels, inv: Tensor, normal: Tensor) -> Tensor:
    """``(S, P)`` per-source ``1 - NCC`` of planes at positions ``px`` (one chunk).

    The plane-induced homography of each pixel is affine in the window
    offset before dehomogenising: with ``i_q = i + c (n . K^-1 [du, dv, 0])``
    the plane's inverse depth at the sample (``c = i / (n . ray)``), the source
    position is ``h = (a + i e) + du (m_u + c n_u e) + dv (m_v + c n_v e)``
    with ``a = M [u, v, 1]``, ``m_u, m_v`` the first two columns of
    ``M = K_s R K_ref^-1`` and ``e = K_s t``. So the window is one small
    matrix product per pixel, ``(3, 3) @ (3, n)``, done for the chunk as one
    ``mm``. A source that sees the window's centre behind it or outside its
    image costs ``outside_cost`` (and has no geometric term).
    """
    c = inv / (normal * sc.rays[px]).sum(-1)  # (P,)
    cu = c * (normal @ sc.k_inv_cols[:, 0])
    cv = c * (normal @ sc.k_inv_cols[:, 1])
    a = sc.ref_centered[px]  # (P, C, n) float16: each product below is float32
    a_sum = sc.ref_centered_sum[px]  # (P, C)
    shared_w = sc.ref_weights.shape[0] == 1  # no colour term: one window for every pixel
    w = sc.ref_weights[0] if shared_w else sc.ref_weights[px]
    norm = sc.ref_weight_norm[0] if shared_w else sc.ref_weight_norm[px][:, None]
    P, _, n = a.shape
    out, seen = [], []
    for s in range(sc.base.shape[0]):
        e = sc.epipole[s]
        col0 = torch.addcmul(sc.base[s, px], inv[:, None], e)
        colu = torch.addcmul(sc.step[s, 0], cu[:, None], e)
        colv = torch.addcmul(sc.step[s, 1], cv[:, None], e)
        hom = torch.stack([col0, colu, colv], dim=-1)  # (P, 3, 3)
        h = (hom.reshape(P * 3, 3) @ sc.window).reshape(P, 3, n)
        grid = (h[:, :2] * h[:, 2:].reciprocal()).transpose(1, 2)  # (P, n, 2)
        vals = _sample(sc.sources[s : s + 1], grid)
        if shared_w:
            mean = vals @ w
            var = (vals * vals) @ w - mean * mean
        else:
            wv = w[:, None] * vals
            mean = wv.sum(-1) * norm
            var = (wv * vals).sum(-1) * norm - mean * mean
        cov = (a * vals).sum(-1) - mean * a_sum  # (P, C): sum_i a_i (v_i - mean)
        ncc = torch.where(var > 1e-10, cov / var.clamp_min(1e-10).sqrt(), torch.zeros_like(cov))
        ncc = ncc.sum(-1)
        inside = (col0[:, 2] > 0) & (col0[:, :2].abs() <= col0[:, 2:]).all(-1)
        out.append(1.0 - ncc.clamp(-1, 1))
        seen.append(inside)
    costs = torch.stack(out)
    if sc.geo is not None:
        costs = costs + _geometric_costs(sc, sc.geo, px, inv)
    return torch.where(torch.stack(seen), costs, torch.full_like(costs, sc.outside_cost))


def _geometric_costs(sc: _Scene, geo: _Geometric, px: Pixels, inv: Tensor) -> Tensor:
    """``(S, P)`` ``weight * min(e, max_px)``, ``e`` the forward-backward reprojection error.

    The hypothesis' point is projected into each source, the source's depth
    read there (bilinear, where its four pixels have a depth), that point projected back
    into the reference; ``e`` is the distance, in reference pixels, from
    where it started (COLMAP's geometric consistency, Schönberger et al.
    2016, Sec. 4.3). Pixels are scale-free, so the term keeps scale
    equivariance. Where the source has no depth, ``e`` is the cap.
    """
    H, W = sc.size
    X = sc.rays[px] / inv[:, None]  # (P, 3) reference camera
    Xs = torch.einsum("sij,pj->spi", geo.R, X) + geo.t[:, None]  # (S, P, 3)
    q = torch.einsum("sij,spj->spi", geo.K_src, Xs)
    z = q[..., 2]
    uv = q[..., :2] / z.clamp_min(1e-12)[..., None]
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], device=uv.device)
    grid = (uv * scale - 1)[:, :, None]  # (S, P, 1, 2)
    # Bilinear in the source's depth, where all four neighbours have one: nearest
    # (COLMAP's) adds up to half a pixel of error, a cost that rivals the NCC's.
    d = F.grid_sample(geo.depth, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    known = F.grid_sample(
        (geo.depth > 0).to(geo.depth.dtype), grid, mode="bilinear", align_corners=True
    )
    d = torch.where(known > 0.999, d, torch.zeros_like(d))[:, 0, :, 0]  # (S, P)
    pix = torch.cat([uv, torch.ones_like(z)[..., None]], -1)
    back = torch.einsum("sij,spj->spi", geo.K_src_inv, pix) * d[..., None]  # source camera
    Xr = torch.einsum("sji,spj->spi", geo.R, back - geo.t[:, None])  # R^T (X - t)
    p = Xr @ geo.K_ref.T
    ok = (z > 0) & (d > 0) & (p[..., 2] > 0)
    ref_uv = sc.uv[px].to(p.dtype)
    err = (p[..., :2] / p[..., 2:].clamp_min(1e-12) - ref_uv).norm(dim=-1)
    err = torch.where(ok, err.clamp(max=geo.max_px), torch.full_like(err, geo.max_px))
    return geo.weight * err


def _sample(image: Tensor, grid: Tensor) -> Tensor:
    """Bilinear samples ``(P, n)`` of a ``(1, 1, H, W)`` image at grid positions ``(P, n, 2)``.

    ``grid_sample`` parallelises over its batch only, so the pixels are split
    into one batch item per thread (1.7x faster on 2 cores), the remainder
    read apart.
    """
    P, n, _ = grid.shape
    C = image.shape[1]
    split = max(1, min(torch.get_num_threads(), P))
    bulk = P - P % split
    parts = []
    for g, b in ((grid[:bulk], split), (grid[bulk:], 1)):
        if len(g):
            parts.append(
                F.grid_sample(
                    image.expand(b, -1, -1, -1),
                    g.reshape(b, -1, n, 2),
                    mode="bilinear",
                    padding_mode="border",
                    align_corners=True,
                )
                .transpose(0, 1)
                .reshape(C, -1, n)
                .transpose(0, 1)
            )
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def _aggregate(costs: Tensor, k: int) -> Tensor:
    """Mean of the ``k`` best source costs ``(S, P) -> (P,)``; symmetric in the sources."""
    if costs.shape[0] == 1:
        return costs[0]
    if costs.shape[0] > k:
        costs = torch.topk(costs, k, dim=0, largest=False, sorted=True).values
    else:
        costs = torch.sort(costs, dim=0).values
    return costs.mean(0)


def _view_weights(best: Tensor, sigma: float) -> Tensor:
    """``(S, P)`` soft view selection from each source's best cost over the candidates.

    A source in which some candidate plane matches well is likely to see the
    pixel; one where none does is likely occluded (ACMM's reasoning, made
    soft): ``w_s ~ exp(-best_s^2 / (2 sigma^2))``, normalised over the sources.
    Every candidate of the pixel is then scored with the same weights, so a
    plane is never preferred for being visible in fewer sources.
    """
    return torch.softmax(-best.square() / (2 * sigma**2), dim=0)


def _prior_cost(sc: _Scene, px: Pixels, inv: Tensor, cfg: PatchMatchConfig) -> Tensor:
    """``(P,)`` ``w c huber(log(d / d_net), prior_scale)``: scale-free, so it needs no depth unit.

    Quadratic within ``prior_scale`` of the network's depth, so it barely moves
    a well-matched optimum near the seed; linear beyond, so a photometric
    match can still correct a large error of the network.
    """
    if cfg.prior_weight == 0:
        return torch.zeros_like(inv)
    x = (sc.prior_inv[px] / inv).log().abs()
    tau = cfg.prior_scale
    huber = torch.where(x < tau, 0.5 * x * x / tau, x - 0.5 * tau)
    return cfg.prior_weight * sc.prior_conf[px] * huber


def _px_per_inverse_depth(sc: _Scene, px: Pixels, inv: Tensor, chunk: int) -> Tensor:
    """``(P,)`` how fast the match moves with inverse depth, pixels per unit, fastest source.

    With ``x(i) = (a + i e) / (a_z + i e_z)`` the match at inverse depth ``i``,
    ``dx/di = (e a_z - a e_z) / (a_z + i e_z)^2``; the largest over the sources
    that see the point converts a perturbation in pixels to inverse depth.
    ``chunk`` pixels at a time (the ``(S, P, 2)`` temporaries of a whole half
    of a large image would be a peak of the refinement's memory).
    """
    if isinstance(px, slice) and px.stop - px.start > chunk:
        out = torch.empty_like(inv)
        for p, j in _chunks(px, chunk):
            out[j] = _px_per_inverse_depth(sc, p, inv[j], chunk)
        return out
    a = sc.base[:, px]  # (S, P, 3)
    e = sc.epipole[:, None]  # (S, 1, 3)
    z = a[..., 2] + inv * e[..., 2]
    d = (e[..., :2] * a[..., 2:] - a[..., :2] * e[..., 2:]) / z.square().clamp_min(1e-30)[..., None]
    rate = torch.where(z > 0, (d * sc.px_per_grid).norm(dim=-1), torch.zeros_like(z))
    return rate.amax(0).clamp_min(1e-12)


def _random_normals(ray: Tensor, gen: torch.Generator) -> Tensor:
    """``(P, 3)`` unit normals uniform over the hemisphere facing each ray."""
    n = F.normalize(torch.randn(ray.shape, generator=gen, device=ray.device), dim=-1)
    return torch.where((n * ray).sum(-1, True) > 0, -n, n)


def _perturb_normals(normal: Tensor, angle: float, gen: torch.Generator) -> Tensor:
    """``(P, 3)`` normals moved by a random vector of about ``angle`` radians."""
    noise = torch.randn(normal.shape, generator=gen, device=normal.device)
    return F.normalize(normal + angle * noise, dim=-1)


def _uniform(n: int, gen: torch.Generator, device: torch.device) -> Tensor:
    return torch.rand(n, generator=gen, device=device)


def _random_planes(
    sc: _Scene, gen: torch.Generator, px: Pixels = slice(None)
) -> tuple[Tensor, Tensor]:
    """Planes drawn on each pixel's visible epipolar segment: uniform inverse depth, random normal.

    Where no source sees the ray (an empty segment) the network's depth is
    taken instead, so the plane is always usable.
    """
    assert sc.inv_lo is not None and sc.inv_hi is not None, "a level without segments"
    lo, hi = sc.inv_lo[px], sc.inv_hi[px]
    inv = lo + _uniform(len(lo), gen, lo.device) * (hi - lo)
    inv = torch.where(hi > 0, inv, sc.prior_inv[px])
    return inv, _random_normals(sc.rays[px], gen)


def _usable(sc: _Scene, px: Pixels, inv: Tensor, normal: Tensor) -> Tensor:
    """``(P,)`` the plane is in front of the camera at the pixel and faces it."""
    facing = -(normal * sc.rays[px]).sum(-1) > _MIN_FACING * sc.ray_norms[px]
    return torch.isfinite(inv) & (inv > 0) & facing


def _chunks(px: slice, size: int) -> list[tuple[slice, slice]]:
    """``(absolute, relative)`` sub-slices of ``px`` of at most ``size`` positions."""
    start, stop = px.start, px.stop
    return [
        (slice(i, min(i + size, stop)), slice(i - start, min(i + size, stop) - start))
        for i in range(start, stop, size)
    ]


class _State:
    """The planes being refined at one level (local to one call of :func:`patchmatch_refine`).

    ``weights`` are the per-pixel view weights of the current iteration
    (``view_selection="weighted"``): every candidate a pixel is offered is
    scored with them, and ``cost`` is the current plane's cost under them.
    ``per_source`` ``(S, N)`` holds each source's cost of the current plane,
    so that a plane is scored once when it is taken, not again at every
    iteration (only the view weights that combine them change).
    """

    def __init__(
        self, sc: _Scene, seeds: list[tuple[Tensor, Tensor]], cfg: PatchMatchConfig
    ) -> None:
        self.sc, self.cfg = sc, cfg
        N, S = len(sc.order), sc.base.shape[0]
        dev = sc.rays.device
        self.inv = torch.empty(N, device=dev)
        self.normal = torch.empty(N, 3, device=dev)
        self.weights = torch.full((S, N), 1.0 / S, device=dev)
        self.photo = torch.empty(N, device=dev)
        self.cost = torch.empty(N, device=dev)
        self.per_source = torch.empty(S, N, device=dev)
        self.select(slice(0, N), seeds, first_is_current=False)

    def _score(
        self, px: Pixels, per_source: Tensor, weights: Tensor, inv: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Photometric and total cost of ``(S, P)`` per-source costs."""
        if self.cfg.view_selection == "topk":
            photo = _aggregate(per_source, self.cfg.top_k)
        else:
            photo = (per_source * weights).sum(0)
        photo = torch.where(self.sc.textured[px], photo, torch.ones_like(photo))
        return photo, photo + _prior_cost(self.sc, px, inv, self.cfg)

    def select(
        self, px: slice, candidates: list[tuple[Tensor, Tensor]], first_is_current: bool = True
    ) -> None:
        """Score each pixel's candidate planes together and keep the best; renew the view weights.

        Each candidate is ``(inv (P,), normal (P, 3))`` over the positions
        ``px``; unusable ones (behind the camera, not facing it) are never kept.
        With ``first_is_current`` the first candidate is the pixels' current
        plane, whose per-source costs are known (``per_source``).
        """
        cfg, sc = self.cfg, self.sc
        for p, j in _chunks(px, sc.chunk):
            known = self.per_source[:, p] if first_is_current else None
            per = self._candidate_costs(p, j, candidates, known)
            usable = torch.stack([_usable(sc, p, inv[j], nrm[j]) for inv, nrm in candidates])
            per = torch.where(usable[:, None], per, torch.full_like(per, _UNSEEN_COST))
            weights = _view_weights(per.amin(0), cfg.view_sigma)
            self.weights[:, p] = weights
            scored = [
                self._score(p, per[c], weights, inv[j]) for c, (inv, _) in enumerate(candidates)
            ]
            best_cost = torch.full_like(per[0, 0], math.inf)
            best_photo = torch.empty_like(best_cost)
            best_inv = torch.empty_like(best_cost)
            best_normal = torch.empty_like(candidates[0][1][j])
            best_per = torch.empty_like(per[0])
            for c, (inv, nrm) in enumerate(candidates):
                photo, total = scored[c]
                better = usable[c] & (total < best_cost)
                best_cost = torch.where(better, total, best_cost)
                best_photo = torch.where(better, photo, best_photo)
                best_inv = torch.where(better, inv[j], best_inv)
                best_normal = torch.where(better[:, None], nrm[j], best_normal)
                best_per = torch.where(better, per[c], best_per)
            # A pixel with no usable candidate keeps the first (its current plane).
            none = torch.isinf(best_cost)
            if bool(none.any()):
                best_inv = torch.where(none, candidates[0][0][j], best_inv)
                best_normal = torch.where(none[:, None], candidates[0][1][j], best_normal)
                best_photo = torch.where(none, scored[0][0], best_photo)
                best_cost = torch.where(none, scored[0][1], best_cost)
                best_per = torch.where(none, per[0], best_per)
            self.inv[p], self.normal[p] = best_inv, best_normal
            self.photo[p], self.cost[p] = best_photo, best_cost
            self.per_source[:, p] = best_per

    def rescore(self, changed: Tensor) -> None:
        """Score each pixel's current plane afresh, as :meth:`select` of that plane alone would.

        ``changed`` ``(N,)`` marks the planes changed in place since they were
        scored; the others' per-source costs are still theirs and are not
        computed again (only their view weights and totals, which
        :meth:`select` of a single candidate renews).
        """
        sc, cfg = self.sc, self.cfg
        for p, _ in _chunks(slice(0, len(self.inv)), sc.chunk):
            inv, normal = self.inv[p], self.normal[p]
            per = self.per_source[:, p].clone()
            todo = changed[p].nonzero().squeeze(1)
            if len(todo):
                per[:, todo] = _source_costs(sc, todo + p.start, inv[todo], normal[todo])
            per = torch.where(_usable(sc, p, inv, normal), per, torch.full_like(per, _UNSEEN_COST))
            weights = _view_weights(per, cfg.view_sigma)
            self.weights[:, p] = weights
            self.photo[p], self.cost[p] = self._score(p, per, weights, inv)
            self.per_source[:, p] = per

    def _candidate_costs(
        self,
        p: slice,
        j: slice,
        candidates: list[tuple[Tensor, Tensor]],
        first: Tensor | None = None,
    ) -> Tensor:
        """``(C, S, P)`` per-source costs of every candidate at the chunk ``p``.

        ``first``: the first candidate's ``(S, P)`` costs where they are known.
        A candidate that is the first one's plane again (a neighbour that
        already shares the pixel's plane, as whole regions do once it has
        spread) is not evaluated twice: its costs are copied.
        """
        sc = self.sc
        first_inv, first_normal = candidates[0][0][j], candidates[0][1][j]
        if first is None:
            first = _source_costs(sc, p, first_inv, first_normal)
        out = [first]
        for inv, nrm in candidates[1:]:
            inv, nrm = inv[j], nrm[j]
            same = ((inv - first_inv).abs() <= 1e-6 * first_inv) & (nrm == first_normal).all(-1)
            if 4 * int(same.sum()) < len(same):  # few repeats: a gather would cost more
                out.append(_source_costs(sc, p, inv, nrm))
                continue
            costs = first.clone()
            todo = (~same).nonzero().squeeze(1)
            if len(todo):
                costs[:, todo] = _source_costs(sc, todo + p.start, inv[todo], nrm[todo])
            out.append(costs)
        return torch.stack(out)

    def costs(self, px: slice, inv: Tensor, normal: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Photometric and total cost ``(P,)`` of planes at ``px``, under the current weights.

        Returns ``(photo (P,), total (P,), per_source (S, P))``.
        """
        photo, cost = torch.empty_like(inv), torch.empty_like(inv)
        per_source = torch.empty(self.per_source.shape[0], len(inv), device=inv.device)
        for p, j in _chunks(px, self.sc.chunk):
            per = _source_costs(self.sc, p, inv[j], normal[j])
            per_source[:, j] = per
            photo[j], cost[j] = self._score(p, per, self.weights[:, p], inv[j])
        return photo, cost, per_source

    def offer(self, px: slice, inv: Tensor, normal: Tensor) -> None:
        """Keep each candidate plane that costs less than the pixel's current one.

        Most pixels get a new plane each time, so the whole slice is scored
        (no gathers); only when few do are they picked out first.
        """
        sc = self.sc
        cur = self.inv[px]
        same = ((inv - cur).abs() <= 1e-6 * cur) & (normal == self.normal[px]).all(-1)
        ok = _usable(sc, px, inv, normal) & ~same
        n_ok = int(ok.sum())
        if n_ok == 0:
            return
        if 2 * n_ok > len(ok):
            photo, cost, per = self.costs(px, inv, normal)
            better = ok & (cost < self.cost[px])
            self.inv[px] = torch.where(better, inv, cur)
            self.normal[px] = torch.where(better[:, None], normal, self.normal[px])
            self.photo[px] = torch.where(better, photo, self.photo[px])
            self.cost[px] = torch.where(better, cost, self.cost[px])
            self.per_source[:, px] = torch.where(better, per, self.per_source[:, px])
            return
        pick = ok.nonzero().squeeze(1)
        p, inv, normal = pick + px.start, inv[pick], normal[pick]
        photo = torch.empty_like(inv)
        cost = torch.empty_like(inv)
        per = torch.empty(self.per_source.shape[0], len(inv), device=inv.device)
        for i in range(0, len(p), sc.chunk):
            j = slice(i, i + sc.chunk)
            per[:, j] = _source_costs(sc, p[j], inv[j], normal[j])
            photo[j], cost[j] = self._score(p[j], per[:, j], self.weights[:, p[j]], inv[j])
        better = cost < self.cost[p]
        p = p[better]
        self.inv[p], self.normal[p] = inv[better], normal[better]
        self.photo[p], self.cost[p] = photo[better], cost[better]
        self.per_source[:, p] = per[:, better]

    def raster(self, x: Tensor) -> Tensor:
        """A per-position tensor ``(N, ...)`` back in raster order ``(H, W, ...)``."""
        out = torch.empty_like(x)
        out[self.sc.order] = x
        return out.reshape(*self.sc.size, *x.shape[1:])


# Propagation: the neighbours whose planes each pixel tries, (du, dv); all of
# the other colour of the checkerboard (odd |du| + |dv|), near and far as in
# Gipuma, so a good plane crosses a weakly textured region in a few iterations.
_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-5, 0), (5, 0), (0, -5), (0, 5))


def _neighbour(sc: _Scene, px: slice, du: int | Tensor, dv: int | Tensor) -> Tensor:
    """Positions of the pixels ``(du, dv)`` away from ``px`` (clamped to the image).

    ``du``, ``dv``: one step for every pixel, or a ``(P,)`` step per pixel.
    """
    H, W = sc.size
    uv = sc.uv[px]
    u = (uv[:, 0] + du).clamp(0, W - 1)
    v = (uv[:, 1] + dv).clamp(0, H - 1)
    return sc.pos[v * W + u]


def _propagation_sources(state: _State, px: slice, best: int) -> list[Tensor]:
    """The neighbours whose planes each pixel of ``px`` tries: ``best`` of ``_NEIGHBOURS``.

    With fewer than all, each pixel takes the neighbours whose own planes cost
    least where they are (ACMH's reasoning: a plane that matches well at its
    own pixel is the likelier one to spread), so fewer candidates are scored.
    Only the neighbours' costs ``(8, P)`` are held at once, not their positions.
    Returns one ``(P,)`` tensor of positions per candidate.
    """
    sc = state.sc
    if best >= len(_NEIGHBOURS):
        return [_neighbour(sc, px, du, dv) for du, dv in _NEIGHBOURS]
    costs = torch.stack([state.cost[_neighbour(sc, px, du, dv)] for du, dv in _NEIGHBOURS])
    pick = torch.topk(costs, best, dim=0, largest=False).indices  # (best, P)
    del costs
    steps = torch.tensor(_NEIGHBOURS, device=pick.device)  # (8, 2)
    return [_neighbour(sc, px, steps[k, 0], steps[k, 1]) for k in pick]


def _iterate(
    state: _State,
    iters: int,
    cfg: PatchMatchConfig,
    gen: torch.Generator,
    coarsest: bool,
    finest: bool,
    first: int = 0,
) -> None:
    """Red-black PatchMatch: propagation, then perturbations and random planes, per half.

    ``first``: how many of the level's iterations ran before (the radii go on
    halving from there).

    The random planes are drawn at the coarsest level only; the normals are
    perturbed at every level but the finest of several, there only with
    ``cfg.perturb_normal_finest``.
    """
    randoms = cfg.random_per_iter if coarsest else 0
    sc = state.sc
    N = len(sc.order)
    dev = sc.rays.device
    halves = [slice(0, sc.half), slice(sc.half, N)]
    for it in range(first, first + iters):
        radius_px = cfg.perturb_px * 0.5**it
        angle = cfg.perturb_normal * 0.5**it
        for px in halves:
            P = px.stop - px.start
            candidates = [(state.inv[px], state.normal[px])]
            if cfg.use_propagation:
                for j in _propagation_sources(state, px, cfg.propagate_best):
                    cand = plane_depth_at(state.inv[j], state.normal[j], sc.rays[j], sc.rays[px])
                    candidates.append((cand, state.normal[j]))
            state.select(px, candidates)
            if radius_px > 0:
                rate = _px_per_inverse_depth(sc, px, state.inv[px], sc.chunk)
                shift = (2 * _uniform(P, gen, dev) - 1) * radius_px / rate
                state.offer(px, state.inv[px] + shift, state.normal[px])
            if angle > 0 and (cfg.perturb_normal_finest or coarsest or not finest):
                state.offer(px, state.inv[px], _perturb_normals(state.normal[px], angle, gen))
            for _ in range(randoms):
                state.offer(px, *_random_planes(sc, gen, px))


def _subpixel(state: _State, cfg: PatchMatchConfig) -> None:
    """Sub-pixel step: a parabola through the costs at the plane and ``subpixel_px`` either side.

    The classic stereo refinement, along the epipolar line of the fastest
    source with each pixel's normal kept: the costs at inverse depths
    ``i - h, i, i + h`` (``h`` worth ``subpixel_px`` pixels) fit a parabola
    whose vertex, within ``h`` of ``i``, is offered as a candidate (kept
    where it costs less).
    """
    sc = state.sc
    px = slice(0, len(sc.order))  # every pixel at once: each step reads only its own plane
    inv, normal = state.inv[px], state.normal[px]
    h = cfg.subpixel_px / _px_per_inverse_depth(sc, px, inv, sc.chunk)
    sides = []
    for sign in (-1.0, 1.0):
        cand = inv + sign * h
        total = state.costs(px, cand, normal)[1]
        ok = _usable(sc, px, cand, normal)
        sides.append(torch.where(ok, total, torch.full_like(total, math.inf)))
    lo, hi, mid = sides[0], sides[1], state.cost[px]
    curvature = lo - 2 * mid + hi
    fit = torch.isfinite(curvature) & (curvature > 1e-9) & sc.textured[px]
    off = torch.where(fit, 0.5 * (lo - hi) / curvature.clamp_min(1e-9), torch.zeros_like(lo))
    state.offer(px, inv + off.clamp(-1, 1) * h, normal)


def patchmatch_refine(
    images: Tensor,
    K: Tensor,
    poses: Tensor,
    depth: Tensor,
    confidence: Tensor | None = None,
    config: PatchMatchConfig | None = None,
    source_depths: Tensor | None = None,
) -> PatchMatchResult:
    """Refine a reference depth map by multi-view PatchMatch, seeded by it.

    Args:
        images: ``(V, 3, H, W)`` float in [0, 1], view 0 the reference.
        K: ``(V, 3, 3)`` intrinsics in pixels.
        poses: ``(V, 4, 4)`` world-to-camera poses.
        depth: ``(H, W)`` the seed, positive z-depth (e.g. the network's).
        confidence: ``(H, W)`` in [0, 1], how much the seed is trusted (the
            prior's weight per pixel); default 1 everywhere.
        config: the settings; default :class:`PatchMatchConfig()`.
        source_depths: ``(V - 1, H, W)`` depth maps of the sources (a first
            pass's), ``<= 0`` or not finite where unknown: adds the
            geometric-consistency term (``config.geometric_weight``) at the
            input's resolution; :func:`geometric_consistency_pass` runs a
            scene's views this way.

    Returns:
        :class:`PatchMatchResult`.

    Raises:
        InputError: bad shapes or values, naming the argument.

    Example:
        >>> from gdmvs.data.synthetic import render_scene
        >>> s = render_scene(0, 48, 64, num_views=3)
        >>> res = patchmatch_refine(s.images, s.K, s.poses, s.depths[0] * 1.1,
        ...                         config=PatchMatchConfig(iters=(1, 1)))
        >>> tuple(res.depth.shape), tuple(res.normals.shape)
        ((48, 64), (48, 64, 3))
    """
    cfg = config or PatchMatchConfig()
    if not isinstance(cfg, PatchMatchConfig):
        raise InputError("config", "a PatchMatchConfig", type(cfg).__name__)
    images, K, poses, depth, confidence = _check(images, K, poses, depth, confidence)
    if source_depths is not None:
        source_depths = _check_source_depths(source_depths, images)
    P, scale, src_T_ref = _scene_frame(poses)
    gen = torch.Generator(device=images.device).manual_seed(cfg.seed)
    level_iters = _level_iters(cfg.iters, *images.shape[-2:])
    levels = _pyramid(images, K, depth / scale, confidence, len(level_iters))
    state: _State | None = None
    for (imgs, K_l, seed_l, conf_l), iters in zip(levels, level_iters, strict=True):
        finest = imgs.shape[-2:] == images.shape[-2:]
        geo = source_depths / scale if source_depths is not None and finest else None
        coarsest = state is None
        colour = cfg.colour or (cfg.colour_coarse and not finest)
        sc = _prepare(imgs, K_l, src_T_ref, seed_l, conf_l, cfg, geo, coarsest, colour)
        # The coarsest level starts from the network's planes, each finer one from
        # the level above; the prior is the network's depth, at a finer level the
        # coarser level's where that one matched (coarse_prior_cost).
        if state is not None:
            seeds = [_upsample_planes(state, sc)]
            if cfg.coarse_prior_cost > 0:
                sc = _coarse_prior(state, sc, seeds[0][0], cfg.coarse_prior_cost)
            state = None  # the coarse level's arrays go before the finer level's state is built
        elif cfg.use_network_seed:
            seeds = [(sc.prior_inv, G.depth_normals(seed_l, K_l[0]).reshape(-1, 3)[sc.order])]
        else:
            seeds = [_random_planes(sc, gen)]
        state = _State(sc, seeds, cfg)
        if finest and cfg.median_between:
            # The finest level's later iterations start from filtered planes, as each
            # finer level does from the coarser level's (median_levels).
            for it in range(iters):
                if it > 0:
                    state.rescore(_median_state(state, imgs[0], K_l[0], cfg))
                _iterate(state, 1, cfg, gen, coarsest, finest, first=it)
        else:
            _iterate(state, iters, cfg, gen, coarsest, finest)
        if not finest and cfg.median_levels:
            _median_state(state, imgs[0], K_l[0], cfg)
        if finest and cfg.subpixel_px > 0:
            _subpixel(state, cfg)
    assert state is not None
    cost = state.raster(state.photo)
    # A plane no source sees costs outside_cost, below _UNSEEN_COST unless set to 2:
    # such a pixel counts as matched here, and occluded_in_all hides it below.
    matched = state.raster(state.sc.textured) & (cost < _UNSEEN_COST)
    inv = state.raster(state.inv)
    normal = state.raster(state.normal)
    speckles = cfg.fill_occluded and cfg.speckle_size > 0
    if speckles:
        every = slice(0, len(state.inv))
        rate = state.raster(_px_per_inverse_depth(sc, every, state.inv, sc.chunk))
    # The per-position arrays (windows, weights, rays: most of the memory) go now,
    # before the visibility steps allocate their own.
    del state, sc, seeds, levels
    hidden = occluded_in_all(scale / inv, K, P.float(), cfg.occlusion_tol, occluders=matched)
    at_edge = speckle = torch.zeros_like(hidden)
    if speckles:
        H, W = inv.shape
        grid = G.pixel_grid(H, W, inv.dtype, inv.device)
        rays = G.unproject(grid, torch.ones(H * W, dtype=inv.dtype, device=inv.device), K[0])
        speckle = small_segments(
            inv, rate, ~hidden, cfg.speckle_px, cfg.speckle_size, normal, rays.reshape(H, W, 3)
        )
    if cfg.fill_occluded:
        inv, normal, at_edge = _fill_from_background(
            inv, normal, ~hidden & ~speckle, K, P.float(), scale, cfg.edge_fill
        )
    # Where the seed itself is hidden from every source, a weak match found
    # elsewhere is more likely a wrong surface than a better depth: keep the seed
    # (not at the edge of the sources' view, where the seed is as unchecked).
    keep_seed = (
        occluded_in_all(depth, K, P.float(), cfg.occlusion_tol)
        & (cost > cfg.weak_match_cost)
        & ~at_edge
    )
    if bool(keep_seed.any()):
        inv, normal = _seed_where(keep_seed, inv, normal, depth, K[0], scale)
        hidden = hidden | keep_seed
        speckle = speckle & ~keep_seed
    for _ in range(cfg.median_passes):
        # The search's planes are noisy where the cost is flat; a robust vote of the
        # neighbours' planes, edge-aware through the image, fixes most of it.
        inv, normal = _plane_median(inv, normal, K[0], images[0], cost, cfg)
    # A plane continued from a coarser level can end behind the camera (a steep
    # plane re-read along another ray) where no candidate could replace it: the
    # seed's depth is the answer there, never a negative or infinite one.
    behind = ~(inv > 0) | ~torch.isfinite(inv)
    if bool(behind.any()):
        inv, normal = _seed_where(behind, inv, normal, depth, K[0], scale)
        matched = matched & ~behind
    return PatchMatchResult(
        depth=scale / inv,
        normals=normal,
        cost=cost,
        matched=matched & ~hidden & ~speckle,
        hidden=hidden,
        speckle=speckle,
    )


def _scene_frame(poses: Tensor) -> tuple[Tensor, float, Tensor]:
    """The refinement's frame: the reference camera as the world, translations over the scale.

    ``(V, 4, 4)`` poses -> the poses in the reference's frame (float64), the
    scene scale, and ``(S, 4, 4)`` float32 source-from-reference poses with
    translations divided by the scale (the network's normalisation: what
    makes the search scale-free).
    """
    poses = poses.double()
    P = poses @ G.inverse_pose(poses[:1])  # reference camera as the world
    scale = float(G.scene_scale(P[None])[0])
    src_T_ref = P[1:].clone()
    src_T_ref[:, :3, 3] /= scale
    return P, scale, src_T_ref.float()


def plane_costs(
    images: Tensor,
    K: Tensor,
    poses: Tensor,
    depth: Tensor,
    normals: Tensor,
    config: PatchMatchConfig | None = None,
) -> Tensor:
    """Each source's photometric cost of given planes, as the refinement scores them.

    The per-source ``1 - NCC`` of :func:`patchmatch_refine`'s window at full
    resolution, without the prior or the view weights: to inspect how well
    the images support a depth map (the ground truth's planes against a
    result's, say: ``benchmarks/heldout_breakdown.py``).

    Args:
        images: ``(V, 3, H, W)`` in [0, 1], view 0 the reference.
        K: ``(V, 3, 3)`` intrinsics.
        poses: ``(V, 4, 4)`` world-to-camera poses.
        depth: ``(H, W)`` positive z-depth of the planes.
        normals: ``(H, W, 3)`` their unit normals, reference camera frame
            (:attr:`PatchMatchResult.normals`, or ``geometry.depth_normals``).
        config: the window, colour and ``outside_cost`` settings; default
            :class:`PatchMatchConfig()`.

    Returns:
        ``(V - 1, H, W)`` costs in [0, 2]: ``outside_cost`` where the source
        does not see the plane, 1 where the reference window has no texture.

    Raises:
        InputError: bad shapes or values, naming the argument.
    """
    from gdmvs.errors import check_shape

    cfg = config or PatchMatchConfig()
    if not isinstance(cfg, PatchMatchConfig):
        raise InputError("config", "a PatchMatchConfig", type(cfg).__name__)
    images, K, poses, depth, ones = _check(images, K, poses, depth, None)
    H, W = depth.shape
    check_shape(normals, "normals", (H, W, 3))
    _, scale, src_T_ref = _scene_frame(poses)
    sc = _prepare(images, K, src_T_ref, depth / scale, ones, cfg, segments=False, colour=cfg.colour)
    inv = (scale / depth).reshape(-1)[sc.order]
    n = normals.to(depth).reshape(-1, 3)[sc.order]
    out = torch.empty(len(src_T_ref), H * W, device=depth.device)
    for p, j in _chunks(slice(0, len(inv)), sc.chunk):
        out[:, j] = _source_costs(sc, p, inv[j], n[j])
    raster = torch.empty_like(out)
    raster[:, sc.order] = out
    return raster.reshape(-1, H, W)


def geometric_consistency_pass(
    images: Tensor,
    K: Tensor,
    poses: Tensor,
    depths: Tensor,
    sources: Sequence[Sequence[int]],
    confidences: Tensor | None = None,
    config: PatchMatchConfig | None = None,
    views: Sequence[int] | None = None,
) -> dict[int, PatchMatchResult]:
    """A scene's second pass: each view refined again against its sources' depth maps.

    COLMAP's ``--PatchMatchStereo.geom_consistency`` (Schönberger et al.,
    ECCV 2016) and ACMM's (Xu and Tao, CVPR 2019) second pass: a plane pays,
    per source, for the forward-backward reprojection error through that
    source's depth map (:class:`PatchMatchConfig` ``geometric_weight``,
    ``geometric_max_px``), so views that disagree are pulled to the surface
    that they agree on, and occlusions no single pair can see are told
    apart. Each view starts from its first-pass depth and runs
    ``config.geometric_iters`` (one level, full resolution). Every view reads
    the *first-pass* depths, so the result does not depend on the order of
    ``views``.

    Args:
        images: ``(N, 3, H, W)`` every view of the scene, in [0, 1].
        K: ``(N, 3, 3)`` intrinsics.
        poses: ``(N, 4, 4)`` world-to-camera poses.
        depths: ``(N, H, W)`` the first pass's depth of every view (e.g. the
            refined depth of each view as the reference), positive.
        sources: ``sources[v]``: the source views of view ``v`` (indices into
            the scene, without ``v``).
        confidences: ``(N, H, W)`` the prior's confidence per view; default 1.
        config: the settings; default :class:`PatchMatchConfig()`.
        views: the views to redo; default all.

    Returns:
        ``{view: PatchMatchResult}``, in the order of ``views``.

    Raises:
        InputError: bad shapes, or a source list that names the view itself
            or a view outside the scene.
    """
    cfg = config or PatchMatchConfig()
    from gdmvs.errors import check_shape

    n = check_shape(images, "images", ("N", 3, "H", "W"))["N"]
    check_shape(depths, "depths", (n, images.shape[-2], images.shape[-1]))
    if len(sources) != n:
        raise InputError("sources", f"one source list per view ({n})", f"{len(sources)} lists")
    out: dict[int, PatchMatchResult] = {}
    for v in range(n) if views is None else views:
        src = list(sources[v])
        if not src or v in src or not all(0 <= s < n for s in src):
            raise InputError(
                "sources", f"source views of view {v}: others of 0..{n - 1}", repr(src)
            )
        idx = [v, *src]
        out[v] = patchmatch_refine(
            images[idx],
            K[idx],
            poses[idx],
            depths[v],
            None if confidences is None else confidences[v],
            cfg.replace(iters=cfg.geometric_iters),
            source_depths=depths[src],
        )
    return out


def occluded_in_all(
    depth: Tensor, K: Tensor, poses: Tensor, tol: float = 0.02, occluders: Tensor | None = None
) -> Tensor:
    """Pixels whose point no source can see, by the reference depth itself (a z-buffer test).

    Each pixel's point is projected into every source; a source misses it when
    it lands outside the image or behind the camera, or when another reference
    pixel lands on the same source pixel more than ``tol`` (relative source
    depth) nearer: the uniqueness constraint of stereo, in any number of views.

    Args:
        depth: ``(H, W)`` reference depth.
        K: ``(V, 3, 3)`` intrinsics, reference first.
        poses: ``(V, 4, 4)`` world-to-camera poses.
        tol: relative depth margin of an occluder.
        occluders: ``(H, W)`` bool, the pixels trusted to occlude others
            (default all): a wrong depth that is too near must not punch
            holes in the surfaces behind it.

    Returns:
        ``(H, W)`` bool, True where every source misses the point.

    Example:
        >>> K = torch.tensor([[20.0, 0, 7.5], [0, 20, 7.5], [0, 0, 1]]).expand(2, 3, 3)
        >>> poses = torch.eye(4).repeat(2, 1, 1); poses[1, 0, 3] = -0.5
        >>> depth = torch.full((16, 16), 2.0); depth[:, 8:] = 1.0  # a step nearer on the right

        Columns 0-2 land left of the source image, 3-7 behind the step, and
        8-9 (the step's own left edge) left of the image too:

        >>> occluded_in_all(depth, K, poses)[8].int().tolist()
        [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0]
    """
    H, W = depth.shape
    rel = poses @ G.inverse_pose(poses[:1])
    pix = G.pixel_grid(H, W, depth.dtype, depth.device)
    X = G.unproject(pix, depth.reshape(-1), K[0])
    seen = torch.zeros(H * W, dtype=torch.bool, device=depth.device)
    for s in range(1, K.shape[0]):
        Xs = G.transform_points(rel[s], X)
        z = Xs[:, 2]
        inside, uv = _lands_inside(Xs, K[s], H, W)
        target = (uv[:, 1].clamp(0, H - 1) * W + uv[:, 0].clamp(0, W - 1)).long()
        nearest = torch.full((H * W,), math.inf, device=depth.device, dtype=depth.dtype)
        blocks = inside if occluders is None else inside & occluders.reshape(-1)
        nearest.scatter_reduce_(0, target[blocks], z[blocks], "amin")
        seen |= inside & (z <= nearest[target] * (1 + tol))
    return ~seen.reshape(H, W)


def small_segments(
    inv: Tensor,
    rate: Tensor,
    valid: Tensor,
    max_px: float,
    max_size: int,
    normals: Tensor | None = None,
    rays: Tensor | None = None,
) -> Tensor:
    """Pixels of the small segments of an inverse-depth map: a speckle filter for any views.

    Two 4-neighbours are in one segment when both are ``valid`` and their
    matches differ by at most ``max_px`` pixels, ``|i_a - i_b| max(r_a, r_b)
    <= max_px`` with ``r`` how many pixels the match moves per unit of inverse
    depth (in the source where it moves fastest); a segment of at most
    ``max_size`` pixels is a speckle. For a rectified pair (``i`` the
    disparity, ``r = 1``) this is OpenCV's ``filterSpeckles`` (tested
    against it). With ``normals``, a neighbour is compared with the pixel's
    plane continued to it instead (:func:`plane_depth_at`; the closer of the
    two neighbours' planes), so that a slanted surface, whose matches step
    by more than ``max_px`` from pixel to pixel, stays one segment.
    Scale-free: ``i r`` does not change when the scene is scaled.

    Args:
        inv: ``(H, W)`` inverse depth (any unit).
        rate: ``(H, W)`` pixels per unit of ``inv``.
        valid: ``(H, W)`` bool, the pixels that may be in a segment.
        max_px: the largest step within a segment, pixels.
        max_size: the largest speckle, pixels.
        normals: ``(H, W, 3)`` each pixel's plane normal (optional).
        rays: ``(H, W, 3)`` ``K^-1 [u, v, 1]`` of each pixel, with ``normals``.

    Returns:
        ``(H, W)`` bool, the valid pixels of segments of at most ``max_size``.

    Example:
        >>> inv = torch.zeros(4, 6); inv[1:3, 1:3] = 5.0  # a 2x2 island
        >>> small_segments(inv, torch.ones(4, 6), torch.ones(4, 6, dtype=torch.bool), 1.0, 4).int()
        tensor([[0, 0, 0, 0, 0, 0],
                [0, 1, 1, 0, 0, 0],
                [0, 1, 1, 0, 0, 0],
                [0, 0, 0, 0, 0, 0]], dtype=torch.int32)
    """
    H, W = inv.shape
    index = torch.arange(H * W, device=inv.device).reshape(H, W)
    edges = []
    all_, head, tail = slice(None), slice(None, -1), slice(1, None)
    for a, b in (((all_, head), (all_, tail)), ((head, all_), (tail, all_))):
        if normals is None or rays is None:
            diff = (inv[a] - inv[b]).abs()
        else:
            b_by_a = plane_depth_at(inv[a], normals[a], rays[a], rays[b])
            a_by_b = plane_depth_at(inv[b], normals[b], rays[b], rays[a])
            # Not finite where a plane misses the other ray: never joined (NaN <= x is False).
            diff = torch.minimum((inv[b] - b_by_a).abs(), (inv[a] - a_by_b).abs())
        step = diff * torch.maximum(rate[a], rate[b])
        joined = valid[a] & valid[b] & (step <= max_px)
        edges.append((index[a][joined], index[b][joined]))
    label = _components(torch.cat([e[0] for e in edges]), torch.cat([e[1] for e in edges]), H * W)
    size = torch.bincount(label, minlength=H * W)
    return valid & (size[label] <= max_size).reshape(H, W)


def _components(a: Tensor, b: Tensor, n: int) -> Tensor:
    """``(n,)`` each node's connected component, as its smallest node, of the edges ``a - b``.

    Vectorised union-find: every edge whose ends are in different trees hooks
    the larger root under the smaller, then every node jumps to its root;
    repeated until no edge joins two trees (a few dozen rounds on an image).
    """
    label = torch.arange(n, device=a.device)
    while True:
        la, lb = label[a], label[b]
        differ = la != lb
        if not bool(differ.any()):
            return label
        la, lb = la[differ], lb[differ]
        label.scatter_reduce_(0, torch.maximum(la, lb), torch.minimum(la, lb), "amin")
        while True:
            jumped = label[label]
            if torch.equal(jumped, label):
                break
            label = jumped


def _fill_from_background(
    inv: Tensor,
    normal: Tensor,
    keep: Tensor,
    K: Tensor,
    poses: Tensor,
    scale: float = 1.0,
    edges: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """Fill the pixels outside ``keep`` from their nearest kept neighbours on the epipolar line.

    The two neighbours are searched along the epipolar line through the pixel
    in the reference image (towards and away from the epipole of the source
    with the longest baseline: the rows, for a rectified pair), where an
    occluded region meets its occluder on one side and the surface it hides
    on the other; the farther one is the hidden surface. With ``edges``, a
    neighbour whose depth, continued to the pixel, lands outside every source
    image (or behind it) explains the pixel better: the pixel is at the edge
    of the sources' view (the left strip of a rectified left image), and its
    surface is the one that runs out of view there, whatever lies beyond it
    on the other side. Pixels with no kept pixel on the line within the image
    take the farther of their 3x3 neighbours, repeatedly (up to
    :data:`_FILL_DILATIONS` times; any still left take the farthest pixel
    of the smallest pyramid block that has one, :func:`_fill_by_blocks`, so
    the cost never grows with their distance to a kept pixel). The search along
    the line is :func:`_nearest_kept_on_line`. A filled pixel takes its
    neighbour's normal, turned where needed to face its own ray.

    Args:
        inv: ``(H, W)`` inverse depth, in the unit of ``scale`` (the depth is
            ``scale / inv``).
        normal: ``(H, W, 3)``.
        keep: ``(H, W)`` bool, the pixels to keep.
        K: ``(V, 3, 3)`` intrinsics, reference first.
        poses: ``(V, 4, 4)`` world-to-camera poses.
        scale: the unit of ``inv``.
        edges: the edge rule above.

    Returns:
        ``(inv, normal, at_edge)``: the filled maps, and ``(H, W)`` bool, the
        pixels the edge rule filled.
    """
    H, W = inv.shape
    at_edge = torch.zeros_like(keep)
    if bool(keep.all()) or not bool(keep.any()):
        return inv, normal, at_edge
    rel = poses @ G.inverse_pose(poses[:1])
    centres = G.camera_centers(rel[1:])  # (S, 3) in the reference frame
    longest = int(centres.norm(dim=-1).argmax())
    e = K[0] @ centres[longest]  # the epipole in the reference image, homogeneous
    todo = (~keep).reshape(-1).nonzero().squeeze(1)
    pix = G.pixel_grid(H, W, inv.dtype, inv.device)[todo]
    d = e[:2] - pix * e[2]
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    flat_keep = keep.reshape(-1)
    sides = []  # per direction: the nearest kept pixel's inverse depth (inf: none) and index
    for sign in (1.0, -1.0):
        src = _nearest_kept_on_line(pix, todo, sign * d, keep)
        found = src >= 0
        near = torch.where(found, inv.reshape(-1)[src.clamp_min(0)], math.inf)
        sides.append((near, src.clamp_min(0)))
    cand = torch.stack([near for near, _ in sides])  # (2, T)
    srcs = torch.stack([src for _, src in sides])
    # The farther neighbour; with the edge rule, the farther of those that run out of view.
    rank = cand
    if edges:
        out = torch.stack([_out_of_view(pix, scale / near, K, rel, H, W) for near, _ in sides])
        out &= torch.isfinite(cand)
        rank = torch.where(out.any(0, keepdim=True) & ~out, math.inf, rank)
        edge = out.any(0)
    side = rank.argmin(0)
    best = cand.gather(0, side[None])[0]
    src = srcs.gather(0, side[None])[0]
    inv_out, normal_out = inv.reshape(-1).clone(), normal.reshape(-1, 3).clone()
    found = torch.isfinite(best)
    inv_out[todo[found]] = best[found]
    normal_out[todo[found]] = normal_out[src[found]]
    if edges:
        at_edge.reshape(-1)[todo[edge]] = True
    done = flat_keep.clone()
    done[todo[found]] = True
    inv_out = inv_out.reshape(H, W)
    done = done.reshape(H, W)
    if not bool(done.all()):
        # Each pixel's normal comes from the pixel its depth came from: carry that
        # pixel's index through the dilation, gather the normals once at the end.
        origin = torch.arange(H * W, device=inv.device).reshape(H, W)
        # Within the box around the pixels left (and the ring of pixels beside
        # them, all that a 3x3 neighbourhood reads): the same result, less work.
        rows, cols = (~done).any(1).nonzero(), (~done).any(0).nonzero()
        box = (
            slice(max(int(rows.min()) - 1, 0), min(int(rows.max()) + 2, H)),
            slice(max(int(cols.min()) - 1, 0), min(int(cols.max()) + 2, W)),
        )
        inv_box, done_box, origin_box = inv_out[box], done[box], origin[box]
        for _ in range(_FILL_DILATIONS):
            if bool(done_box.all()):
                break
            far = torch.where(done_box, inv_box, math.inf)
            m, arg = F.max_pool2d(-far[None, None], 3, 1, 1, return_indices=True)
            m, arg = -m[0, 0], arg[0, 0]
            new = ~done_box & torch.isfinite(m)
            inv_box = torch.where(new, m, inv_box)
            origin_box = torch.where(new, origin_box.reshape(-1)[arg], origin_box)
            done_box = done_box | new
        if not bool(done_box.all()):
            inv_box, origin_box = _fill_by_blocks(inv_box, done_box, origin_box)
        inv_out[box], origin[box] = inv_box, origin_box
        normal_out = normal_out[origin.reshape(-1)]
    # A filled pixel carries its neighbour's normal, which may face away from its
    # own ray at a grazing angle: the same plane, turned to face the camera.
    normal_out = normal_out.reshape(-1, 3)
    rays = G.unproject(pix, torch.ones(len(todo), dtype=inv.dtype, device=inv.device), K[0])
    filled = normal_out[todo]
    away = (filled * rays).sum(-1, keepdim=True) > 0
    normal_out[todo] = torch.where(away, -filled, filled)
    return inv_out, normal_out.reshape(H, W, 3), at_edge


def _fill_by_blocks(inv: Tensor, done: Tensor, origin: Tensor) -> tuple[Tensor, Tensor]:
    """Fill every pixel not ``done`` from the farthest done pixel of the smallest block holding one.

    The blocks are those of a pyramid (2 x 2, 4 x 4, ... pixels, aligned
    to the top-left corner): each level keeps the farthest done pixel of
    each 2 x 2 block of the level below, and a pixel takes the value of the
    finest block above it that has one. So the work is a geometric series
    over the pixels, however far the pixels to fill are from a done one
    (a 3 x 3 dilation repeated takes one round per pixel of that distance).

    Args:
        inv: ``(H, W)`` inverse depth, read where ``done``.
        done: ``(H, W)`` bool, at least one True.
        origin: ``(H, W)`` int64, the flat index each done pixel's value came
            from (carried to the pixels filled from it).

    Returns:
        ``(inv, origin)``, every pixel filled.

    Example:
        >>> inv = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, 0.25]])
        >>> done = inv > 0
        >>> out, org = _fill_by_blocks(inv, done, torch.arange(6).reshape(2, 3))
        >>> out.tolist(), org.tolist()
        ([[0.5, 0.5, 0.25], [0.5, 0.5, 0.25]], [[0, 0, 5], [0, 0, 5]])
    """
    H, W = inv.shape
    if bool(done.all()) or H * W == 1:
        return inv, origin
    far = torch.where(done, inv, math.inf)
    # Odd sizes: an inf row or column (never the farthest of a block with a done pixel).
    pad = F.pad(-far[None, None], (0, W % 2, 0, H % 2), value=-math.inf)
    m, arg = F.max_pool2d(pad, 2, 2, return_indices=True)
    m, arg = -m[0, 0], arg[0, 0]
    Wp = W + W % 2
    flat = (arg // Wp) * W + arg % Wp  # index into the unpadded (H, W) map
    coarse_done = torch.isfinite(m)
    coarse_origin = origin.reshape(-1)[flat.clamp_max(H * W - 1)]
    coarse_inv, coarse_origin = _fill_by_blocks(
        torch.where(coarse_done, m, torch.zeros_like(m)), coarse_done, coarse_origin
    )
    up = coarse_inv.repeat_interleave(2, 0).repeat_interleave(2, 1)[:H, :W]
    up_origin = coarse_origin.repeat_interleave(2, 0).repeat_interleave(2, 1)[:H, :W]
    return torch.where(done, inv, up), torch.where(done, origin, up_origin)


def _nearest_kept_on_line(pix: Tensor, todo: Tensor, d: Tensor, keep: Tensor) -> Tensor:
    """``(T,)`` flat index of the first kept pixel along each ray ``pix + k d``, -1 if none.

    The first :data:`_FILL_STEPS` pixels of each ray are walked exactly
    (``round(pix + k d)``, ``k = 1, 2, ...``). A ray that finds none there
    continues from the pixel it reached, ``q = round(pix + _FILL_STEPS d)``,
    with ``q``'s own answer: ``q``'s ray along its own line (the same line
    to within half a pixel; exactly the same on the rows of a rectified
    pair), found by pointer jumping (each unresolved pixel defers to the
    pixel its own deferral points to), so the cost is ``_FILL_STEPS`` steps
    per pixel and a few rounds over the image, not the distance walked.

    Args:
        pix: ``(T, 2)`` the rays' start pixels ``(u, v)``, integers.
        todo: ``(T,)`` their flat indices ``v W + u``.
        d: ``(T, 2)`` unit directions.
        keep: ``(H, W)`` bool, the pixels to find.
    """
    H, W = keep.shape
    flat_keep = keep.reshape(-1)
    dev = pix.device
    steps = torch.arange(1, _FILL_STEPS + 1, device=dev, dtype=pix.dtype)
    first = torch.full((len(todo),), -1, dtype=torch.long, device=dev)
    # A ray with no kept pixel within _FILL_STEPS pixels (in x and in y) of its
    # start finds none on its walk: it goes on from its last step without the
    # walk (the same answer; the walk is most of the work when few are kept).
    walk = (_box_sums(keep, _FILL_STEPS) > 0).reshape(-1)[todo]
    # Every ray not found on its walk goes on from its last step, if that is in the image.
    ok, idx = _in_image((pix + steps[-1] * d).round(), H, W)
    onward = torch.where(ok, idx, -1)
    for part in torch.split(walk.nonzero().squeeze(1), _FILL_CHUNK):
        q = (pix[part, None] + steps[None, :, None] * d[part, None]).round()  # (P, L, 2)
        ok, idx = _in_image(q, H, W)
        hit = ok & flat_keep[idx]
        found = hit.any(1)
        at = hit.float().argmax(1)
        first[part] = torch.where(found, idx.gather(1, at[:, None])[:, 0], -1)
        onward[part] = torch.where(found, -1, onward[part])
    # Over every pixel: its answer (itself if kept) and, where unknown, whom it defers to.
    answer = torch.where(flat_keep, torch.arange(H * W, device=dev), -1)
    answer[todo] = first
    defer = torch.full((H * W,), -1, dtype=torch.long, device=dev)
    defer[todo] = onward
    # Pointer jumping; deferrals move along the line, but a ray that crosses the
    # epipole may turn back, so the rounds are bounded (what is left finds none).
    for _ in range(2 * max(H, W).bit_length() + 2):
        open_ = (answer < 0) & (defer >= 0)
        if not bool(open_.any()):
            break
        at = open_.nonzero().squeeze(1)
        to = defer[at]
        their_answer, their_defer = answer[to], defer[to]  # read before any write
        known = their_answer >= 0
        answer[at] = their_answer
        defer[at] = torch.where(known, -1, their_defer)
    return answer[todo]


def _in_image(q: Tensor, H: int, W: int) -> tuple[Tensor, Tensor]:
    """Rounded pixel positions ``(..., 2)`` ``(u, v)`` -> ``(inside (...), flat index (...))``.

    The flat index ``v W + u`` is of the position clamped into the image, so
    that it can always be read; ``inside`` says whether it needed no clamp.
    """
    u, v = q[..., 0], q[..., 1]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    return inside, (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)).long()


def _box_sums(mask: Tensor, r: int) -> Tensor:
    """``(H, W)`` int: how many pixels of ``mask`` lie within ``r`` pixels in x and in y.

    Two running sums (a summed-area table), so the cost does not grow with ``r``.

    Example:
        >>> m = torch.zeros(3, 5, dtype=torch.bool)
        >>> m[0, 0] = True
        >>> _box_sums(m, 1).tolist()
        [[1, 1, 0, 0, 0], [1, 1, 0, 0, 0], [0, 0, 0, 0, 0]]
    """
    x = mask.to(torch.int32)
    for dim in (0, 1):
        n = x.shape[dim]
        c = F.pad(x.cumsum(dim, dtype=torch.int32), (1, 0) if dim == 1 else (0, 0, 1, 0))
        hi = torch.arange(n, device=x.device).add(r + 1).clamp_max(n)
        lo = torch.arange(n, device=x.device).sub(r).clamp_min(0)
        x = c.index_select(dim, hi) - c.index_select(dim, lo)
    return x


def _out_of_view(pix: Tensor, depth: Tensor, K: Tensor, rel: Tensor, H: int, W: int) -> Tensor:
    """``(N,)`` bool: the points at ``depth`` on the rays of ``pix`` land in no source image.

    Args:
        pix: ``(N, 2)`` reference pixels.
        depth: ``(N,)`` z-depth (``inf`` or 0 where unknown: reported as False).
        K: ``(V, 3, 3)``, reference first.
        rel: ``(V, 4, 4)`` reference-to-view poses.
        H: the images' height.
        W: their width.
    """
    ok = torch.isfinite(depth) & (depth > 0)
    X = G.unproject(pix, torch.where(ok, depth, torch.ones_like(depth)), K[0])
    out = ok.clone()
    for s in range(1, K.shape[0]):
        inside, _ = _lands_inside(G.transform_points(rel[s], X), K[s], H, W)
        out &= ~inside
    return out


def _lands_inside(Xs: Tensor, K: Tensor, H: int, W: int) -> tuple[Tensor, Tensor]:
    """Where camera-frame points ``(N, 3)`` land: in front and on a pixel of the image.

    Returns:
        ``(inside (N,) bool, uv (N, 2))``, ``uv`` the nearest pixel (not
        clamped: read it only where ``inside``).
    """
    uv = G.project(Xs, K).round()
    x, y = uv.unbind(-1)
    return (Xs[:, 2] > 0) & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1), uv


def _level_iters(iters: tuple[int, ...], H: int, W: int) -> tuple[int, ...]:
    """The pyramid's iterations per level for an ``H x W`` image, coarsest first.

    A level is only made from one whose sides are at least
    ``2 * _MIN_LEVEL_SIZE``; the iterations of levels an image is too small
    for run at the coarsest level it has.

    Example:
        >>> _level_iters((2, 2, 1), 480, 640), _level_iters((2, 2, 1), 40, 300)
        ((2, 2, 1), (4, 1))
    """
    fit, side = 1, min(H, W)
    while fit < len(iters) and side >= 2 * _MIN_LEVEL_SIZE:
        fit, side = fit + 1, side // 2
    drop = len(iters) - fit
    return (sum(iters[: drop + 1]), *iters[drop + 1 :])


def _pyramid(
    images: Tensor, K: Tensor, depth: Tensor, confidence: Tensor, levels: int
) -> list[tuple[Tensor, Tensor, Tensor, Tensor]]:
    """Images, intrinsics, seed depth and confidence from the coarsest level to the input's.

    Each level halves the one above by 2x2 box averaging (inverse depth for
    the seed), with intrinsics rescaled by the area convention
    (``geometry.scale_intrinsics``); an odd last row or column is dropped.
    ``levels`` is one that fits the image (:func:`_level_iters`).
    """
    out = [(images, K, depth, confidence)]
    for _ in range(levels - 1):
        imgs, Kl, d, c = out[-1]
        inv = F.avg_pool2d((1.0 / d)[None, None], 2)[0, 0]
        out.append(
            (
                F.avg_pool2d(imgs, 2),
                G.scale_intrinsics(Kl, 0.5),
                1.0 / inv,
                F.avg_pool2d(c[None, None], 2)[0, 0],
            )
        )
    return out[::-1]


def _coarse_parent(state: _State, fine: _Scene) -> Tensor:
    """``(N_fine,)`` the coarse level's position of each fine position's coarse pixel.

    Fine pixel ``u`` lies in coarse pixel ``floor(u / 2)`` (the area
    convention); an odd last row or column of the fine level maps to the
    coarse level's last.
    """
    h, w = state.sc.size
    u = fine.uv[:, 0].div(2, rounding_mode="floor").clamp(max=w - 1)
    v = fine.uv[:, 1].div(2, rounding_mode="floor").clamp(max=h - 1)
    return state.sc.pos[v * w + u]


def _coarse_prior(state: _State, fine: _Scene, coarse_inv: Tensor, max_cost: float) -> _Scene:
    """``fine`` with its prior taken from the coarse level where that level matched.

    Where the coarse pixel's window had texture and its plane's photometric
    cost is below ``max_cost``, the prior's inverse depth becomes that plane's
    (``coarse_inv``, the upsampled planes read along the fine rays); elsewhere
    it stays the network's. The confidence stays the network's. A coarser
    level's window covers twice the scene per level and averages the image
    noise, so where it found a match its answer is better evidence than the
    network's; where the finer level's window has no texture (grey levels
    that differ only in colour, or a spread below ``min_texture``) the prior
    alone decides, and it now keeps the coarse match (docs/design.md).
    """
    j = _coarse_parent(state, fine)
    use = state.sc.textured[j] & (state.photo[j] < max_cost)
    return fine._replace(prior_inv=torch.where(use, coarse_inv, fine.prior_inv))


def _upsample_planes(state: _State, fine: _Scene) -> tuple[Tensor, Tensor]:
    """The coarse level's planes at the next level's positions (nearest coarse pixel, exact plane).

    Fine pixel ``u`` lies in coarse pixel ``floor(u / 2)`` (the area convention);
    the plane is the same in both (same camera), so its inverse depth is
    re-read along the fine pixel's ray.
    """
    j = _coarse_parent(state, fine)
    inv = plane_depth_at(state.inv[j], state.normal[j], state.sc.rays[j], fine.rays)
    return inv, state.normal[j]


def _seed_where(
    mask: Tensor, inv: Tensor, normal: Tensor, depth: Tensor, K: Tensor, scale: float
) -> tuple[Tensor, Tensor]:
    """``(inv, normal)`` with the seed's plane where ``mask``: ``scale / depth`` and its normals.

    ``mask``, ``inv`` and ``depth`` are ``(H, W)``, ``normal`` ``(H, W, 3)``,
    ``K`` the reference's ``(3, 3)``; ``inv`` is in the unit of ``scale``.
    """
    inv = torch.where(mask, scale / depth, inv)
    return inv, torch.where(mask[..., None], G.depth_normals(depth, K), normal)


def _plane_median(
    inv: Tensor, normal: Tensor, K: Tensor, image: Tensor, cost: Tensor, cfg: PatchMatchConfig
) -> tuple[Tensor, Tensor]:
    """:func:`plane_median` of ``(H, W)`` planes with the config's window and colour scale."""
    votes = None
    if cfg.median_cost_scale > 0:
        # A cost that is not finite (a degenerate rig's plane) votes as the worst match.
        worst = cost.nan_to_num(2.0, 2.0, 2.0).clamp(0, 2)
        votes = torch.exp(worst * (-1 / cfg.median_cost_scale))
    return plane_median(
        inv,
        normal,
        K,
        image,
        cfg.median_radius,
        cfg.median_step,
        cfg.median_sigma,
        vote_weight=votes,
    )


def _median_state(state: _State, image: Tensor, K: Tensor, cfg: PatchMatchConfig) -> Tensor:
    """:func:`plane_median` over a level's planes, in place (its costs stay the search's).

    Returns ``(N,)`` where a plane changed, for :meth:`_State.rescore` when
    the level's search goes on from these planes.
    """
    inv, normal = _plane_median(
        state.raster(state.inv),
        state.raster(state.normal),
        K,
        image,
        state.raster(state.photo),
        cfg,
    )
    inv, normal = inv.reshape(-1)[state.sc.order], normal.reshape(-1, 3)[state.sc.order]
    changed = (inv != state.inv) | (normal != state.normal).any(-1)
    state.inv, state.normal = inv, normal
    return changed


def _check_source_depths(source_depths: Tensor, images: Tensor) -> Tensor:
    from gdmvs.errors import InputTypeError, check_shape

    if not isinstance(source_depths, Tensor):
        raise InputTypeError("source_depths", "a torch.Tensor", source_depths)
    V, _, H, W = images.shape
    check_shape(source_depths, "source_depths", (V - 1, H, W))
    d = source_depths.to(images.device, torch.float32)
    return torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))


def _check(
    images: Tensor, K: Tensor, poses: Tensor, depth: Tensor, confidence: Tensor | None
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    from gdmvs.errors import check_finite, check_shape

    for name, x in (("images", images), ("K", K), ("poses", poses), ("depth", depth)):
        if not isinstance(x, Tensor):
            from gdmvs.errors import InputTypeError

            raise InputTypeError(name, "a torch.Tensor", x)
    dims = check_shape(images, "images", ("V", 3, "H", "W"))
    V, H, W = dims["V"], dims["H"], dims["W"]
    if V < 2:
        raise InputError("images", "a reference and at least one source (V >= 2)", f"V = {V}")
    check_shape(K, "K", (V, 3, 3))
    check_shape(poses, "poses", (V, 4, 4))
    check_shape(depth, "depth", (H, W))
    dev = images.device
    depth = depth.to(dev, torch.float32)
    check_finite(depth, "depth")
    if bool((depth <= 0).any()):
        raise InputError("depth", "positive depth everywhere", f"min {float(depth.min()):.3g}")
    if confidence is None:
        confidence = torch.ones_like(depth)
    else:
        if not isinstance(confidence, Tensor):
            from gdmvs.errors import InputTypeError

            raise InputTypeError("confidence", "a torch.Tensor", confidence)
        check_shape(confidence, "confidence", (H, W))
        confidence = confidence.to(dev, torch.float32)
        check_finite(confidence, "confidence")
    return images.float(), K.to(dev, torch.float32), poses.to(dev), depth, confidence
