"""A constant-velocity Kalman filter per 3D feature track: bridges short losses and rejects outliers.

The one motion filter of vhcap: the feature pipeline's 3D half's (:class:`vhcap.stages.parts3d.PartSolver`, which the
offline :class:`vhcap.stages.features.FeatureTracker` and the live server's :class:`vhcap.server.merge.LiveParts`
run, switchable with ``FeatureParams.use_filter``; the paper names a dynamic motion model as future work) and the
fitter's (:class:`vhcap.fitter.fit.Fitter`). They differ only in their :class:`FilterParams`: ``FilterParams()`` for
the first, :meth:`FilterParams.for_fitter` for the fitter.

State per part: position and velocity in world metres (6), white-noise acceleration of standard deviation
``acceleration_sigma`` (m/s^2) as the process noise. Measurements come with their covariance where the caller has one
(:attr:`vhcap.stages.triangulate.Triangulation.covariance`, for one pixel of noise, scaled by ``pixel_sigma`` squared):
a front-pair point is trusted laterally and much less in depth. ``min_sigma_m`` is added to every axis; without a
covariance it is the measurement's whole noise (isotropic: the fitter, which reads points from a recording). A
measurement whose ``confidence`` is below ``min_confidence`` is none.

Each frame and part the filter reports one status (the codes of :mod:`vhcap`):

- :data:`vhcap.MEASURED`: a measurement arrived and passed the gate; the position is the filtered estimate (or the
  measurement, ``smooth=False``);
- :data:`vhcap.PREDICTED`: no measurement (or one rejected by the gate) for at most ``max_bridge_frames`` frames; the
  position is the prediction, flagged so that nobody takes it for a measurement;
- :data:`vhcap.LOST`: longer than that, or never seen; the position is NaN, or with ``hold_when_lost`` the last
  accepted position.

A measurement is an outlier when its squared Mahalanobis distance from the prediction exceeds ``gate_chi2`` (3 degrees
of freedom). After ``max_rejections`` rejections in a row the track restarts at the measurement: the part really moved
(or the filter had drifted), and keeping it locked out would lose it for good. With ``gate_after_gap=False`` only a
measurement that follows a measured frame is gated; one after a gap (or after a rejection) is taken as it comes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vhcap import LOST, MEASURED, PREDICTED


class FilterError(ValueError):
    """Bad filter parameters or inputs."""


@dataclass(frozen=True)
class FilterParams:
    acceleration_sigma: float = 25.0  # m/s^2: hands and feet of a person jumping or waving
    pixel_sigma: float = 0.8  # tracking noise, pixels, scaling the triangulation covariance
    min_sigma_m: float = 0.004  # floor on the measurement's standard deviation per axis
    initial_speed_sigma: float = 2.0  # m/s, velocity uncertainty of a new track
    gate_chi2: float = 16.27  # chi-square, 3 dof, p = 0.001
    max_bridge_frames: int = 5
    max_rejections: int = 2
    #: While bridging, the velocity shrinks by this factor per frame: a part that vanished is more likely to have
    #: stopped (behind the body, against another part) than to fly on.
    bridge_velocity_decay: float = 0.6
    #: Report the filtered position for accepted measurements (True), or the measurement itself (False): the filter
    #: then only gates outliers and bridges gaps, and adds no lag.
    smooth: bool = True
    #: Gate every measurement (True), or only one that follows a measured frame (False): after a gap the prediction
    #: has drifted, and the first measurement is taken rather than refused.
    gate_after_gap: bool = True
    #: A lost track reports NaN (False) or holds its last accepted position (True: a limb keeps its last pose).
    hold_when_lost: bool = False
    #: Measurements whose confidence (:meth:`TrackFilters.step`'s ``confidence``) is below this are none.
    min_confidence: float = 0.0
    #: False: no filter: every measurement is taken as it is (MEASURED), a part without one is LOST.
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in ("acceleration_sigma", "pixel_sigma", "min_sigma_m", "initial_speed_sigma", "gate_chi2"):
            if not getattr(self, name) > 0:
                raise FilterError(f"filter parameter {name} = {getattr(self, name)!r}: must be positive")
        if self.max_bridge_frames < 0 or self.max_rejections < 0:
            raise FilterError("filter parameters max_bridge_frames and max_rejections must be >= 0")
        if not 0.0 <= self.bridge_velocity_decay <= 1.0:
            raise FilterError(f"filter parameter bridge_velocity_decay = {self.bridge_velocity_decay!r}: "
                              "must be in [0, 1]")

    @classmethod
    def for_fitter(cls, **changes) -> FilterParams:
        """The fitter's filter (:class:`vhcap.fitter.fit.FitParams`), with ``changes`` to it. It reads points from a
        recording, without their covariance, and marks the joints of a part not MEASURED invalid, so:

        - an isotropic measurement noise of 12 mm per axis (``min_sigma_m``), for a new track a speed sigma of 1 m/s;
        - a gentler motion model: acceleration sigma 12 m/s^2 (the tracker's 25);
        - prediction for up to 6 frames at full velocity (no decay), then the part's last position held: the limb
          keeps its last pose relative to the torso instead of vanishing;
        - a gate of 6 predicted standard deviations (chi-square 36), applied only while the track has a measurement
          in the last frame: a tracker that jumped to another blob is refused once, and then followed;
        - points of confidence below 0.05 are no measurements.
        """
        fitter = {"acceleration_sigma": 12.0, "min_sigma_m": 0.012, "initial_speed_sigma": 1.0, "gate_chi2": 6.0 ** 2,
                  "max_bridge_frames": 6, "bridge_velocity_decay": 1.0, "gate_after_gap": False,
                  "hold_when_lost": True, "min_confidence": 0.05}
        return cls(**{**fitter, **changes})


class TrackFilters:
    """Constant-velocity Kalman filters for ``n_tracks`` independent 3D tracks at ``fps`` frames per second."""

    def __init__(self, n_tracks: int, fps: float, params: FilterParams | None = None) -> None:
        if not fps > 0:
            raise FilterError(f"fps must be positive, got {fps!r}")
        self.params = params if params is not None else FilterParams()
        self.n = int(n_tracks)
        dt = 1.0 / float(fps)
        self.dt = dt
        self.transition = np.eye(6)
        self.transition[:3, 3:] = dt * np.eye(3)
        q = self.params.acceleration_sigma ** 2
        # Discrete white-noise acceleration: [dt^4/4, dt^3/2; dt^3/2, dt^2] per axis.
        self.process = q * np.block([[dt ** 4 / 4 * np.eye(3), dt ** 3 / 2 * np.eye(3)],
                                     [dt ** 3 / 2 * np.eye(3), dt ** 2 * np.eye(3)]])
        self.state = np.full((self.n, 6), np.nan)
        self.cov = np.tile(np.eye(6), (self.n, 1, 1))
        self.since_measured = np.full(self.n, 10 ** 9, np.int64)
        self.rejections = np.zeros(self.n, np.int64)
        self.last = np.full((self.n, 3), np.nan)  # the last accepted position, for hold_when_lost

    def swap(self, a: int, b: int) -> None:
        """Exchange tracks ``a`` and ``b`` (their measurements had each other's labels)."""
        for array in (self.state, self.cov, self.since_measured, self.rejections, self.last):
            array[[a, b]] = array[[b, a]]

    def predicted(self) -> npt.NDArray[np.float64]:
        """Where each track will be next frame, ndarray of shape (n, 3); NaN for tracks lost or never started."""
        out = (self.state @ self.transition.T)[:, :3]
        out[self.since_measured >= self.params.max_bridge_frames + 1] = np.nan
        return out

    def preview(self, measurements: npt.ArrayLike, covariances: npt.ArrayLike | None = None
                ) -> npt.NDArray[np.float64]:
        """Where each track would be this frame given these measurements (n, 3) and covariances (as :meth:`step`),
        without advancing: the filtered position where a measurement passes the gate, else the prediction (NaN for
        tracks lost or never started). For stages that need a position before the frame's final measurement."""
        p = self.params
        z = np.asarray(measurements, np.float64).reshape(self.n, 3)
        r_unit = (np.full((self.n, 3, 3), np.nan) if covariances is None
                  else np.asarray(covariances, np.float64).reshape(self.n, 3, 3))
        out = self.predicted()
        floor = p.min_sigma_m ** 2 * np.eye(3)
        for k in range(self.n):
            if not (np.isfinite(out[k]).all() and np.isfinite(z[k]).all()):
                continue
            r = (p.pixel_sigma ** 2 * r_unit[k] if np.isfinite(r_unit[k]).all() else np.zeros((3, 3))) + floor
            cov = (self.transition @ self.cov[k] @ self.transition.T + self.process)[:3, :3]
            innovation = z[k] - out[k]
            s = cov + r
            if (float(innovation @ np.linalg.solve(s, innovation)) <= p.gate_chi2
                    or (not p.gate_after_gap and self.since_measured[k] > 0)):
                out[k] = out[k] + cov @ np.linalg.solve(s, innovation)
        return out

    def step(self, measurements: npt.ArrayLike, covariances: npt.ArrayLike | None = None, *,
             trusted: npt.ArrayLike | None = None, confidence: npt.ArrayLike | None = None
             ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int8], npt.NDArray[np.bool_]]:
        """Advance one frame. measurements (n, 3) metres, NaN where there is none; covariances (n, 3, 3) for one pixel
        of noise (NaN or None: isotropic ``min_sigma_m``); ``trusted`` (n,) bool: measurements that pass without the
        gate (the caller has independent evidence for them; the motion model, not the measurement, is wrong);
        ``confidence`` (n,): measurements below ``min_confidence`` (or NaN) are none.

        Returns (positions (n, 3), status (n,) MEASURED/PREDICTED/LOST, accepted (n,) whether the measurement was
        used).
        """
        p = self.params
        z = np.asarray(measurements, np.float64).reshape(self.n, 3)
        if confidence is not None:
            conf = np.nan_to_num(np.asarray(confidence, np.float64).reshape(self.n), nan=0.0)
            z = np.where((conf >= p.min_confidence)[:, None], z, np.nan)
        if covariances is None:
            r_unit = np.full((self.n, 3, 3), np.nan)
        else:
            r_unit = np.asarray(covariances, np.float64).reshape(self.n, 3, 3)
        positions = np.full((self.n, 3), np.nan)
        status = np.full(self.n, LOST, np.int8)
        accepted = np.zeros(self.n, bool)
        floor = p.min_sigma_m ** 2 * np.eye(3)
        trust = np.zeros(self.n, bool) if trusted is None else np.asarray(trusted, bool).reshape(self.n)
        for k in range(self.n):
            has_z = bool(np.isfinite(z[k]).all())
            r = (p.pixel_sigma ** 2 * r_unit[k] if np.isfinite(r_unit[k]).all() else np.zeros((3, 3))) + floor
            started = bool(np.isfinite(self.state[k]).all())
            if started:
                x = self.transition @ self.state[k]
                cov = self.transition @ self.cov[k] @ self.transition.T + self.process
            if has_z and (not p.enabled or not started or self.since_measured[k] > p.max_bridge_frames):
                self._restart(k, z[k], r)
                positions[k], status[k], accepted[k] = z[k], MEASURED, True
                continue
            if not started:
                continue
            if not p.enabled:
                self.since_measured[k] += 1
                continue
            if has_z:
                innovation = z[k] - x[:3]
                s = cov[:3, :3] + r
                d2 = float(innovation @ np.linalg.solve(s, innovation))
                if d2 <= p.gate_chi2 or trust[k] or (not p.gate_after_gap and self.since_measured[k] > 0):
                    gain = cov[:, :3] @ np.linalg.inv(s)
                    x = x + gain @ innovation
                    cov = (np.eye(6) - gain[:, :3] @ np.eye(3, 6)) @ cov
                    self.state[k], self.cov[k] = x, 0.5 * (cov + cov.T)
                    self.since_measured[k], self.rejections[k] = 0, 0
                    positions[k], status[k], accepted[k] = (x[:3] if p.smooth else z[k]), MEASURED, True
                    continue
                self.rejections[k] += 1
                if self.rejections[k] > p.max_rejections:
                    self._restart(k, z[k], r)
                    positions[k], status[k], accepted[k] = z[k], MEASURED, True
                    continue
            x[3:] *= p.bridge_velocity_decay
            self.state[k], self.cov[k] = x, cov
            self.since_measured[k] += 1
            if self.since_measured[k] <= p.max_bridge_frames:
                positions[k], status[k] = x[:3], PREDICTED
        self.last[accepted] = positions[accepted]
        if p.hold_when_lost:
            lost = status == LOST
            positions[lost] = self.last[lost]
        return positions, status, accepted

    def _restart(self, k: int, z: np.ndarray, r: np.ndarray) -> None:
        self.state[k] = np.concatenate([z, np.zeros(3)])
        self.cov[k] = np.block([[r, np.zeros((3, 3))],
                                [np.zeros((3, 3)), self.params.initial_speed_sigma ** 2 * np.eye(3)]])
        self.since_measured[k] = 0
        self.rejections[k] = 0
