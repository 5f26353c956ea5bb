"""The scene a gripper camera sees: one object on a textured table, and the camera's motion.

The object and table are pre-rendered once per recording into a "canvas" of log intensity in
the table's plane. The camera's motion is a plane-to-sensor similarity per instant (zoom =
approach, translation = pan, in-plane rotation), and a frame is one ``cv2.warpAffine`` of the
canvas. The trajectory keeps the object and its grasp
rectangles inside the sensor at every instant by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from evgrasp.synth.objects import ObjectClass, rasterize, texture

SENSOR_SIZE = (346, 260)
#: light level (scene illumination, in units of a white surface in bright light)
ILLUMINATION = {"bright": 1.0, "dim": 0.02}
#: dark current of the photodiode, same units: it flattens log contrast in dim light
DARK_LEVEL = 0.004
_MARGIN_PX = 6.0
_CANVAS_PX_PER_UNIT = 1.5


@dataclass(frozen=True)
class Trajectory:
    """Smooth camera motion: image of the object centre, rotation and zoom over time.

    ``centre(t) = c0 + sum_k A_k sin(2 pi f_k t + phi_k)`` per axis, ``theta(t) = theta0 +
    omega t + B sin(...)``, ``scale(t) = s0 exp(a sin(...))``. The camera looks straight down
    (no tilt), so each instant is a similarity of the table plane.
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

    def homographies(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 3, 3) maps from object-plane units to sensor pixels at times ``t_s``."""
        t = np.asarray(t_s, float)[:, None]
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
        return h


def project(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply (N, 3, 3) homographies to (K, 2) points: (N, K, 2)."""
    ph = np.concatenate([pts, np.ones((len(pts), 1))], 1)
    out = np.einsum("nij,kj->nki", h, ph)
    return out[..., :2] / out[..., 2:3]


def make_trajectory(rng: np.random.Generator, obj: ObjectClass, domain: str,
                    sensor_size: tuple[int, int] = SENSOR_SIZE) -> Trajectory:
    """A random trajectory that keeps the whole object and its grasps in view."""
    w, h = sensor_size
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
    return Trajectory(c0=(w / 2, h / 2), pan_amp=pan_amp, pan_freq=pan_f,
                      pan_phase=rng.uniform(0, 2 * np.pi, (2, 2)),
                      theta0=float(rng.uniform(0, 2 * np.pi)),
                      omega=float(omega * rng.choice([-1, 1])),
                      wobble=(float(rng.uniform(0.1, 0.4)), float(rng.uniform(0.2, 0.6)),
                              float(rng.uniform(0, 2 * np.pi))),
                      s0=float(s0), zoom=(float(zoom_amp), float(zoom_f),
                                          float(rng.uniform(0, 2 * np.pi))))


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Zero-mean, unit-std noise with features about ``cell`` pixels across."""
    small = (max(int(shape[0] / cell), 2), max(int(shape[1] / cell), 2))
    n = rng.standard_normal(small).astype(np.float32)
    n = cv2.resize(n, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return (n - n.mean()) / (n.std() + 1e-6)


def _table(rng: np.random.Generator, domain: str, shape: tuple[int, int],
           obj_reflectance: float) -> np.ndarray:
    """Table reflectance: wood grain (egrasp) or a speckled mat with a faint grid (neuro).

    The mean is drawn on the other side of the object's reflectance, at least a factor 1.6
    (0.47 in log intensity) away, so the outline always shows.
    """
    hgt, wid = shape
    if domain == "egrasp":
        base = rng.uniform(0.28, 0.4)
        base = min(base, obj_reflectance / 1.6) if obj_reflectance > 0.3 else max(
            base, obj_reflectance * 2.5)
        yy = np.arange(hgt, dtype=np.float32)[:, None]
        warp = 6 * _smooth_noise(rng, shape, 60)
        grain = np.sin(2 * np.pi * (yy + warp) / rng.uniform(9, 16))
        refl = base * (1 + 0.09 * grain + 0.12 * _smooth_noise(rng, shape, 90))
    else:
        base = obj_reflectance * rng.uniform(0.22, 0.4)
        speck = _smooth_noise(rng, shape, 3)
        step = rng.uniform(40, 70) * _CANVAS_PX_PER_UNIT
        yy, xx = np.mgrid[0:hgt, 0:wid].astype(np.float32)
        lines = ((xx % step) < 2.5) | ((yy % step) < 2.5)
        refl = base * (1 + 0.08 * speck + 0.15 * lines + 0.08 * _smooth_noise(rng, shape, 120))
    return refl.astype(np.float32)


class Scene:
    """Canvas of log intensity (object on table under a light level) and its rendering."""

    def __init__(self, obj: ObjectClass, traj: Trajectory, rng: np.random.Generator,
                 domain: str, light: str, sensor_size: tuple[int, int] = SENSOR_SIZE):
        self.obj, self.traj, self.sensor_size = obj, traj, sensor_size
        k = _CANVAS_PX_PER_UNIT
        # the canvas covers every plane point that any pixel can see
        s_min = traj.s0 * np.exp(-traj.zoom[0])
        half = int(np.ceil((np.hypot(*sensor_size) + 8) / s_min * k))
        shape = (2 * half + 1, 2 * half + 1)
        to_px = np.array([[k, 0, half], [0, k, half]], float)
        refl = _table(rng, domain, shape, obj.reflectance)
        cover = rasterize(obj.primitives, shape, to_px)
        shadow_off = rng.uniform(-4, 4, 2) * k
        shadow = cv2.GaussianBlur(np.roll(cover, (int(shadow_off[1]), int(shadow_off[0])), (0, 1)),
                                  (0, 0), 4 * k)
        refl *= 1 - 0.35 * shadow
        r0 = int(np.ceil(obj.radius * k)) + 2
        sl = np.s_[half - r0:half + r0 + 1, half - r0:half + r0 + 1]
        vv, uu = (np.mgrid[-r0:r0 + 1, -r0:r0 + 1] / k)
        pat = texture(obj.texture, obj.texture_params, uu, vv)
        obj_refl = np.clip(obj.reflectance * (1 + obj.texture_params["amp"] * pat), 0.02, 0.98)
        refl[sl] = refl[sl] * (1 - cover[sl]) + obj_refl * cover[sl]
        canvas = np.log(ILLUMINATION[light] * refl + DARK_LEVEL).astype(np.float32)
        self.canvas = cv2.GaussianBlur(canvas, (0, 0), 0.6 * k)  # optics
        # object units -> canvas pixels; its inverse composes with each homography
        self._from_canvas = np.array([[1 / k, 0, -half / k], [0, 1 / k, -half / k], [0, 0, 1]])

    def render(self, h: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Log-intensity frame (H, W) float32 for one similarity (object units -> pixels)."""
        sensor_to_canvas = np.linalg.inv(h @ self._from_canvas)[:2]
        return cv2.warpAffine(self.canvas, sensor_to_canvas, self.sensor_size, dst=out,
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT)
