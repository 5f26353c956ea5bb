"""Per-pixel DVS event model (ESIM / v2e style) as Numba kernels.

Each pixel remembers the log intensity of its last event. Between two rendered frames the
(optionally low-passed) log intensity is interpolated linearly, so every crossing of the memory
level +- the pixel's contrast threshold gets its own timestamp within the step. Events closer
than the refractory period to the pixel's previous event are lost (the memory still moves on,
as a real pixel's reset level does). Thresholds differ from pixel to pixel; background activity
is Poisson per pixel with a rate that differs between pixels, plus a few hot pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from evgrasp.events import Events

#: longest sub-step of the photoreceptor low-pass integration
LOWPASS_SUBSTEP_US = 500.0


@dataclass(frozen=True)
class DvsParams:
    """Bias-like settings of the simulated sensor (thresholds in log-intensity units)."""

    threshold_on: float = 0.25
    threshold_off: float = 0.25
    threshold_spread: float = 0.03   # relative standard deviation between pixels
    refractory_us: float = 200.0
    lowpass_tau_us: float = 0.0      # photoreceptor time constant; 0 = instantaneous
    background_hz: float = 0.2       # mean background-activity rate per pixel
    hot_pixels: int = 3
    hot_pixel_hz: float = 200.0


@nb.njit(cache=True, nogil=True)
def _step_kernel(raw0, raw1, lp, mem, lo, hi, last_t, th_on, th_off, alpha, n_sub, q_b, q_0, q_1,
                 t0, dt, refr, out_t, out_x, out_y, out_p, n):
    """Events of one frame step; returns the new event count ``n`` of the out buffers.

    The raw log intensity goes linearly from ``raw0`` to ``raw1``. With ``alpha < 1`` the
    photoreceptor output ``lp`` is a first-order low-pass of it, integrated over ``n_sub``
    sub-steps and linear within each; with ``alpha == 1`` it is the raw signal itself and ``lp``
    is not used; ``q_b, q_0, q_1`` are the filter's closed form over the whole step (see
    :func:`_lowpass_step`). ``lo``/``hi`` cache ``mem - th_off`` / ``mem + th_on``. At most
    ``dt / refr + 1`` events per pixel are written.
    """
    height, width = raw1.shape
    h = dt / n_sub
    direct = alpha == 1.0
    for y in range(height):
        for x in range(width):
            if direct:
                v = raw1[y, x]
                if lo[y, x] < v < hi[y, x]:
                    continue  # the common case: no threshold crossed
                r0 = np.float64(raw0[y, x])
                dr = (np.float64(v) - r0) / n_sub
                b = r0
            else:
                r0 = np.float64(raw0[y, x])
                r1 = np.float64(raw1[y, x])
                b = np.float64(lp[y, x])
                low, high = lo[y, x], hi[y, x]
                if low < r0 < high and low < r1 < high and low < b < high:
                    # the filter output is a running convex mix of values inside the band
                    lp[y, x] = q_b * b + q_0 * r0 + q_1 * r1
                    continue
                dr = (r1 - r0) / n_sub
            m = mem[y, x]
            on = np.float64(th_on[y, x])
            off = np.float64(th_off[y, x])
            lt = last_t[y, x]
            fired = False
            for j in range(n_sub):
                a = b
                b = a + alpha * (r0 + dr * (j + 1) - a)
                d = b - a
                if b - m >= on and d > 0.0:
                    th = on
                elif m - b >= off and d < 0.0:
                    th = -off
                else:
                    continue
                fired = True
                ts = t0 + h * j
                inv = h / d
                level = m + th
                # (level - b) * th <= 0: the level lies between the start and b
                while (level - b) * th <= 0.0:
                    # clamped: float rounding must not move an event out of its step
                    te = min(max(ts + (level - a) * inv, ts), ts + h)
                    if te >= lt + refr:
                        out_t[n] = np.int64(te)
                        out_x[n] = x
                        out_y[n] = y
                        out_p[n] = 1 if th > 0 else 0
                        n += 1
                        lt = te
                    level += th
                m = level - th
            if not direct:
                lp[y, x] = b
            if fired:
                mem[y, x] = m
                lo[y, x] = m - off
                hi[y, x] = m + on
                last_t[y, x] = lt
    return n


def _lowpass_step(alpha: float, n_sub: int) -> tuple[float, float, float]:
    """``(q_b, q_0, q_1)`` with ``b_n = q_b b_0 + q_0 r_0 + q_1 r_1`` after the ``n_sub``
    sub-steps ``b_{j+1} = b_j + alpha (r_0 + (r_1 - r_0) (j + 1) / n_sub - b_j)`` of the
    kernel: the quiet pixels' filter update in one expression instead of a loop."""
    q = 1.0 - alpha
    ramp = 0.0  # the weight of (r_1 - r_0) / n_sub
    for j in range(n_sub):
        ramp = q * ramp + alpha * (j + 1)
    return q ** n_sub, 1.0 - q ** n_sub - ramp / n_sub, ramp / n_sub


@nb.njit(cache=True, nogil=True)
def _time_order(t, t_lo, span):
    """Stable counting sort of timestamps in ``[t_lo, t_lo + span]``: the permutation."""
    counts = np.zeros(span + 2, np.int64)
    for i in range(t.size):
        counts[t[i] - t_lo + 1] += 1
    for k in range(1, span + 2):
        counts[k] += counts[k - 1]
    order = np.empty(t.size, np.int64)
    for i in range(t.size):
        k = t[i] - t_lo
        order[counts[k]] = i
        counts[k] += 1
    return order


class DvsSimulator:
    """Streams events from successive log-intensity frames; state carries across steps.

    Call :meth:`step` for each new frame, :meth:`take` to collect the events so far (noise
    added, time-sorted). All randomness comes from ``rng``, so a run is reproducible.
    """

    def __init__(self, params: DvsParams, first_frame: np.ndarray, t0_us: float,
                 rng: np.random.Generator, camera: str = ""):
        self.params, self.rng, self.camera = params, rng, camera
        height, width = first_frame.shape
        self.sensor_size = (width, height)
        spread = params.threshold_spread
        self.th_on = (params.threshold_on * (1 + spread * rng.standard_normal((height, width)))
                      ).clip(0.05).astype(np.float32)
        self.th_off = (params.threshold_off * (1 + spread * rng.standard_normal((height, width)))
                       ).clip(0.05).astype(np.float32)
        self.lp = first_frame.astype(np.float32).copy()
        self.raw = self.lp
        # memories start anywhere between the thresholds, as after an arbitrary past
        r = rng.uniform(-0.9, 0.9, (height, width)).astype(np.float32)
        self.mem = self.lp + r.astype(np.float64) * np.where(r > 0, self.th_off, self.th_on)
        self.lo = (self.mem - self.th_off).astype(np.float32)
        self.hi = (self.mem + self.th_on).astype(np.float32)
        self.last_t = np.full((height, width), -1e18)
        self.ba_rate = (params.background_hz * rng.lognormal(-0.125, 0.5, height * width))
        hot = rng.choice(height * width, size=params.hot_pixels, replace=False)
        self.ba_rate[hot] += params.hot_pixel_hz * rng.uniform(0.5, 1.5, params.hot_pixels)
        self.ba_cum = np.cumsum(self.ba_rate)
        self.t_us = float(t0_us)
        self._t_taken = float(t0_us)
        self._cap = 0
        self._buf_t = np.empty(0, np.int64)
        self._n = 0

    def reset(self, frame: np.ndarray) -> None:
        """Reset every pixel's memory (and filter) to ``frame``, as a sensor reset does."""
        self.lp = frame.astype(np.float32).copy()
        self.raw = self.lp
        self.mem = self.lp.astype(np.float64)
        self.lo = (self.mem - self.th_off).astype(np.float32)
        self.hi = (self.mem + self.th_on).astype(np.float32)

    def _reserve(self, extra: int) -> None:
        if self._n + extra <= self._cap:
            return
        cap = max(2 * self._cap, self._n + extra, 1 << 20)
        for name, dtype in (("_buf_t", np.int64), ("_buf_x", np.int16), ("_buf_y", np.int16),
                            ("_buf_p", np.uint8)):
            new = np.empty(cap, dtype)
            if self._cap:
                new[:self._n] = getattr(self, name)[:self._n]
            setattr(self, name, new)
        self._cap = cap

    def step(self, frame: np.ndarray, t1_us: float) -> None:
        """Advance to ``t1_us`` where the log intensity is ``frame`` (float32, H x W).

        ``frame`` is kept until the next call, which interpolates from it: do not overwrite it
        before then (render into two buffers in turn).
        """
        dt = t1_us - self.t_us
        height, width = frame.shape
        per_px = int(dt / max(self.params.refractory_us, 1.0)) + 2
        self._reserve(height * width * per_px)
        tau = self.params.lowpass_tau_us
        # without a low-pass the interpolation is exact in one step; with it, sub-steps
        # of at most LOWPASS_SUBSTEP_US
        n_sub = 1 if tau <= 0 else max(int(np.ceil(dt / LOWPASS_SUBSTEP_US)), 1)
        alpha = 1.0 if tau <= 0 else 1.0 - np.exp(-dt / n_sub / tau)
        self._n = _step_kernel(self.raw, frame, self.lp, self.mem, self.lo, self.hi,
                               self.last_t, self.th_on, self.th_off, alpha, n_sub,
                               *_lowpass_step(alpha, n_sub), self.t_us, dt,
                               self.params.refractory_us, self._buf_t, self._buf_x, self._buf_y,
                               self._buf_p, self._n)
        self.raw = frame  # kept, not copied: the caller renders the next frame elsewhere
        self.t_us = float(t1_us)

    def take(self) -> Events:
        """Events since the last call, noise included, sorted by time (stable)."""
        t_lo, t_hi = int(np.ceil(self._t_taken)), int(np.ceil(self.t_us))
        expected = self.ba_cum[-1] * (t_hi - t_lo) * 1e-6
        k = int(self.rng.poisson(expected)) if t_hi > t_lo else 0
        pix = np.searchsorted(self.ba_cum, self.rng.random(k) * self.ba_cum[-1], side="right")
        pix = np.minimum(pix, self.ba_cum.size - 1)
        width = self.sensor_size[0]
        noise_t = self.rng.integers(t_lo, max(t_hi, t_lo + 1), k)
        n = self._n
        t = np.concatenate([self._buf_t[:n], noise_t])
        x = np.concatenate([self._buf_x[:n], (pix % width).astype(np.int16)])
        y = np.concatenate([self._buf_y[:n], (pix // width).astype(np.int16)])
        p = np.concatenate([self._buf_p[:n], (self.rng.random(k) < 0.5).astype(np.uint8)])
        self._n = 0
        self._t_taken = self.t_us
        if t.size:
            lo = int(t.min())
            order = _time_order(t, lo, int(t.max()) - lo)
            t, x, y, p = t[order], x[order], y[order], p[order]
        return Events(t, x, y, p, self.sensor_size, self.camera)
