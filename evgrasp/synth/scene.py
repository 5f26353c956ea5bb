"""The scene a gripper camera sees: one object among others on a table, and the camera's motion.

The object, the distractors and the table under the recording's light are pre-rendered once
per recording into a "canvas" of log intensity in the table's plane. The camera's motion is a
plane-to-sensor similarity per instant (zoom = approach, translation = pan, in-plane
rotation), played at the recording's speed profile and seen through the fixed perspective of a
tilted camera; a frame is one ``cv2.warpPerspective`` of the canvas. The trajectory keeps the
object and its grasp rectangles inside the sensor at every instant by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from evgrasp.synth.look import PLAIN, Look
from evgrasp.synth.objects import Distractor, ObjectClass, make_distractor, rasterize, texture

SENSOR_SIZE = (346, 260)
#: dark current of the photodiode, same units: it flattens log contrast in dim light
DARK_LEVEL = 0.004
_MARGIN_PX = 6.0
_CANVAS_PX_PER_UNIT = 1.5


@dataclass(frozen=True)
class Trajectory:
    """Smooth camera motion: image of the object centre, rotation and zoom over time.

    ``centre(t) = c0 + sum_k A_k sin(2 pi f_k t + phi_k)`` per axis, ``theta(t) = theta0 +
    omega t + B sin(...)``, ``scale(t) = s0 exp(a sin(...))``, each evaluated at the motion time
    ``look.time_warp(t)``; the image of the table plane is that similarity followed by the
    camera tilt's perspective about the sensor centre ``c0``.
    """

    c0: tuple[float, float]
    pan_amp: np.ndarray    # (2 axes, 2 terms)
    pan_freq: np.ndarray   # (2, 2) Hz
    pan_phase: np.ndarray  # (2, 2)
    theta0: float
    omega: float           # rad/s
    wobble: tuple[float, float, float]  # amplitude rad, Hz, phase
    s0: float
    zoom: tuple[float, float, float]    # log amplitude, Hz, phase
    look: Look = PLAIN

    def homographies(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 3, 3) maps from object-plane units to sensor pixels at times ``t_s``."""
        t = self.look.time_warp(np.asarray(t_s, float))[:, None]
        cx = self.c0[0] + (self.pan_amp[0] * np.sin(2 * np.pi * self.pan_freq[0] * t
                                                     + self.pan_phase[0])).sum(1)
        cy = self.c0[1] + (self.pan_amp[1] * np.sin(2 * np.pi * self.pan_freq[1] * t
                                                     + self.pan_phase[1])).sum(1)
        t = t[:, 0]
        theta = self.theta0 + self.omega * t + self.wobble[0] * np.sin(
            2 * np.pi * self.wobble[1] * t + self.wobble[2])
        s = self.s0 * np.exp(self.zoom[0] * np.sin(2 * np.pi * self.zoom[1] * t + self.zoom[2]))
        h = np.zeros((len(t), 3, 3))
        h[:, 0, 0], h[:, 0, 1] = s * np.cos(theta), -s * np.sin(theta)
        h[:, 1, 0], h[:, 1, 1] = s * np.sin(theta), s * np.cos(theta)
        h[:, 0, 2], h[:, 1, 2], h[:, 2, 2] = cx, cy, 1.0
        gx, gy = self.look.keystone()
        if gx or gy:
            cx0, cy0 = self.c0
            shift = np.array([[1, 0, cx0], [0, 1, cy0], [0, 0, 1.0]])
            tilt = np.array([[1, 0, 0], [0, 1, 0], [gx, gy, 1.0]])
            back = np.array([[1, 0, -cx0], [0, 1, -cy0], [0, 0, 1.0]])
            h = (shift @ tilt @ back) @ h
        return h


def project(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply (N, 3, 3) homographies to (K, 2) points: (N, K, 2)."""
    ph = np.concatenate([pts, np.ones((len(pts), 1))], 1)
    out = np.einsum("nij,kj->nki", h, ph)
    return out[..., :2] / out[..., 2:3]


def keystone_margin(look: Look, sensor_size: tuple[int, int]) -> float:
    """``k`` such that the tilt maps the sensor rectangle shrunk by ``1 - k`` about its centre
    into the sensor: ``|g . d| <= k`` for every offset ``d`` from the centre."""
    gx, gy = look.keystone()
    return abs(gx) * sensor_size[0] / 2 + abs(gy) * sensor_size[1] / 2


def make_trajectory(rng: np.random.Generator, obj: ObjectClass, domain: str,
                    sensor_size: tuple[int, int] = SENSOR_SIZE, look: Look = PLAIN
                    ) -> Trajectory:
    """A random trajectory that keeps the whole object and its grasps in view.

    The similarity keeps them in the sensor shrunk by ``1 - k`` (:func:`keystone_margin`), where
    a point at offset ``d`` from the centre lands at ``d / (1 + g . d)``, ``|g . d| <= k (1 - k)``:
    inside the sensor after the tilt.
    """
    shrink = 1.0 - keystone_margin(look, sensor_size)
    w, h = sensor_size[0] * shrink, sensor_size[1] * shrink
    if domain == "egrasp":
        r_img, zoom_amp, zoom_f = rng.uniform(60, 80), rng.uniform(0.08, 0.2), rng.uniform(0.2, 0.5)
        pan_f, omega = rng.uniform(0.3, 0.8, (2, 2)), rng.uniform(0.4, 1.0)
    else:
        r_img, zoom_amp, zoom_f = rng.uniform(32, 50), rng.uniform(0.15, 0.3), rng.uniform(0.4, 0.9)
        pan_f, omega = rng.uniform(0.5, 1.2, (2, 2)), rng.uniform(0.7, 1.4)
    r_max_px = h / 2 - _MARGIN_PX
    s0 = min(r_img / obj.radius, r_max_px / obj.radius / np.exp(zoom_amp))
    r_big = obj.radius * s0 * np.exp(zoom_amp) + _MARGIN_PX + 1
    slack = np.array([max(w / 2 - r_big, 0.0), max(h / 2 - r_big, 0.0)])
    share = rng.dirichlet([2.0, 1.0, 0.6], size=2)[:, :2]  # part of the slack each term uses
    pan_amp = slack[:, None] * share * 0.97
    return Trajectory(c0=(sensor_size[0] / 2, sensor_size[1] / 2), pan_amp=pan_amp,
                      pan_freq=pan_f,
                      pan_phase=rng.uniform(0, 2 * np.pi, (2, 2)),
                      theta0=float(rng.uniform(0, 2 * np.pi)),
                      omega=float(omega * rng.choice([-1, 1])),
                      wobble=(float(rng.uniform(0.1, 0.4)), float(rng.uniform(0.2, 0.6)),
                              float(rng.uniform(0, 2 * np.pi))),
                      s0=float(s0), zoom=(float(zoom_amp), float(zoom_f),
                                          float(rng.uniform(0, 2 * np.pi))), look=look)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Zero-mean, unit-std noise with features about ``cell`` pixels across."""
    small = (max(int(shape[0] / cell), 2), max(int(shape[1] / cell), 2))
    n = rng.standard_normal(small).astype(np.float32)
    n = cv2.resize(n, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return (n - n.mean()) / (n.std() + 1e-6)


def _table(rng: np.random.Generator, kind: str, shape: tuple[int, int],
           obj_reflectance: float) -> np.ndarray:
    """Table reflectance of one cover (see :data:`evgrasp.synth.look.TABLES`).

    The mean is drawn on the other side of the object's reflectance, at least a factor 1.6
    (0.47 in log intensity) away, so the outline always shows.
    """
    hgt, wid = shape
    base = rng.uniform(0.28, 0.4) if kind in ("wood", "tiles") else rng.uniform(0.2, 0.5)
    base = min(base, obj_reflectance / 1.6) if obj_reflectance > 0.3 else max(
        base, obj_reflectance * 2.5)
    # open grids: every pattern below broadcasts them to the canvas only where it must
    yy = np.arange(hgt, dtype=np.float32)[:, None]
    xx = np.arange(wid, dtype=np.float32)[None, :]
    k = _CANVAS_PX_PER_UNIT
    if kind == "wood":
        ang = rng.uniform(0, np.pi)
        along = yy * np.cos(ang) + xx * np.sin(ang)
        warp = 6 * _smooth_noise(rng, shape, 60)
        grain = np.sin(2 * np.pi * (along + warp) / rng.uniform(9, 16))
        pattern = 0.09 * grain + 0.12 * _smooth_noise(rng, shape, 90)
    elif kind == "mat":
        step = rng.uniform(40, 70) * k
        lines = ((xx % step) < 2.5) | ((yy % step) < 2.5)
        pattern = (0.08 * _smooth_noise(rng, shape, 3) + 0.15 * lines
                   + 0.08 * _smooth_noise(rng, shape, 120))
    elif kind == "cloth":  # a fine weave under slow folds
        period = rng.uniform(2.5, 5.0) * k
        weave = np.sin(2 * np.pi * xx / period) * np.sin(2 * np.pi * yy / period)
        pattern = 0.06 * weave + 0.18 * _smooth_noise(rng, shape, rng.uniform(40, 120))
    elif kind == "tiles":  # squares with dark grout; neighbouring tiles differ a little
        step = rng.uniform(25, 60) * k
        grout = ((xx % step) < 1.5 * k) | ((yy % step) < 1.5 * k)
        cells = _smooth_noise(rng, (max(int(hgt / step) + 1, 2), max(int(wid / step) + 1, 2)), 1)
        shade = cells[(yy // step).astype(int), (xx // step).astype(int)]
        pattern = 0.06 * shade - 0.35 * grout + 0.05 * _smooth_noise(rng, shape, 60)
    elif kind == "paper":  # sheets with print: dark strokes on a pale, faintly grainy ground
        strokes = np.zeros(shape, np.float32)
        for _ in range(int(rng.integers(10, 40))):
            p0 = rng.uniform(0, (wid, hgt))
            p1 = p0 + rng.uniform(-40, 40, 2) * k
            cv2.line(strokes, tuple(int(v) for v in p0), tuple(int(v) for v in p1), 1.0,
                     int(rng.integers(1, 4)), cv2.LINE_AA)
        pattern = 0.05 * _smooth_noise(rng, shape, 4) - 0.4 * strokes
    else:
        raise ValueError(f"unknown table cover {kind!r}")
    return (base * np.clip(1 + pattern, 0.3, None)).astype(np.float32)


def _light(look: Look, shape: tuple[int, int], half: int) -> np.ndarray:
    """The light falling on each canvas pixel: level x gradient x (1 + spot)."""
    k = _CANVAS_PX_PER_UNIT
    y = (np.arange(shape[0], dtype=np.float64) - half) / k
    x = (np.arange(shape[1], dtype=np.float64) - half) / k
    gx, gy = look.light_tilt
    gain, sx, sy, sr = look.spot
    # both factors are separable in x and y: outer products of two vectors
    light = np.outer(np.exp(gy * y), np.exp(gx * x))
    if gain:
        spot = np.outer(np.exp(-(y - sy) ** 2 / (2 * sr * sr)), np.exp(-(x - sx) ** 2 / (2 * sr * sr)))
        light *= 1 + gain * spot
    return (look.illumination * light).astype(np.float32)


class Scene:
    """Canvas of log intensity (objects on the table under the recording's light) and its
    rendering."""

    def __init__(self, obj: ObjectClass, traj: Trajectory, rng: np.random.Generator,
                 look: Look = PLAIN, sensor_size: tuple[int, int] = SENSOR_SIZE):
        self.obj, self.traj, self.sensor_size = obj, traj, sensor_size
        k = _CANVAS_PX_PER_UNIT
        # the canvas covers every plane point that any pixel can see, tilt included
        s_min = traj.s0 * np.exp(-traj.zoom[0]) * (1 - keystone_margin(look, sensor_size))
        half = int(np.ceil((np.hypot(*sensor_size) + 8) / s_min * k))
        shape = (2 * half + 1, 2 * half + 1)
        to_px = np.array([[k, 0, half], [0, k, half]], float)
        refl = _table(rng, look.table, shape, obj.reflectance)
        cover = rasterize(obj.primitives, shape, to_px)
        shadow_off = rng.uniform(-4, 4, 2) * k
        painted = [(cover, None)]
        #: (distractor, its centre in object units) on the table
        self.distractors: list[tuple[Distractor, np.ndarray]] = []
        for _ in range(look.distractors):
            d = make_distractor(rng)
            # anywhere around the object, never over it or its grasps
            r = obj.radius + d.radius + rng.uniform(6, 70)
            phi = rng.uniform(0, 2 * np.pi)
            centre = r * np.array([np.cos(phi), np.sin(phi)])
            at = to_px.copy()
            at[:, 2] += k * centre
            painted.append((rasterize(d.primitives, shape, at), d.reflectance))
            self.distractors.append((d, centre))
        shade = np.maximum.reduce([c for c, _ in painted])
        shadow = cv2.GaussianBlur(np.roll(shade, (int(shadow_off[1]), int(shadow_off[0])), (0, 1)),
                                  (0, 0), 4 * k)
        refl *= 1 - 0.35 * shadow
        for c, d_refl in painted[1:]:
            refl = refl * (1 - c) + d_refl * c
        r0 = int(np.ceil(obj.radius * k)) + 2
        sl = np.s_[half - r0:half + r0 + 1, half - r0:half + r0 + 1]
        vv, uu = (np.mgrid[-r0:r0 + 1, -r0:r0 + 1] / k)
        pat = texture(obj.texture, obj.texture_params, uu, vv)
        obj_refl = np.clip(obj.reflectance * (1 + obj.texture_params["amp"] * pat), 0.02, 0.98)
        refl[sl] = refl[sl] * (1 - cover[sl]) + obj_refl * cover[sl]
        canvas = np.log(_light(look, shape, half) * refl + DARK_LEVEL).astype(np.float32)
        self.canvas = cv2.GaussianBlur(canvas, (0, 0), 0.6 * k)  # optics
        # object units -> canvas pixels; its inverse composes with each homography
        self._from_canvas = np.array([[1 / k, 0, -half / k], [0, 1 / k, -half / k], [0, 0, 1]])

    def render(self, h: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Log-intensity frame (H, W) float32 for one homography (object units -> pixels)."""
        sensor_to_canvas = np.linalg.inv(h @ self._from_canvas)
        if not sensor_to_canvas[2, 0] and not sensor_to_canvas[2, 1]:
            return cv2.warpAffine(self.canvas, sensor_to_canvas[:2] / sensor_to_canvas[2, 2],
                                  self.sensor_size, dst=out,
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REFLECT)
        return cv2.warpPerspective(self.canvas, sensor_to_canvas, self.sensor_size, dst=out,
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_REFLECT)
