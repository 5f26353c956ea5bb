"""Procedural grasp objects: one per class, drawn from the seed, with grasp rectangles.

An object lives in its own plane coordinates ("world units", about one sensor pixel at the
nominal camera distance), centred on the origin. It is a list of filled primitives (polygons,
each adding or cutting material), a surface texture and one or more grasp rectangles fixed to
it. Class ``i`` of a domain depends only on ``(seed, domain, i)``, so a dataset with more
classes holds the smaller one's classes unchanged.

The ``egrasp`` domain draws ellipses, superellipses, polygons and composites (handles, L and T
shapes); ``neuro`` draws other families (stars, gears, rings, crescents, tools, blobs) with
other textures and several valid grasps per object. Some consecutive classes form similar pairs
(same family and texture kind, a changed aspect ratio and pattern scale).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

DOMAINS = ("egrasp", "neuro")
EGRASP_FAMILIES = ("ellipse", "superellipse", "polygon", "handle", "lshape", "tshape")
NEURO_FAMILIES = ("star", "gear", "ring", "crescent", "tool", "blob", "cross")
EGRASP_TEXTURES = ("plain", "stripes", "checker", "dots", "band")
NEURO_TEXTURES = ("rings", "speckle", "grid", "stripes", "halves")
_DOMAIN_KEY = {"egrasp": 101, "neuro": 202}
_N_OUTLINE = 96


@dataclass(frozen=True)
class ObjectClass:
    """One class: its outline primitives, texture and grasp rectangles (world units).

    ``primitives`` are ``(polygon (K, 2), sign)`` filled in order (sign +1 adds, -1 cuts a
    hole). ``grasps`` is ``(G, 4, 2)``, corners in order with p1->p2 along the opening.
    ``radius`` bounds every point of the object and of its grasps.
    """

    name: str
    family: str
    primitives: list[tuple[np.ndarray, int]]
    reflectance: float
    texture: str
    texture_params: dict = field(default_factory=dict)
    grasps: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    radius: float = 0.0


def _superellipse(a: float, b: float, n: float) -> np.ndarray:
    phi = np.linspace(0, 2 * np.pi, _N_OUTLINE, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([a * np.sign(c) * np.abs(c) ** (2 / n), b * np.sign(s) * np.abs(s) ** (2 / n)], 1)


def _radial(radius_fn) -> np.ndarray:
    phi = np.linspace(0, 2 * np.pi, 2 * _N_OUTLINE, endpoint=False)
    r = radius_fn(phi)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], 1)


def _rect(cx: float, cy: float, w: float, h: float) -> np.ndarray:
    return np.array([[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2],
                     [cx + w / 2, cy + h / 2], [cx - w / 2, cy + h / 2]], float)


def _shape(family: str, size: float, aspect: float, shape_k: float, rng: np.random.Generator
           ) -> list[tuple[np.ndarray, int]]:
    """Primitives of one family; ``size`` is the half-length, ``aspect`` width/length."""
    a, b = size, size * aspect
    if family == "ellipse":
        return [(_superellipse(a, b, 2.0), 1)]
    if family == "superellipse":
        return [(_superellipse(a, b, shape_k), 1)]
    if family == "polygon":
        n = int(round(shape_k))
        phi = np.arange(n) * 2 * np.pi / n + rng.uniform(-0.15, 0.15, n)
        r = rng.uniform(0.85, 1.0, n)
        return [(np.stack([a * r * np.cos(phi), b * r * np.sin(phi)], 1), 1)]
    if family == "handle":  # a bar with a round knob at one end
        return [(_rect(-0.25 * a, 0, 1.5 * a, 0.55 * b), 1),
                (_superellipse(0.55 * b * shape_k / 2, 0.9 * b, 2.0) + [0.6 * a, 0], 1)]
    if family == "lshape":
        t = 0.45 * b * shape_k / 2
        return [(_rect(0, b / 2 - t / 2, 2 * a, t), 1), (_rect(-a + t / 2, 0, t, b), 1)]
    if family == "tshape":
        t = 0.4 * b * shape_k / 2
        return [(_rect(0, -b / 2 + t / 2, 2 * a, t), 1), (_rect(0, t / 2, t, b), 1)]
    if family == "star":
        k = int(round(shape_k))
        return [(_radial(lambda p: a * (0.72 + 0.28 * np.cos(k * p))), 1)]
    if family == "gear":
        k = int(round(shape_k)) + 4
        return [(_radial(lambda p: a * (0.82 + 0.18 * np.tanh(4 * np.cos(k * p)))), 1)]
    if family == "ring":
        return [(_superellipse(a, a * (0.75 + 0.25 * aspect), 2.0), 1),
                (_superellipse(a * 0.25 * shape_k, a * 0.2 * shape_k, 2.0), -1)]
    if family == "crescent":
        return [(_superellipse(a, a, 2.0), 1),
                (_superellipse(a * 0.8, a * 0.8, 2.0) + [a * 0.25 * shape_k, 0], -1)]
    if family == "tool":  # long thin handle with a wide head
        return [(_rect(-0.2 * a, 0, 1.6 * a, 0.3 * b), 1),
                (_superellipse(0.35 * a, 0.6 * b * shape_k / 2, 4.0) + [0.62 * a, 0], 1)]
    if family == "cross":
        t = 0.35 * b * shape_k / 2
        return [(_rect(0, 0, 2 * a, t), 1), (_rect(0, 0, t, 2 * b), 1)]
    if family == "blob":
        coef = rng.normal(0, 0.12, (4, 2))
        return [(_radial(lambda p: a * (1 + sum(c0 * np.cos((i + 2) * p) + c1 * np.sin((i + 2) * p)
                                              for i, (c0, c1) in enumerate(coef)))), 1)]
    raise ValueError(f"unknown object family {family!r}")


def rasterize(primitives: list[tuple[np.ndarray, int]], shape: tuple[int, int],
              to_pixels: np.ndarray) -> np.ndarray:
    """Anti-aliased coverage (float32 in [0, 1]) of the primitives on an image of ``shape`` (H, W).

    ``to_pixels`` is a 2 x 3 affine map from world units to pixel coordinates.
    """
    mask = np.zeros(shape, np.uint8)
    for poly, sign in primitives:
        pts = poly @ to_pixels[:, :2].T + to_pixels[:, 2]
        cv2.fillPoly(mask, [np.round(pts * 16).astype(np.int32)], 255 if sign > 0 else 0,
                     lineType=cv2.LINE_AA, shift=4)
    return mask.astype(np.float32) / 255.0


def texture(kind: str, params: dict, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Surface pattern in [-1, 1] at object coordinates ``u``, ``v`` (world units)."""
    period = params.get("period", 10.0)
    ang = params.get("angle", 0.0)
    along = u * np.cos(ang) + v * np.sin(ang)
    if kind == "plain":
        return np.zeros_like(u)
    if kind == "stripes":
        return np.sin(2 * np.pi * along / period)
    if kind == "checker":
        across = -u * np.sin(ang) + v * np.cos(ang)
        return np.tanh(3 * np.sin(np.pi * along / period) * np.sin(np.pi * across / period))
    if kind == "dots":
        across = -u * np.sin(ang) + v * np.cos(ang)
        d = np.hypot((along / period) % 1 - 0.5, (across / period) % 1 - 0.5)
        return np.where(d < 0.25, 1.0, -0.3)
    if kind == "band":
        return np.where(np.abs(along) < period, 1.0, -0.2)
    if kind == "rings":
        return np.sin(2 * np.pi * np.hypot(u, v) / period)
    if kind == "grid":
        across = -u * np.sin(ang) + v * np.cos(ang)
        line = np.minimum(np.abs((along / period) % 1 - 0.5), np.abs((across / period) % 1 - 0.5))
        return np.where(line > 0.4, 1.0, -0.2)
    if kind == "speckle":  # irregular blotches: a sum of incommensurate waves, sharpened
        w = (np.sin(u / period * 2.1 + 3 * np.sin(v / period * 1.3))
             + np.sin(v / period * 1.7 - 2 * np.sin(u / period * 0.9)))
        return np.tanh(2 * w)
    if kind == "halves":
        return np.where(along > 0, 1.0, -1.0)
    raise ValueError(f"unknown texture {kind!r}")


def _grasps(primitives: list[tuple[np.ndarray, int]], size: float, several: bool
            ) -> np.ndarray:
    """Grasp rectangles across the object's minor axis (one, or several along the major axis)."""
    scale = 2.0  # raster pixels per world unit
    half = int(np.ceil(2.2 * size * scale))
    aff = np.array([[scale, 0, half], [0, scale, half]], float)
    mask = rasterize(primitives, (2 * half + 1, 2 * half + 1), aff) > 0.5
    ys, xs = np.nonzero(mask)
    pts = (np.stack([xs, ys], 1) - half) / scale
    centre = pts.mean(0)
    cov = np.cov((pts - centre).T)
    evals, evecs = np.linalg.eigh(cov)
    major, minor = evecs[:, 1], evecs[:, 0]
    rel = pts - centre
    s_major, s_minor = rel @ major, rel @ minor
    length = s_major.max() - s_major.min()
    offsets = [-0.28 * length, 0.0, 0.28 * length] if several else [0.0]
    rects = []
    for off in offsets:
        # the jaws close over a band of the object around the grasp's centre line
        strip = np.abs(s_major - off) < (0.08 if several else 0.15) * length + 1.0
        if strip.sum() < 4:
            continue
        lo, hi = s_minor[strip].min(), s_minor[strip].max()
        opening = (hi - lo) * 1.2 + 4.0
        jaw = max(0.5 * opening, (0.2 if several else 0.35) * length, 12.0)
        mid = centre + major * off + minor * (lo + hi) / 2
        p1 = mid - minor * opening / 2 - major * jaw / 2
        p2 = mid + minor * opening / 2 - major * jaw / 2
        p3 = mid + minor * opening / 2 + major * jaw / 2
        p4 = mid - minor * opening / 2 + major * jaw / 2
        rects.append([p1, p2, p3, p4])
    if several and s_major.max() - s_major.min() < 1.5 * (s_minor.max() - s_minor.min()):
        # compact objects can also be taken along the major axis
        lo, hi = s_major.min(), s_major.max()
        opening, jaw = (hi - lo) * 1.15 + 4.0, max(0.25 * (hi - lo), 8.0)
        mid = centre + major * (lo + hi) / 2
        rects.append([mid - major * opening / 2 - minor * jaw / 2,
                      mid + major * opening / 2 - minor * jaw / 2,
                      mid + major * opening / 2 + minor * jaw / 2,
                      mid - major * opening / 2 + minor * jaw / 2])
    return np.asarray(rects, float)


def _draw_params(rng: np.random.Generator, domain: str, family: str, texture_kind: str) -> dict:
    shape_k = {"superellipse": rng.uniform(0.8, 5.0), "polygon": rng.integers(3, 9),
               "star": rng.integers(3, 8), "gear": rng.integers(3, 9)}.get(family,
                                                                          rng.uniform(1.4, 2.6))
    if domain == "egrasp":
        size, aspect = rng.uniform(34, 56), rng.uniform(0.4, 1.0)
        dark = rng.random() < 0.25
        refl = rng.uniform(0.06, 0.12) if dark else rng.uniform(0.65, 0.92)
    else:
        size, aspect = rng.uniform(26, 60), rng.uniform(0.3, 1.0)
        refl = rng.uniform(0.45, 0.95)
    return {"family": family, "shape_k": float(shape_k), "size": float(size),
            "aspect": float(aspect), "reflectance": float(refl),
            "texture": texture_kind,
            "tex_amp": float(rng.uniform(0.25, 0.5)), "period": float(rng.uniform(5, 14)),
            "angle": float(rng.uniform(0, np.pi)), "shape_seed": int(rng.integers(2**31))}


def make_class(i: int, seed: int, domain: str) -> ObjectClass:
    """Class ``i`` of ``domain`` for ``seed`` (independent of how many classes are made)."""
    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}")
    key = _DOMAIN_KEY[domain]
    pair_partner = i % 2 == 1 and (i // 2) % 2 == 0  # classes 1, 5, 9, ... resemble i - 1
    base = i - 1 if pair_partner else i
    # families and textures cycle (in a seeded order) so that few classes already differ
    fams = EGRASP_FAMILIES if domain == "egrasp" else NEURO_FAMILIES
    texs = EGRASP_TEXTURES if domain == "egrasp" else NEURO_TEXTURES
    order = np.random.default_rng([seed, key])
    fam_perm, tex_perm = order.permutation(len(fams)), order.permutation(len(texs))
    params = _draw_params(np.random.default_rng([seed, key, base]), domain,
                          fams[fam_perm[base % len(fams)]], texs[tex_perm[base % len(texs)]])
    if pair_partner:
        rng = np.random.default_rng([seed, key, i, 1])
        aspect = params["aspect"]
        params["aspect"] = float(aspect * 1.35 if aspect * 1.35 <= 1.0 else max(aspect * 0.7, 0.3))
        params["period"] = float(params["period"] * rng.choice([0.6, 1.6]))
        params["reflectance"] = float(np.clip(params["reflectance"] + rng.uniform(-0.1, 0.1),
                                              0.05, 0.95))
    shape_rng = np.random.default_rng([params["shape_seed"], key])
    prims = _shape(params["family"], params["size"], params["aspect"], params["shape_k"],
                   shape_rng)
    grasps = _grasps(prims, params["size"], several=domain == "neuro")
    pts = np.concatenate([p for p, s in prims if s > 0] + [grasps.reshape(-1, 2)])
    radius = float(np.hypot(pts[:, 0], pts[:, 1]).max())
    prefix = "e" if domain == "egrasp" else "n"
    return ObjectClass(name=f"{prefix}{i:03d}_{params['family']}", family=params["family"],
                       primitives=prims, reflectance=params["reflectance"],
                       texture=params["texture"],
                       texture_params={"amp": params["tex_amp"], "period": params["period"],
                                       "angle": params["angle"]},
                       grasps=grasps, radius=radius)


def make_classes(n: int, seed: int, domain: str) -> list[ObjectClass]:
    """The first ``n`` classes of ``domain`` for ``seed``."""
    return [make_class(i, seed, domain) for i in range(n)]


DISTRACTOR_FAMILIES = ("box", "disc", "stick", "pebble")
#: smaller than the smallest class of either domain (about 33 world units)
MAX_DISTRACTOR_RADIUS = 28.0


@dataclass(frozen=True)
class Distractor:
    """Something else on the table: not a class, never grasped (world units, own centre)."""

    family: str
    primitives: list[tuple[np.ndarray, int]]
    reflectance: float
    radius: float


def make_distractor(rng: np.random.Generator) -> Distractor:
    """A small generic object (box, disc, pen-like stick or pebble), smaller than any class
    (its radius is at most :data:`MAX_DISTRACTOR_RADIUS`)."""
    family = str(rng.choice(DISTRACTOR_FAMILIES))
    size = 1.0
    ang = rng.uniform(0, np.pi)
    if family == "box":
        poly = _rect(0, 0, 2 * size, 2 * size * rng.uniform(0.4, 1.0))
    elif family == "disc":
        poly = _superellipse(size, size, 2.0)
    elif family == "stick":
        poly = _rect(0, 0, 2 * size, rng.uniform(0.08, 0.2))
    else:
        coef = rng.normal(0, 0.1, (3, 2))
        poly = _radial(lambda p: size * (1 + sum(c0 * np.cos((i + 2) * p) + c1 * np.sin((i + 2) * p)
                                                 for i, (c0, c1) in enumerate(coef))))
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    poly = poly @ rot.T
    radius = rng.uniform(8.0, MAX_DISTRACTOR_RADIUS)
    poly *= radius / np.hypot(poly[:, 0], poly[:, 1]).max()
    return Distractor(family, [(poly, 1)], float(rng.uniform(0.05, 0.9)), float(radius))
