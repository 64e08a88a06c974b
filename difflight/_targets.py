"""Targets for fitting: read and check the images, pair them with scenes, build the masks.

``mask="auto"`` keeps the pixels the geometry covers, drops pixels clipped at white (no
information) and marks channels at code 0 as *censored* ("at most the black level"), which the
fitter treats with a censored-Gaussian residual instead of as zeros. A float image's exact
zeros are censored ("at most 0") where they are noise clipped at 0 (:func:`clipped_noise`).
"""

from __future__ import annotations

import collections
import dataclasses
import os
import weakref

import jax
import numpy as np

from ._io import read_image_with_info
from ._renderer import rasterize_scene
from ._scene import Scene
from ._sensor import resolve

__all__ = ["Target", "prepare_targets"]


@dataclasses.dataclass(frozen=True)
class Target:
    """One target image prepared for fitting: linear (H, W, 3), a (H, W) mask of fitted
    pixels, and where it came from."""

    image: np.ndarray
    mask: np.ndarray
    scene: Scene
    source: str
    clipped: int
    censored: np.ndarray  # (H, W, 3) channels at the black level (code 0) on covered pixels
    black: float  # linear value of half a code step: below it a channel reads as 0
    fragments: object = dataclasses.field(repr=False, default=None)  # the scene's Fragments
    info: object = dataclasses.field(repr=False, default=None)  # the file's ImageInfo

    def peak(self) -> float:
        """The target's peak brightness: the 99.5th percentile over the fitted pixels of
        their brightest channel (0 where none is fitted). The scale of the model-error
        floor (``FitOptions.model_error``)."""
        values = np.asarray(self.image)[np.asarray(self.mask, bool)]
        return float(np.percentile(values.max(-1), 99.5)) if values.size else 0.0


def _clip_level(info) -> float | None:
    return getattr(info, "clip_level", None)


# Fragments of recently fitted scenes, by identity: a Scene is immutable, so the same object
# has the same geometry, camera and raster settings (model selection, multistart and repeated
# fits of one scene rasterize it once). (weak reference to the scene, fragments, extras)
_FRAGMENTS: collections.OrderedDict = collections.OrderedDict()
_FRAGMENTS_MAX = 4


def _cached(scene: Scene):
    entry = _FRAGMENTS.get(id(scene))
    if entry is not None and entry[0]() is scene:
        _FRAGMENTS.move_to_end(id(scene))
        return entry
    return None


def scene_fragments(scene: Scene):
    """``rasterize_scene(scene)``, computed once per scene object (the last few are kept)."""
    entry = _cached(scene)
    if entry is None:
        entry = (weakref.ref(scene), rasterize_scene(scene), {})
        _FRAGMENTS[id(scene)] = entry
        while len(_FRAGMENTS) > _FRAGMENTS_MAX:
            _FRAGMENTS.popitem(last=False)
    return entry[1]


def scene_extra(scene: Scene, key: str, make):
    """A value derived from the scene's fragments (its VertexMap, say), kept with them."""
    entry = _cached(scene)
    if entry is None:
        return make()
    if key not in entry[2]:
        entry[2][key] = make()
    return entry[2][key]


def _check_front_facing(scene: Scene, frags, covered: np.ndarray, source: str) -> None:
    """A camera inside or behind the geometry sees the back of its faces: say so."""
    if not covered.any():
        return
    face = np.asarray(frags.pix_to_face)[..., 0][covered]
    face = face[face >= 0]
    mesh = scene.mesh
    tri = np.asarray(mesh.faces)  # facing per face once, then per covered pixel
    centre = np.asarray(mesh.vertices)[tri].mean(1)
    normal = np.asarray(mesh.normals)[tri].mean(1)
    facing = np.sum(normal * (np.asarray(scene.camera.eye) - centre), -1)[face]
    if face.size and np.mean(facing < 0) > 0.5:
        raise ValueError(f"{source}: the camera sees the back of the geometry on "
                         f"{100 * np.mean(facing < 0):.0f}% of the covered pixels: is it "
                         "inside or behind the wall? (lights act on the side the normals "
                         "face)")


def prepare_targets(targets, scenes, mask="auto", levels=None, colourspace=None
                    ) -> list[Target]:
    """Read (if paths) and check targets, pair them with scenes and build the masks.

    ``mask="auto"`` keeps pixels the geometry covers and drops clipped pixels (any channel at
    the file's clip level: 8/16-bit images); channels at code 0 are marked *censored* (the
    fit treats them as "at most the black level", not as 0), and so are the exact zeros of
    a float image (EXR, or an array without ``levels``) where they are noise clipped at 0
    (:func:`clipped_noise`). ``"none"`` keeps every pixel; a
    path or an (H, W) array is a user mask (non-zero = fit) combined with the geometry
    coverage. ``levels=(black, white)`` gives the censoring levels of array targets (linear;
    files know their own). ``colourspace`` overrides what image files say their colour space
    is (see `difflight.read_image`); clipping is judged in the file's own RGB.
    """
    if isinstance(targets, (str, os.PathLike, np.ndarray, jax.Array)):
        targets = [targets]
    targets = list(targets)
    if isinstance(scenes, Scene):
        scenes = [scenes] * len(targets)
    scenes = list(scenes)
    if len(scenes) != len(targets):
        raise ValueError(f"got {len(targets)} targets but {len(scenes)} scenes")
    out = []
    rasterized: dict = {}  # id(scene) -> (fragments, covered): targets of one scene share them
    for t, scene in zip(targets, scenes):
        black = info = None
        if isinstance(t, (str, os.PathLike)):
            image, info = read_image_with_info(t, colourspace=colourspace)
            if info.bit_depth < 8:  # fine for a mask, not for a photo of a light
                raise ValueError(f"{os.fspath(t)}: {info.bit_depth}-bit image; expected 8 or "
                                 "16 bits per channel")
            clip = _clip_level(info)
            if clip is not None:  # half a code step above 0, decoded from sRGB
                black = float(info.to_linear(np.asarray(0.5 / (2**info.bit_depth - 1))))
            source = os.fspath(t)
        else:
            image, clip, source = np.asarray(t, np.float32), None, "<array>"
            if levels is not None:
                black, clip = float(levels[0]), float(levels[1])
            if image.ndim != 3 or image.shape[-1] != 3:
                raise ValueError(f"target array must be (H, W, 3), got {image.shape}")
            if not np.all(np.isfinite(image)):
                raise ValueError("target array has NaN or infinite pixels")
        h, w = scene.camera.height, scene.camera.width
        if image.shape[:2] != (h, w):
            turned = _turned(info, image.shape)
            raise ValueError(f"{source}: image is {image.shape[1]}x{image.shape[0]}{turned} but "
                             f"the scene's camera is {w}x{h}")
        if id(scene) not in rasterized:
            frags = scene_fragments(scene)
            _check_front_facing(scene, frags, np.asarray(frags.background) < 0.5, source)
            covered = np.asarray(resolve(frags.background, scene.raster.samples)) < 0.5
            rasterized[id(scene)] = frags, covered
        frags, covered = rasterized[id(scene)]
        clipped = np.zeros((h, w), bool)
        dark = np.zeros((h, w, 3), bool)
        if clip is not None:  # white: no information; judged on the file's own RGB
            clipped = np.any(_file_rgb(image, info) >= clip - 1e-6, axis=-1)
        if black is not None:
            dark = image <= black  # channels at code 0: censored, "at most black"
        elif clip is None and clipped_noise(image):
            black, dark = 0.0, image <= 0.0  # a noisy float image clipped at 0
        if isinstance(mask, str) and mask == "auto":
            m = covered & ~clipped
        elif isinstance(mask, str) and mask == "none":
            m = np.ones((h, w), bool)
        else:
            if isinstance(mask, (str, os.PathLike)):
                # only non-zero counts: colour tags are not read (nor refused)
                user = read_image_with_info(mask, colourspace="linear-srgb")[0].max(-1) > 0
                mname = os.fspath(mask)
            else:
                user = np.asarray(mask) > 0
                mname = "mask"
            if user.shape != (h, w):
                raise ValueError(f"{mname}: mask is {user.shape[1]}x{user.shape[0]} but the "
                                 f"camera is {w}x{h}")
            m = user & covered
        if not m.any():
            why = "every covered pixel is clipped" if clipped.any() else \
                "no pixel of the image is covered by the scene's geometry"
            raise ValueError(f"{source}: nothing to fit: {why}")
        if float(image[m].max()) <= 1e-6:
            raise ValueError(f"{source}: the image is black where the scene has geometry; "
                             "there is no light to fit")
        if float(np.ptp(image[m])) <= 1e-6:
            raise ValueError(f"{source}: the image is constant over the fitted pixels; it "
                             "holds no information about the light's shape")
        censored = dark & m[..., None] if not (isinstance(mask, str) and mask == "none") \
            else np.zeros_like(dark)
        out.append(Target(image=image.astype(np.float32), mask=m, scene=scene, source=source,
                          clipped=int((clipped & covered).sum()), censored=censored,
                          black=0.0 if black is None else black, fragments=frags,
                          info=info))
    return out


# Share of a float image's exact zeros with a positive 4-neighbour in the same channel above
# which they are noise clipped at 0 (censored, "at most 0"), not dark regions. Measured: 1%
# noise clipped at 0 on issue 11's numpy wall 0.93-0.94 (at 0.01% noise too); the noise-free
# numpy wall 0.006 and difflight's demo render 0.009; the Mitsuba and Cycles EXRs 0.007-0.030,
# but 0.82 and 0.997 on the two with a floor (Monte Carlo zeros among lit pixels).
_INTERLEAVED = 0.5


def clipped_noise(image: np.ndarray) -> bool:
    """Whether the exact zeros of float ``image`` (H, W, 3) are noise clipped at 0: nothing
    below 0 (an image with negative values kept its noise, and its zeros are measurements),
    and most zeros (:data:`_INTERLEAVED`) next to a positive value of their channel.
    Uncensored, such zeros read as measured zeros and lift the fit outside a spot's cone
    (phi 0.05-0.12 degrees wide at 1% noise on issue 11's wall, 2-3 sd)."""
    if np.any(image < 0.0):
        return False
    zero = image == 0.0
    n = int(zero.sum())
    if n == 0:
        return False
    pos = image > 0.0
    near = np.zeros_like(zero)
    near[1:] |= pos[:-1]
    near[:-1] |= pos[1:]
    near[:, 1:] |= pos[:, :-1]
    near[:, :-1] |= pos[:, 1:]
    return int((zero & near).sum()) > _INTERLEAVED * n


def _turned(info, shape) -> str:
    """Why an image's size is not the stored one: its EXIF orientation (or nothing)."""
    k = getattr(info, "orientation", 1)
    if k == 1:
        return ""
    h, w = (shape[1], shape[0]) if k >= 5 else shape[:2]
    return (f" (turned upright as its EXIF orientation tag {k} says; its pixels are stored "
            f"{w}x{h})")


def _file_rgb(image: np.ndarray, info) -> np.ndarray:
    """A target back in its file's linear RGB (before the matrix to the working space)."""
    matrix = getattr(info, "matrix", None)
    if matrix is None:
        return image
    return image @ np.linalg.inv(np.asarray(matrix, np.float64)).T.astype(np.float32)


# ------------------------------------------------------------------------------------------
# The problem and the jitted solve
# ------------------------------------------------------------------------------------------
