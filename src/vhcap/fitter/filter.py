"""The filtered feature track the fitter uses: one constant-velocity Kalman filter per part, causal (it runs live).

Each axis of each part is an independent (position, velocity) filter driven by white acceleration noise of
``accel_sigma`` (m/s^2) and measured with noise ``measurement_sigma`` (m). A part that is lost (NaN, or confidence
below ``min_confidence``) is predicted for up to ``max_predict`` frames (status PREDICTED), then held where it was
last seen (status LOST); the fitter marks the joints that depend on a predicted or lost part invalid. A measurement
farther than ``gate_sigmas`` predicted standard deviations from the prediction is refused as an outlier (a tracker
that jumped to another blob), but only while the track has recent measurements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FRESH, PREDICTED, LOST = 0, 1, 2


@dataclass(frozen=True)
class FilterParams:
    enabled: bool = True  # False: the measurements pass through (a lost part holds its last position)
    measurement_sigma: float = 0.012  # m
    accel_sigma: float = 12.0  # m/s^2
    max_predict: int = 6  # frames
    min_confidence: float = 0.05
    gate_sigmas: float = 6.0


class FeatureFilter:
    """Filters features3d (P, 3) frame by frame; :meth:`update` returns (positions (P, 3), status (P,) int8)."""

    def __init__(self, n_parts: int, fps: float, params: FilterParams | None = None) -> None:
        if not fps > 0:
            raise ValueError(f"feature filter: fps must be positive, got {fps!r}")
        self.params = params or FilterParams()
        self.dt = 1.0 / fps
        self.n = n_parts
        self.x = np.full((n_parts, 2, 3), np.nan)  # position, velocity per axis
        self.p = np.zeros((n_parts, 2, 2))  # shared over the three axes
        self.missed = np.full(n_parts, 10**9)
        self.last = np.full((n_parts, 3), np.nan)

    def update(self, features3d: npt.ArrayLike, confidence3d: npt.ArrayLike | None = None
               ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int8]]:
        z = np.asarray(features3d, np.float64).reshape(self.n, 3)
        conf = np.ones(self.n) if confidence3d is None else np.asarray(confidence3d, np.float64).reshape(self.n)
        seen = np.isfinite(z).all(axis=1) & (np.nan_to_num(conf, nan=0.0) >= self.params.min_confidence)
        out = np.empty((self.n, 3))
        status = np.empty(self.n, np.int8)
        pr = self.params
        dt = self.dt
        f = np.array([[1.0, dt], [0.0, 1.0]])
        q = pr.accel_sigma ** 2 * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        r = pr.measurement_sigma ** 2
        for k in range(self.n):
            started = np.isfinite(self.x[k, 0]).all()
            if started and pr.enabled:
                self.x[k] = f @ self.x[k]
                self.p[k] = f @ self.p[k] @ f.T + q
            if seen[k]:
                if not started or not pr.enabled or self.missed[k] > pr.max_predict:
                    self._reset(k, z[k])
                else:
                    s = self.p[k, 0, 0] + r
                    innovation = z[k] - self.x[k, 0]
                    if np.linalg.norm(innovation) > pr.gate_sigmas * np.sqrt(s) and self.missed[k] == 0:
                        seen[k] = False  # an outlier: treat as not seen this frame
                    else:
                        gain = self.p[k, :, 0] / s
                        self.x[k] += gain[:, None] * innovation[None, :]
                        self.p[k] = self.p[k] - np.outer(gain, self.p[k, 0, :])
            if seen[k]:
                self.missed[k] = 0
                out[k] = self.x[k, 0] if pr.enabled else z[k]
                self.last[k] = out[k]
                status[k] = FRESH
            else:
                self.missed[k] = min(self.missed[k] + 1, 10**9)
                if started and pr.enabled and self.missed[k] <= pr.max_predict:
                    out[k] = self.x[k, 0]
                    status[k] = PREDICTED
                else:
                    out[k] = self.last[k]
                    status[k] = LOST
        return out, status

    def _reset(self, k: int, z: npt.NDArray[np.float64]) -> None:
        self.x[k, 0] = z
        self.x[k, 1] = 0.0
        self.p[k] = np.diag([self.params.measurement_sigma ** 2, 1.0])
