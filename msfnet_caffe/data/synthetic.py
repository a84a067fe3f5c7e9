"""Synthetic stereo pairs with exact sub-pixel ground truth and correct occlusions, written in the Scene Flow
FlyingThings3D layout so that the same loader reads them (:class:`~msfnet_caffe.data.datasets.SyntheticStereo`).

Scene model (all in left-view pixel coordinates, pixel centres at integers): a list of surfaces, the first the
background (everywhere), then 3 to 8 foreground objects (ellipses, rectangles, regular polygons, stars, rings).
Surface s has an affine disparity ``d_s(x, y) = a·x + b·y + c`` (slanted, ``a < 1``), a mask ``M_s`` and a
band-limited procedural texture ``T_s(x, y)`` (random Fourier components, varied spectra, orientations,
colours and contrast, plus a linear shading ramp), evaluated at continuous left-view coordinates, so both views
sample the same texture.

Rendering (point sampling at pixel centres, no anti-aliasing):

- left pixel (x, y) sees, among the surfaces with ``M_s(x, y)``, the one with the largest ``d_s(x, y)``; its
  colour is ``T_s(x, y)`` and the ground truth is ``d_s(x, y)`` exactly (stored as float32);
- right pixel (x_r, y) sees, for surface s, the point ``x_l = (x_r + b·y + c) / (1 - a)`` (the solution of
  ``x_l - d_s(x_l, y) = x_r``) if ``M_s(x_l, y)``; among those, the one with the largest disparity ``x_l - x_r``;
  its colour is ``T_s(x_l, y)``;
- a left pixel is occluded when its point is not what the right view sees at ``x_r = x - d``: another surface
  is visible there, or ``x_r`` lies outside [0, W - 1].

So the right image warped by the ground truth (``disparity_warp``) reproduces the left image at every
non-occluded pixel up to linear interpolation of the band-limited texture (≤ 0.12 cycles/px) and 8-bit
rounding. Disparities scale with the width: background 1 %-6 % of W, objects up to 28 % of W (31 % with their
slant). ``max_disparity`` scales a scene's disparities (every surface's a, b and c, by one factor) so that none
in the frame exceeds it: the same shapes, textures and depth order with a smaller baseline.

Files (``ID = TRAIN/A/<NNNN>/<FFFF>``, sample i in sequence i // 10, frame i % 10): ``frames_cleanpass/<split>/
A/NNNN/{left,right}/FFFF.png``, ``disparity/<split>/A/NNNN/left/FFFF.pfm``, ``occlusion/.../left/FFFF.png``
(uint8, 255 occluded), ``object_map/.../left/FFFF.png`` (uint8, 0 background, k the k-th object), and
``synthetic.json`` (the generator's arguments), written last. Sample i of a split depends only on (seed, split,
max_disparity, i), not on how many samples are generated.

``msfnet-caffe synthetic --out DIR [--train 200] [--test 40] [--height 256] [--width 512] [--seed 0]
[--max-disparity D] [--workers N]``.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..files.atomic import write_atomically
from ..errors import UsageError
from ..runtime.workers import parallel_map
from .formats import write_image, write_label_png, write_pfm

__all__ = ["DEFAULTS", "RenderedPair", "Surface", "Texture", "generate", "random_scene", "render",
           "render_sample", "sample_id"]

DEFAULTS = {"train": 200, "test": 40, "height": 256, "width": 512, "seed": 0, "max_disparity": None}
MANIFEST = "synthetic.json"
FORMAT = 1
_SUBFOLDERS = ("frames_cleanpass", "disparity", "occlusion", "object_map")
_TAG = 0x53594E54  # "SYNT"
_SPLIT_CODES = {"TRAIN": 0, "TEST": 1}
MAX_FREQUENCY = 0.12  # cycles per pixel: keeps linear interpolation of the texture accurate


# --- shapes (masks in left-view coordinates) -------------------------------------------------------------------

@dataclass(frozen=True)
class Shape:
    """A mask: centre (cx, cy), rotation ``angle`` (radians) and the radius of a circle that contains it."""

    cx: float
    cy: float
    angle: float
    radius: float

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        cos, sin = math.cos(self.angle), math.sin(self.angle)
        dx, dy = x - self.cx, y - self.cy
        return self.inside(cos * dx + sin * dy, cos * dy - sin * dx)

    def inside(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The mask in the shape's own frame (u along its rotated x axis)."""
        raise NotImplementedError


@dataclass(frozen=True)
class Ellipse(Shape):
    rx: float = 1.0
    ry: float = 1.0

    def inside(self, u, v):
        return (u / self.rx) ** 2 + (v / self.ry) ** 2 <= 1


@dataclass(frozen=True)
class Rectangle(Shape):
    hx: float = 1.0
    hy: float = 1.0

    def inside(self, u, v):
        return (np.abs(u) <= self.hx) & (np.abs(v) <= self.hy)


@dataclass(frozen=True)
class RegularPolygon(Shape):
    sides: int = 3
    apothem: float = 1.0

    def inside(self, u, v):
        normals = 2 * np.pi * np.arange(self.sides) / self.sides
        projections = u[..., None] * np.cos(normals) + v[..., None] * np.sin(normals)
        return projections.max(axis=-1) <= self.apothem


@dataclass(frozen=True)
class Star(Shape):
    """r <= r0 · (1 + depth · cos(points · φ))."""

    points: int = 5
    r0: float = 1.0
    depth: float = 0.3

    def inside(self, u, v):
        return np.hypot(u, v) <= self.r0 * (1 + self.depth * np.cos(self.points * np.arctan2(v, u)))


@dataclass(frozen=True)
class Ring(Shape):
    """An elliptic annulus: inner / outer <= ρ <= 1 with ρ² = (u / rx)² + (v / ry)². Its hole shows what is
    behind."""

    rx: float = 1.0
    ry: float = 1.0
    inner: float = 0.5

    def inside(self, u, v):
        rho2 = (u / self.rx) ** 2 + (v / self.ry) ** 2
        return (rho2 <= 1) & (rho2 >= self.inner ** 2)


def _polygon(rng: np.random.Generator, cx: float, cy: float, angle: float, size: float) -> RegularPolygon:
    sides = int(rng.integers(3, 7))
    return RegularPolygon(cx, cy, angle, size, sides=sides, apothem=size * math.cos(math.pi / sides))


def _random_shape(rng: np.random.Generator, cx: float, cy: float, size: float) -> Shape:
    angle = float(rng.uniform(0, np.pi))
    aspect = float(rng.uniform(0.45, 1.0))
    makers: Sequence[Callable[[], Shape]] = (
        lambda: Ellipse(cx, cy, angle, size, rx=size, ry=size * aspect),
        lambda: Rectangle(cx, cy, angle, size, hx=size / math.sqrt(1 + aspect ** 2),
                          hy=size * aspect / math.sqrt(1 + aspect ** 2)),
        lambda: _polygon(rng, cx, cy, angle, size),
        lambda: Star(cx, cy, angle, size, points=int(rng.integers(3, 8)), r0=size / 1.45,
                     depth=float(rng.uniform(0.2, 0.45))),
        lambda: Ring(cx, cy, angle, size, rx=size, ry=size * aspect, inner=float(rng.uniform(0.35, 0.7))),
    )
    return makers[int(rng.integers(len(makers)))]()


# --- textures ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Texture:
    """BGR colour at continuous (x, y): ``base + x·ramp[0] + y·ramp[1] + Σ_k colours[k] · sin(2π (f_k · (x, y))
    + phase_k)``; ``frequencies`` (M, 2) in cycles per pixel, ``colours`` (M, 3) in grey levels."""

    base: np.ndarray
    ramp: np.ndarray
    frequencies: np.ndarray
    phases: np.ndarray
    colours: np.ndarray

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(3, N) colours (channel-major) at the points (x, y) (1-D arrays of N)."""
        x = np.asarray(x, dtype=np.float32)
        y = np.asarray(y, dtype=np.float32)
        two_pi_f = (2 * np.pi * self.frequencies).astype(np.float32)
        # One (3, M + 3) @ (M + 3, N) product: the sines, then x, y and 1 for the ramp and the base. Components
        # along the first axis: numpy's (N, M) @ (M, 3) is many times slower.
        terms = np.empty((len(self.phases) + 3, x.size), dtype=np.float32)
        sines = terms[:-3]
        np.multiply(two_pi_f[:, :1], x, out=sines)
        sines += two_pi_f[:, 1:] * y
        sines += self.phases.astype(np.float32)[:, None]
        np.sin(sines, out=sines)
        terms[-3], terms[-2], terms[-1] = x, y, 1
        weights = np.concatenate([self.colours, self.ramp, self.base[None]]).T.astype(np.float32)
        return weights @ terms


def _random_texture(rng: np.random.Generator, width: int) -> Texture:
    components = int(rng.integers(4, 11))
    frequency = np.exp(rng.uniform(np.log(1 / 96), np.log(rng.uniform(0.05, MAX_FREQUENCY)), components))
    if rng.random() < 0.3:  # stripes: the components share one orientation
        orientation = rng.uniform(0, np.pi) + rng.normal(0, 0.12, components)
    else:
        orientation = rng.uniform(0, np.pi, components)
    frequencies = np.stack([frequency * np.cos(orientation), frequency * np.sin(orientation)], axis=1)
    amplitude = frequency ** -rng.uniform(0.2, 1.0)
    amplitude /= np.sqrt(np.sum(amplitude ** 2) / 2)  # unit standard deviation of the sum
    contrast = float(np.exp(rng.uniform(np.log(4), np.log(60))))  # its standard deviation in grey levels
    saturation = rng.uniform(0, 0.6)
    tint = 1 + saturation * rng.normal(0, 1, (components, 3))
    colours = contrast * amplitude[:, None] * tint
    margin = min(127.0, 1.6 * contrast + 10)
    base = rng.uniform(margin, 255 - margin) + rng.uniform(-25, 25, 3) * (1 - contrast / 60)
    ramp = rng.uniform(-1, 1, (2, 3)) * (25.0 / width)
    return Texture(base, ramp, frequencies, rng.uniform(0, 2 * np.pi, components), colours)


# --- scenes ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Surface:
    """``d(x, y) = a·x + b·y + c`` over ``shape`` (None: everywhere), coloured by ``texture``."""

    a: float
    b: float
    c: float
    shape: Shape | None
    texture: Texture

    def disparity(self, x, y):
        return self.a * x + self.b * y + self.c

    def left_x(self, x_view, y, shift: int):
        """The left-view x of the point of this surface seen at x_view of a view shifted by ``shift`` disparities
        (0: the left view, where it is x_view; 1: the right view, solving x_l - d(x_l, y) = x_view)."""
        return (x_view + shift * (self.b * y + self.c)) / (1 - shift * self.a)


def random_scene(rng: np.random.Generator, height: int, width: int,
                 max_disparity: float | None = None) -> list[Surface]:
    """A slanted background plane and 3 to 8 foreground objects of random shapes, slants and textures; with
    ``max_disparity``, every surface's disparity scaled by one factor so that none exceeds it in the frame."""
    a = rng.uniform(-0.03, 0.03)  # the background changes by a·W across the image...
    b = rng.uniform(-0.02, 0.06) * width / height  # ...and by b·H down it
    c = rng.uniform(0.01, 0.06) * width - a * width / 2 - b * height / 2
    corners = [a * x + b * y + c for x in (0, 1.4 * width) for y in (0, height - 1)]  # the right view sees x_l > W
    c += max(0.0, 0.01 * width - min(corners))
    surfaces = [Surface(a, b, c, None, _random_texture(rng, width))]
    for _ in range(int(rng.integers(3, 9))):
        cx = rng.uniform(-0.05, 1.05) * width
        cy = rng.uniform(-0.05, 1.05) * height
        size = float(np.exp(rng.uniform(np.log(0.06), np.log(0.32)))) * min(height, width)
        shape = _random_shape(rng, cx, cy, size)
        centre = min(a * cx + b * cy + c + rng.uniform(0.02, 0.2) * width, 0.28 * width)
        spread = 0.03 * width / size  # at most 3 % of W of disparity change across the object's radius
        ka, kb = (float(np.clip(rng.uniform(-spread, spread), -0.3, 0.3)) for _ in range(2))
        kc = centre - ka * cx - kb * cy
        lowest = min(ka * (cx + sx * size) + kb * (cy + sy * size) + kc for sx in (-1, 1) for sy in (-1, 1))
        kc += max(0.0, 0.01 * width - lowest)
        surfaces.append(Surface(ka, kb, kc, shape, _random_texture(rng, width)))
    if max_disparity is not None:
        surfaces = _limit_disparity(surfaces, height, width, max_disparity)
    return surfaces


def _limit_disparity(surfaces: list[Surface], height: int, width: int, limit: float) -> list[Surface]:
    """The scene with every surface's (a, b, c) multiplied by min(1, limit / the scene's largest disparity),
    bounded over the frame (the background) or over the part of each object's bounding square in the frame:
    one factor for all, so the depth order, the shapes and hence the occlusions stay those of the scene; an
    affine disparity's maximum over a box lies at one of its corners."""
    def largest(surface: Surface) -> float:
        x0, x1, y0, y1 = 0.0, width - 1.0, 0.0, height - 1.0
        if surface.shape is not None:
            shape = surface.shape
            x0, x1 = max(x0, shape.cx - shape.radius), min(x1, shape.cx + shape.radius)
            y0, y1 = max(y0, shape.cy - shape.radius), min(y1, shape.cy + shape.radius)
            if x0 > x1 or y0 > y1:
                return 0.0  # outside the frame: never seen in the left view
        return max(surface.disparity(x, y) for x in (x0, x1) for y in (y0, y1))

    scale = min(1.0, limit / max(largest(surface) for surface in surfaces))
    return [Surface(s.a * scale, s.b * scale, s.c * scale, s.shape, s.texture) for s in surfaces]


# --- rendering ---------------------------------------------------------------------------------------------

def _visible(surfaces: Sequence[Surface], x_view: np.ndarray, y: np.ndarray, shift: int):
    """For points (x_view, y) of a view (H, W arrays; shift 0 left, 1 right): the index of the visible surface
    (largest disparity among those whose mask holds the seen point), the seen point's left-view x and its
    disparity. Rows are visited only within each shape's bounding circle."""
    best = np.zeros(x_view.shape, dtype=np.int16)
    background = surfaces[0]
    best_x = background.left_x(x_view, y, shift)
    best_d = background.disparity(best_x, y)
    rows = y[:, 0]
    for index, surface in enumerate(surfaces[1:], start=1):
        shape = surface.shape
        r0 = int(np.searchsorted(rows, shape.cy - shape.radius, side="left"))
        r1 = int(np.searchsorted(rows, shape.cy + shape.radius, side="right"))
        if r0 >= r1:
            continue
        band = slice(r0, r1)
        x_left = surface.left_x(x_view[band], y[band], shift)
        d = surface.disparity(x_left, y[band])
        candidate = (np.abs(x_left - shape.cx) <= shape.radius) & (d > best_d[band])
        ii, jj = np.nonzero(candidate)
        hit = shape.contains(x_left[ii, jj], y[band][ii, jj])
        ii, jj = ii[hit] + r0, jj[hit]
        best[ii, jj] = index
        best_x[ii, jj] = x_left[ii - r0, jj]
        best_d[ii, jj] = d[ii - r0, jj]
    return best, best_x, best_d


def _shade(surfaces: Sequence[Surface], which: np.ndarray, x_left: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The uint8 (H, W, 3) image: each pixel the texture of its surface ``which`` at (x_left, y)."""
    order = np.argsort(which, axis=None, kind="stable")  # pixels grouped by surface
    ends = np.cumsum(np.bincount(which.ravel(), minlength=len(surfaces)))
    xs, ys = x_left.ravel()[order], y.ravel()[order]
    colours = np.empty((3, which.size), dtype=np.float32)
    start = 0
    for surface, end in zip(surfaces, ends):
        if end > start:
            colours[:, start:end] = surface.texture(xs[start:end], ys[start:end])
        start = end
    image = np.empty((3, which.size), dtype=np.float32)
    image[:, order] = colours
    return np.clip(np.rint(image), 0, 255).astype(np.uint8).reshape(3, *which.shape).transpose(1, 2, 0).copy()


@dataclass
class RenderedPair:
    """A rendered pair: ``left``, ``right`` uint8 (H, W, 3) BGR; ``disparity`` float32 (H, W) of the left view;
    ``occlusion`` bool (H, W), left pixels whose point the right view does not see; ``object_map`` uint8 (H, W),
    the surface each left pixel sees (0 background); ``right_surface`` (H, W), the surface each right pixel
    sees, and ``right_left_x`` float64 (H, W), the left-view x of that point (for checking the geometry)."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    occlusion: np.ndarray
    object_map: np.ndarray
    right_surface: np.ndarray
    right_left_x: np.ndarray


def render(surfaces: Sequence[Surface], height: int, width: int) -> RenderedPair:
    """Renders both views of a scene by the rules in the module docstring (the first surface must have no mask:
    it is the background, seen wherever nothing else is)."""
    if surfaces[0].shape is not None or any(s.shape is None for s in surfaces[1:]):
        raise ValueError("render: the first surface is the background (shape None), the others have shapes")
    if any(s.a >= 1 for s in surfaces):
        raise ValueError("render: every surface needs a < 1 (d must grow slower than x)")
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    left_which, _, left_d = _visible(surfaces, x, y, shift=0)
    right_which, right_x, _ = _visible(surfaces, x, y, shift=1)
    x_right = x - left_d
    seen_which, _, _ = _visible(surfaces, x_right, y, shift=1)
    occlusion = (seen_which != left_which) | (x_right < 0) | (x_right > width - 1)
    return RenderedPair(left=_shade(surfaces, left_which, x, y), right=_shade(surfaces, right_which, right_x, y),
                        disparity=left_d.astype(np.float32), occlusion=occlusion,
                        object_map=left_which.astype(np.uint8), right_surface=right_which, right_left_x=right_x)


def render_sample(seed: int, split: str, index: int, height: int, width: int,
                  max_disparity: float | None = None) -> RenderedPair:
    """Sample ``index`` of ``split`` (TRAIN or TEST) of the synthetic set of seed ``seed`` (disparities at most
    ``max_disparity`` if given: the same scene, its disparities scaled down)."""
    rng = np.random.default_rng(np.random.SeedSequence([_TAG, seed, _SPLIT_CODES[split], index]))
    return render(random_scene(rng, height, width, max_disparity), height, width)


# --- the data set on disk ----------------------------------------------------------------------------------

def sample_id(split: str, index: int) -> str:
    """The Scene Flow style id of sample ``index``: ``<split>/A/<index // 10>/<index % 10>`` (4 digits each)."""
    return f"{split}/A/{index // 10:04d}/{index % 10:04d}"


def _write_sample(task: tuple[str, str, int, int, int, int, float | None]) -> dict:
    root, split, index, seed, height, width, max_disparity = task
    pair = render_sample(seed, split, index, height, width, max_disparity)
    _, letter, sequence, frame = sample_id(split, index).split("/")
    tail = Path(split, letter, sequence)
    root = Path(root)
    for view, image in (("left", pair.left), ("right", pair.right)):
        write_image(root / "frames_cleanpass" / tail / view / f"{frame}.png", image)
    write_pfm(root / "disparity" / tail / "left" / f"{frame}.pfm", pair.disparity)
    write_label_png(root / "occlusion" / tail / "left" / f"{frame}.png", pair.occlusion.astype(np.uint8) * 255)
    write_label_png(root / "object_map" / tail / "left" / f"{frame}.png", pair.object_map)
    return {"min": float(pair.disparity.min()), "max": float(pair.disparity.max()),
            "occluded": float(pair.occlusion.mean())}


def generate(out: str | os.PathLike, train: int = DEFAULTS["train"], test: int = DEFAULTS["test"],
             height: int = DEFAULTS["height"], width: int = DEFAULTS["width"], seed: int = DEFAULTS["seed"],
             workers: int | None = None, progress: Callable[[int, int], None] | None = None,
             max_disparity: float | None = DEFAULTS["max_disparity"]) -> dict:
    """Writes the synthetic set to ``out`` (see the module docstring) and returns its manifest, with the
    disparity range and mean occluded fraction over all samples under ``"stats"``. ``max_disparity`` (pixels)
    scales each scene's disparities down so that none exceeds it (None: the scene's own, up to ~31 % of W).

    ``out`` must be missing, empty, or a previous synthetic set (which is replaced). ``workers`` processes render
    in parallel (default: the CPUs this process may use); ``progress(done, total)`` is called as samples are
    written.
    """
    if min(train, test) < 0 or train + test == 0:
        raise UsageError(f"generate: need train, test >= 0 and at least one sample, got {train}, {test}")
    if height < 8 or width < 16:
        raise UsageError(f"generate: frames of at least 8x16 (HxW), got {height}x{width}")
    if max_disparity is not None and not max_disparity > 0:
        raise UsageError(f"generate: max_disparity must be positive, got {max_disparity}")
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise UsageError(f"{out}: exists and is not a directory")
        if (out / MANIFEST).is_file():
            (out / MANIFEST).unlink()  # first, so that an interrupted regeneration leaves no valid set
            for folder in _SUBFOLDERS:
                shutil.rmtree(out / folder, ignore_errors=True)
        elif any(out.iterdir()):
            raise UsageError(f"{out}: not empty and not a synthetic stereo set (no {MANIFEST}); refusing to write "
                             f"into it")
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(str(out), split, i, seed, height, width, max_disparity)
             for split, count in (("TRAIN", train), ("TEST", test)) for i in range(count)]
    workers = workers or len(os.sched_getaffinity(0))
    stats = []
    results = parallel_map((__name__, "_write_sample"), tasks, processes=min(workers, len(tasks)),
                           job="generating the synthetic set", chunksize=2)
    for done, result in enumerate(results, start=1):
        stats.append(result)
        if progress is not None:
            progress(done, len(tasks))
    manifest = {"generator": "msfnet_caffe.data.synthetic", "format": FORMAT, "seed": seed, "height": height,
                "width": width, "max_disparity": max_disparity, "splits": {"TRAIN": train, "TEST": test}}
    write_atomically(out / MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode(), parents=True)
    manifest["stats"] = {"disparity_min": min(s["min"] for s in stats),
                         "disparity_max": max(s["max"] for s in stats),
                         "occluded_fraction": sum(s["occluded"] for s in stats) / len(stats)}
    return manifest
