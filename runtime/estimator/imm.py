"""Our adaptive estimator: an IMM of a quiet and a manoeuvring constant-velocity model.

Crosswind makes the target's acceleration switch between near zero (calm flight) and large (gusts).
A single filter must pick one process noise, trading lag in gusts against noise in calm flight; the
Interacting Multiple Model estimator (Blom & Bar-Shalom, 1988) runs both and weighs them by how
well each explains the recent detections. Both models are the same transition model
(runtime.estimator.motion: by default `GlobalCv` with its velocity turning with the gyro;
`frame = "relative"` is `RelativeCv`, the paper's Eq. 5 with the relative velocity as a state)
with two process noises. Switching is a continuous-time Markov chain, a mode's mean holding time
`sojourn_s` in seconds; its transition probabilities over each frame's interval are exact
(imm_kernel._mix), so irregular frame intervals and long gaps are handled. Outliers are gated on the
combined estimate, as in `GatedEkf` (`gate_on = "any_model"`: on the most permissive of it and the
two models'). `robust_dof` (off by default) gives the detection noise a Student-t tail in the
models' updates: a detection that passes the gate several sigma off moves the state by less than
its Gaussian gain (docs/estimators.md "A heavy-tailed detection noise").

The per-frame arithmetic is compiled (runtime.estimator.imm_kernel): one kernel call a frame for
the GlobalCv frames the pipelines run; the `relative` frame mixes in a kernel, predicts its models
in numpy (RelativeCv's F depends on the state) and gates in the same kernel.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import Field

from runtime.estimator import imm_kernel as ker
from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.estimator.kalman import GatedFilter, GateParams, initial_state
from runtime.estimator.motion import GlobalCv, MotionModel, RelativeCv
from runtime.estimator.observation import SensorNoise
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
    robust_dof: float = Field(
        0.0,
        ge=0,
        description="degrees of freedom of a Student-t detection noise in the models' updates (a"
        " detection at NIS n > 2 is taken with R scaled by (dof + n) / (dof + 2)); the mode"
        " probabilities keep the Gaussian likelihood; 0: Gaussian",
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
        # Both models GlobalCv (frames "global", "global_turn"): they share F and the kernel predicts
        # them; RelativeCv's F depends on the state and predicts per model, in numpy.
        self._shared_f = all(isinstance(m, GlobalCv) for m in self.models)
        buf = np.zeros(ker.BUF_SIZE)
        buf[ker.CFG_Q_QUIET], buf[ker.CFG_Q_MANOEUVRE] = params.quiet_accel_psd, params.manoeuvre_accel_psd
        buf[ker.CFG_SOJOURN], buf[ker.CFG_FOLLOW_TURN] = params.sojourn_s, params.frame == "global_turn"
        buf[ker.CFG_MOUNT_X], buf[ker.CFG_MOUNT_Y], buf[ker.CFG_MOUNT_YAW] = mount.x, mount.y, mount.yaw
        buf[ker.CFG_ANY_MODEL] = params.gate_on == "any_model"
        buf[ker.CFG_ROBUST_DOF] = params.robust_dof
        buf[ker.R : ker.R + 25] = noise.r.ravel()
        self._buf = buf
        self._slots = (ker.slot(buf, 0), ker.slot(buf, 1))  # views: s, p, mu, x, pc
        # What _out copies, as views made once: position, its covariance, velocity, mu
        self._out_views = tuple((x[:2], pc[:2, :2], x[2:], mu) for _, _, mu, x, pc in self._slots)
        self._update_code = ker.OK  # imm_step's code for the update being gated
        self.rejected_total = self.reanchored_total = 0
        self._load_kernels()
        self.reset()

    def _load_kernels(self) -> None:
        """Compile the kernels, or load them from numba's cache, now rather than on the first frame:
        one call on a scratch buffer, with the real calls' argument types."""
        scratch = self._buf.copy()
        ker.imm_step(scratch, 0, 0.1, 0.0, True, 1.0, 0.0, 0.0, 0.0, 0.0)
        if not self._shared_f:
            ker.imm_mix(scratch, 0, 0.1)

    def reset(self) -> None:
        self.s = None  # the current slot's model states (2, 4) when there is a belief
        self._cur = 0
        self._reset_gate()

    def _out(self, t: float, status: str, nis: float = float("nan")) -> Estimate:
        assert self._odom is not None
        position, covariance, velocity, mu = self._out_views[self._cur]
        return Estimate(
            t,
            position.copy(),
            covariance.copy(),
            # GlobalCv's absolute_velocity is the state's velocity part: the view's copy
            velocity=velocity.copy()
            if self._shared_f
            else self.models[0].absolute_velocity(self._slots[self._cur][3], self._odom),
            status=status,
            extras={"nis": nis, "mu_manoeuvre": float(mu[1]), "rejected_total": float(self.rejected_total)},
        )

    def _initialise(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        s0, p0 = initial_state(frame, odom, self.mount, self.noise, self.params.initial_speed_std)
        s, p, mu, _, _ = self._slots[self._cur]
        s[:], p[:], mu[:] = s0, p0, 0.5
        self.s = s
        self.t, self._odom, self._rejected_in_row = frame.t, odom, 0
        self._kernel_step(0.0, 0.0, None, odom)  # the combined estimate
        return self._out(frame.t, "init")

    def _advance(
        self, dt: float, prev: Odometry, z: np.ndarray | None, odom: Odometry
    ) -> tuple[float, Callable[[], None]] | None:
        if dt > 0 and not self._shared_f:
            # Not the pipelines' frames: mixing in the kernel, RelativeCv's predictions in numpy
            ker.imm_mix(self._buf, self._cur, float(dt))
            s, p, _, _, _ = self._slots[self._cur]
            for j, m in enumerate(self.models):
                s[j], p[j] = m.predict(s[j], p[j], dt, prev)
            dt = 0.0  # predicted: the kernel combines and gates
        nis = self._kernel_step(dt, prev.yaw_rate, z, odom)
        return None if z is None else (nis, self._accept_update)

    def _kernel_step(self, dt: float, yaw_rate: float, z: np.ndarray | None, odom: Odometry) -> float:
        """imm_step on the current slot. float() on every scalar: an int would compile anew."""
        pose = odom.pose
        z0, z1 = (0.0, 0.0) if z is None else z.tolist()
        nis, code = ker.imm_step(
            self._buf, self._cur, float(dt), float(yaw_rate), z is not None, float(z0), float(z1),
            float(pose.x), float(pose.y), float(pose.heading),
        )  # fmt: skip
        if code == ker.GATE_ZERO_DIVISION:
            raise _numpy_error(code)
        self._update_code = code
        return nis

    def _accept_update(self) -> None:
        """The gate passed: the kernel's tentative update becomes the belief."""
        if self._update_code != ker.OK:
            raise _numpy_error(self._update_code)
        self._cur ^= 1
        self.s = self._slots[self._cur][0]


def _numpy_error(code: int) -> Exception:
    """What the numpy code raised where imm_step reports `code` (a singular or indefinite innovation
    covariance: Python's float division and math.log raise, the kernel's give inf or NaN)."""
    if code == ker.UPDATE_DOMAIN_ERROR:
        return ValueError("math domain error")  # math.log(det S), det S < 0
    return ZeroDivisionError("float division by zero")  # det S == 0
