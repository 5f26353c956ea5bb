"""What varies from one recording to the next, whatever the class: the recording's "look".

A real grasp dataset is recorded over days: the light changes (and its direction), the arm moves
faster or slower, the camera is mounted a little tilted, the table cover changes, other things
lie about, and the sensor's biases drift. A model that only ever saw one of each learns them
instead of the object. :func:`draw_look` draws all of them per recording from the recording's
own seed; the ranges are those of DAVIS346 recordings of table-top scenes (indoor light from
about 30 to 1000 lux, background activity 0.05 to a few Hz per pixel, refractory periods of
0.1 to 0.5 ms, a few hot pixels), chosen wide rather than narrow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: light levels (units of a white surface in the demo's bright light) per light setting
LIGHT_RANGE = {"bright": (0.35, 1.6), "dim": (0.008, 0.035)}
#: table covers; each domain draws from all of them with its own preference
TABLES = ("wood", "mat", "cloth", "tiles", "paper")
_TABLE_P = {"egrasp": (0.4, 0.1, 0.2, 0.15, 0.15), "neuro": (0.1, 0.4, 0.2, 0.15, 0.15)}
#: nominal focal length in pixels of a DAVIS346 with a 4.5 mm lens (18.5 um pixels)
FOCAL_PX = 243.0
MAX_TILT_DEG = 12.0
MAX_DISTRACTORS = 3


@dataclass(frozen=True)
class Look:
    """Per-recording conditions. Angles in radians, speeds relative to the domain's nominal."""

    illumination: float      # scene light level
    light_tilt: tuple[float, float]  # log-light gradient across the table, per world unit
    spot: tuple[float, float, float, float]  # extra light: gain, centre x, y (units), radius
    speed: float             # mean speed of the camera motion
    speed_wobble: tuple[float, float, float]  # relative modulation, Hz, phase
    tilt: float              # camera tilt from looking straight down
    tilt_dir: float          # direction of the tilt in the image
    table: str
    distractors: int

    def keystone(self) -> tuple[float, float]:
        """The perspective row ``(g_x, g_y)`` (1/pixel) of a pinhole camera tilted by ``tilt``."""
        g = math.tan(self.tilt) / FOCAL_PX
        return g * math.cos(self.tilt_dir), g * math.sin(self.tilt_dir)

    def time_warp(self, t_s: np.ndarray) -> np.ndarray:
        """Motion time at recording time ``t_s``: ``speed`` on average, faster and slower in
        turn (the derivative stays positive: the arm never runs backwards)."""
        a, f, phi = self.speed_wobble
        t = np.asarray(t_s, float)
        if a == 0.0 or f == 0.0:
            return self.speed * t
        w = 2 * np.pi * f
        return self.speed * (t + a / w * (np.sin(w * t + phi) - np.sin(phi)))


#: a look with none of the variation (straight-down camera, constant speed, plain light)
PLAIN = Look(illumination=1.0, light_tilt=(0.0, 0.0), spot=(0.0, 0.0, 0.0, 1.0), speed=1.0,
             speed_wobble=(0.0, 0.0, 0.0), tilt=0.0, tilt_dir=0.0, table="wood", distractors=0)


def draw_look(rng: np.random.Generator, domain: str, light: str) -> Look:
    """One recording's conditions for ``domain`` under the ``light`` setting."""
    lo, hi = LIGHT_RANGE[light]
    ramp = rng.uniform(0.0, 0.004)  # up to ~1.6x light across a 120-unit view
    ramp_dir = rng.uniform(0, 2 * np.pi)
    spot = (float(rng.uniform(0.0, 1.0) if rng.random() < 0.5 else 0.0),
            float(rng.uniform(-150, 150)), float(rng.uniform(-150, 150)),
            float(rng.uniform(40, 120)))
    n_distract = int(rng.choice(MAX_DISTRACTORS + 1, p=[0.3, 0.3, 0.25, 0.15]))
    return Look(illumination=float(np.exp(rng.uniform(np.log(lo), np.log(hi)))),
                light_tilt=(float(ramp * np.cos(ramp_dir)), float(ramp * np.sin(ramp_dir))),
                spot=spot,
                speed=float(np.exp(rng.uniform(np.log(0.6), np.log(1.6)))),
                speed_wobble=(float(rng.uniform(0.0, 0.7)), float(rng.uniform(0.3, 1.5)),
                              float(rng.uniform(0, 2 * np.pi))),
                tilt=float(np.radians(rng.uniform(0.0, MAX_TILT_DEG))),
                tilt_dir=float(rng.uniform(0, 2 * np.pi)),
                table=str(rng.choice(TABLES, p=_TABLE_P[domain])),
                distractors=n_distract)
