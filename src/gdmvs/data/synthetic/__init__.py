"""Procedural multi-view scenes with exact depth, rendered by analytic ray casting.

Every scene is a pure function of an integer seed: a handful of textured objects
(spheres, rotated boxes, thin slabs, discs, thick cylinders and thin poles) on a
ground plane, all inside a large background sphere seen from inside, so every
pixel has a finite positive depth. Textures are defined on the 3D surface point
in each object's own frame (value noise at several octaves, stripes, checkers, or
flat colour), so they are consistent across views; shading is Lambertian under
one directional light, and each view gets a small exposure change and optional
faint noise. Cameras follow one of two rigs: ``"ring"`` (object-centric, DTU-like
arc looking at the scene centre) or ``"forward"`` (cameras near a plane, all
looking forward, LLFF-like).

World frame (unit scale): z is up, the ground is the plane z = 0, the cameras
look at a point just above the world origin from 2 to 5 units away, and the
objects stand in a cluster around the origin or elsewhere in the reference view,
never near a camera. A global scale factor, drawn log-uniformly in [1e-2, 1e2],
then multiplies all geometry: camera translations and depths scale with it,
images do not change.

Rendering is vectorised over all pixels of all views; each object is tested only
on the pixels inside its projected bounding sphere. Textures fade out as they
approach the pixel Nyquist limit, so point sampling does not alias.

Conventions are the package's (docs/conventions.md): images (V, 3, H, W) in
[0, 1]; K in pixels with integer coordinates at pixel centres; poses
world-to-camera ``[R|t; 0 0 0 1]`` with OpenCV axes; depth is z in each view's
camera; view 0 is the reference.

Randomness comes only from local :class:`torch.Generator` objects seeded from
the scene seed, never from the global RNG. Training seeds are below
:data:`HELDOUT_FIRST_SEED`; :func:`heldout_scenes` uses seeds from there on.

The package's modules follow the renderer's steps: ``cameras`` (the rigs),
``scene`` (primitives, materials and layout), ``raycast`` (hits and normals),
``render`` (textures, shading and the public renderers), ``textures`` (the
photographic textures), ``augment`` (kornia's photometric augmentation) and
``dataset``; every public name is importable from here.
"""

from gdmvs.data.synthetic._common import HELDOUT_FIRST_SEED, RIGS, SCALE_RANGE, Rig
from gdmvs.data.synthetic.augment import photometric_augment
from gdmvs.data.synthetic.dataset import SyntheticDataset
from gdmvs.data.synthetic.render import (
    SyntheticScene,
    heldout_scenes,
    render_batch,
    render_scene,
)

__all__ = [
    "HELDOUT_FIRST_SEED",
    "RIGS",
    "SCALE_RANGE",
    "Rig",
    "SyntheticDataset",
    "SyntheticScene",
    "heldout_scenes",
    "photometric_augment",
    "render_batch",
    "render_scene",
]
