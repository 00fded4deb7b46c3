"""Our adaptive estimator: an IMM of a quiet and a manoeuvring constant-velocity model.

Crosswind makes the target's acceleration switch between near zero (calm flight) and large (gusts).
A single filter must pick one process noise, trading lag in gusts against noise in calm flight; the
Interacting Multiple Model estimator (Blom & Bar-Shalom, 1988) runs both and weighs them by how
well each explains the recent detections. Both models are the same transition model
(tests.legacy_fastcore.motion, by default `RelativeCv`: the paper's Eq. 5 with the relative velocity as
a state) with two process noises. Switching is a Markov chain whose per-frame probabilities come
from a mean sojourn time in seconds, so irregular frame intervals are handled. Outliers are gated
on the combined estimate, as in `GatedEkf`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import Field

from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.geometry import TurntableMount
from tests.legacy_fastcore.kalman import GatedFilter, GateParams, initial_state, innovation, update
from tests.legacy_fastcore.motion import GlobalCv, MotionModel, RelativeCv
from tests.legacy_fastcore.observation import SensorNoise


class ImmParams(GateParams):
    frame: Literal["relative", "global", "global_turn"] = Field(
        "global_turn", description="transition model: RelativeCv, GlobalCv, GlobalCv turning with the gyro"
    )
    quiet_accel_psd: float = Field(0.003, gt=0, description="quiet model's acceleration PSD, m^2/s^3")
    manoeuvre_accel_psd: float = Field(0.1, gt=0, description="manoeuvring model's PSD, m^2/s^3")
    sojourn_s: float = Field(3.0, gt=0, description="mean time spent in a mode before switching, s")


class Imm(GatedFilter):
    Params = ImmParams

    def __init__(self, params: ImmParams, mount: TurntableMount, noise: SensorNoise) -> None:
        self.params, self.mount, self.noise = params, mount, noise
        self.models: list[MotionModel] = [
            RelativeCv(q, mount, noise.speed_std_mps, noise.yaw_rate_std_rad)
            if params.frame == "relative"
            else GlobalCv(q, follow_turn=params.frame == "global_turn")
            for q in (params.quiet_accel_psd, params.manoeuvre_accel_psd)
        ]
        self.rejected_total = 0
        self.reset()

    def reset(self) -> None:
        self.s = None  # (2, 4) when set: one state per model
        self.p = np.zeros((2, 4, 4))
        self.mu = np.array([0.5, 0.5])
        self.t = 0.0
        self._odom = None
        self._rejected_in_row = 0

    def _combined(self) -> tuple[np.ndarray, np.ndarray]:
        assert self.s is not None
        x = self.mu @ self.s
        d = self.s - x
        return x, np.einsum("i,ijk->jk", self.mu, self.p + np.einsum("ij,ik->ijk", d, d))

    def _out(self, t: float, status: str, nis: float = float("nan")) -> Estimate:
        assert self._odom is not None
        x, p = self._combined()
        return Estimate(
            t,
            x[:2].copy(),
            p[:2, :2].copy(),
            velocity=self.models[0].absolute_velocity(x, self._odom),
            status=status,
            extras={
                "nis": nis,
                "mu_manoeuvre": float(self.mu[1]),
                "rejected_total": float(self.rejected_total),
            },
        )

    def _initialise(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        s0, p0 = initial_state(frame, odom, self.mount, self.noise, self.params.initial_speed_std)
        self.s, self.p = np.stack([s0, s0]), np.stack([p0, p0])
        self.mu = np.array([0.5, 0.5])
        self.t, self._odom, self._rejected_in_row = frame.t, odom, 0
        return self._out(frame.t, "init")

    def _predict(self, dt: float, odom: Odometry) -> None:
        assert self.s is not None
        stay = np.exp(-dt / self.params.sojourn_s)
        trans = np.array([[stay, 1.0 - stay], [1.0 - stay, stay]])
        c = self.mu @ trans
        w = trans * self.mu[:, None] / np.maximum(c[None, :], 1e-300)  # w[i, j] = P(was i | now j)
        s_new = np.empty_like(self.s)
        p_new = np.empty_like(self.p)
        for j, model in enumerate(self.models):
            s_mix = w[:, j] @ self.s
            d = self.s - s_mix
            p_mix = np.einsum("i,ijk->jk", w[:, j], self.p + np.einsum("ij,ik->ijk", d, d))
            s_new[j], p_new[j] = model.predict(s_mix, p_mix, dt, odom)
        self.s, self.p, self.mu = s_new, p_new, c

    def _gate(self, z: np.ndarray, odom: Odometry) -> tuple[float, Callable[[], None]]:
        # Gated on the combined estimate; both models are updated only if it passes.
        x, p = self._combined()
        nu, s_cov, _, _ = innovation(x, p, z, odom, self.mount, self.noise)
        nis = float(nu @ np.linalg.solve(s_cov, nu))
        return nis, lambda: self._update(z, odom)

    def _update(self, z: np.ndarray, odom: Odometry) -> None:
        assert self.s is not None
        ups = [update(self.s[j], self.p[j], z, odom, self.mount, self.noise) for j in range(2)]
        self.s = np.stack([u.s for u in ups])
        self.p = np.stack([u.p for u in ups])
        log_mu = np.log(np.maximum(self.mu, 1e-300)) + np.array([u.log_likelihood for u in ups])
        mu = np.exp(log_mu - log_mu.max())
        self.mu = mu / mu.sum()
