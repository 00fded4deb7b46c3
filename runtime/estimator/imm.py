"""Our adaptive estimator: an IMM of a quiet and a manoeuvring constant-velocity model.

Crosswind makes the target's acceleration switch between near zero (calm flight) and large (gusts).
A single filter must pick one process noise, trading lag in gusts against noise in calm flight; the
Interacting Multiple Model estimator (Blom & Bar-Shalom, 1988) runs both and weighs them by how
well each explains the recent detections. Both models are the same transition model
(runtime.estimator.motion, by default `RelativeCv`: the paper's Eq. 5 with the relative velocity as
a state) with two process noises. Switching is a Markov chain whose per-frame probabilities come
from a mean sojourn time in seconds, so irregular frame intervals are handled. Outliers are gated
on the combined estimate, as in `GatedEkf`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import Field

from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.estimator.kalman import (
    GatedFilter,
    GateParams,
    Updates,
    initial_state,
    innovations,
    update_from_innovations,
)
from runtime.estimator.motion import GlobalCv, MotionModel, RelativeCv
from runtime.estimator.observation import Linearisation, SensorNoise
from runtime.geometry import TurntableMount


class ImmParams(GateParams):
    frame: Literal["relative", "global", "global_turn"] = Field(
        "global_turn", description="transition model: RelativeCv, GlobalCv, GlobalCv turning with the gyro"
    )
    quiet_accel_psd: float = Field(0.003, gt=0, description="quiet model's acceleration PSD, m^2/s^3")
    manoeuvre_accel_psd: float = Field(0.1, gt=0, description="manoeuvring model's PSD, m^2/s^3")
    sojourn_s: float = Field(3.0, gt=0, description="mean time spent in a mode before switching, s")
    gate_on: Literal["combined", "any_model"] = Field(
        "combined",
        description="the gate's innovation: the combined estimate's, or the most permissive of the"
        " combined and the models' (a detection any model explains is kept)",
    )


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
        # Both models GlobalCv (frames "global", "global_turn"): they share F, so the two predictions
        # run as one batched product; RelativeCv's F depends on the state and predicts per model.
        self._shared_f = all(isinstance(m, GlobalCv) for m in self.models)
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
        # sum_i mu_i (P_i + d_i d_i^T), as one product over the flattened covariances
        spread = (self.p + d[:, :, None] * d[:, None, :]).reshape(2, -1)
        return x, (self.mu @ spread).reshape(self.p.shape[1:])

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
        self.s, self.p = np.array([s0, s0]), np.array([p0, p0])
        self.mu = np.array([0.5, 0.5])
        self.t, self._odom, self._rejected_in_row = frame.t, odom, 0
        return self._out(frame.t, "init")

    def _predict(self, dt: float, odom: Odometry) -> None:
        assert self.s is not None
        # The Markov chain in floats (2x2): trans = [[stay, move], [move, stay]], c = mu @ trans.
        stay = math.exp(-dt / self.params.sojourn_s)
        move = 1.0 - stay
        mu0, mu1 = float(self.mu[0]), float(self.mu[1])
        c0, c1 = mu0 * stay + mu1 * move, mu0 * move + mu1 * stay
        d0, d1 = max(c0, 1e-300), max(c1, 1e-300)
        # w[i, j] = P(was i | now j)
        w = np.array([[stay * mu0 / d0, move * mu0 / d1], [move * mu1 / d0, stay * mu1 / d1]])
        # Mixing for both models at once: s_mix[j] = sum_i w[i, j] s[i], d[j, i] = s[i] - s_mix[j].
        s_mix = w.T @ self.s
        d = self.s[None, :, :] - s_mix[:, None, :]
        spread = (self.p[None] + d[..., :, None] * d[..., None, :]).reshape(2, 2, -1)  # (j, i, 16)
        p_mix = (w.T[:, None, :] @ spread).reshape(self.p.shape)  # sum_i w[i, j] spread[j, i]
        if self._shared_f:
            f = self.models[0].transition(dt, odom)  # type: ignore[attr-defined]
            q = np.array([m.process_noise(dt) for m in self.models])  # type: ignore[attr-defined]
            self.s, self.p = s_mix @ f.T, f @ p_mix @ f.T + q
        else:
            preds = [m.predict(s_mix[j], p_mix[j], dt, odom) for j, m in enumerate(self.models)]
            self.s, self.p = np.array([sp[0] for sp in preds]), np.array([sp[1] for sp in preds])
        self.mu = np.array([c0, c1])

    def _gate(self, z: np.ndarray, odom: Odometry) -> tuple[float, Callable[[], None]]:
        # Gated on the combined estimate; both models are updated only if it passes. The
        # innovations of the combined state and of both models come from one batched call (they
        # share the frame's linearisation); the models' are used only if the gate passes.
        assert self.s is not None
        x, p = self._combined()
        lin = Linearisation.at(odom.pose, self.mount)
        s3, p3 = np.concatenate((x[None], self.s)), np.concatenate((p[None], self.p))
        nu, s_cov, mrm = innovations(s3, p3, z, lin, self.noise.r)
        nis = _nis(nu[0].tolist(), s_cov[0].tolist())
        if self.params.gate_on == "any_model":
            # After a long calm the quiet model carries the combined estimate and its gate is
            # tight; at the onset of a manoeuvre (a hovering drone setting off) it rejected the
            # detections the manoeuvring model was made for, and the estimate fell 0.4 m behind.
            for nu_m, s_m in zip(nu[1:].tolist(), s_cov[1:].tolist(), strict=True):
                nis = min(nis, _nis(nu_m, s_m))
        s_models, p_models = self.s, self.p
        return nis, lambda: self._update(
            update_from_innovations(s_models, p_models, nu[1:], s_cov[1:], mrm[1:], lin)
        )

    def _update(self, ups: Updates) -> None:
        self.s, self.p = ups.s, ups.p
        # Bayes on the mode probabilities, in floats (two of them), in the log domain
        log_mu = [
            math.log(max(m, 1e-300)) + ll
            for m, ll in zip(self.mu.tolist(), ups.log_likelihood.tolist(), strict=True)
        ]
        top = max(log_mu)
        mu0, mu1 = math.exp(log_mu[0] - top), math.exp(log_mu[1] - top)
        self.mu = np.array([mu0 / (mu0 + mu1), mu1 / (mu0 + mu1)])


def _nis(nu: list[float], s: list[list[float]]) -> float:
    """nu^T S^-1 nu for a 2-vector and a 2x2 S, written out (np.linalg.solve's wrapper costs more)."""
    (n0, n1), ((a, b), (c, d)) = nu, s
    return (n0 * (d * n0 - b * n1) + n1 * (a * n1 - c * n0)) / (a * d - b * c)
