"""Ideal IMU and attitude readings of the plant (no noise, no bias, no delay).

The MJCF's site ``imu`` sits on the frame body (at the frame's COM) with MuJoCo's sensors
``imu_gyro`` (site-local angular velocity), ``imu_accel`` (site-local specific force: the
acceleration of the site minus gravity, so +g up at rest) and ``imu_quat``. The site has
the frame body's axes, so the readings convert to the IMU's FRD frame by
:func:`sim_bridge.plant.frames.local_to_frd`.

Which state a reading belongs to. The plant steps with ``mj_step1`` / hook / ``mj_step2``:
``mj_step2`` computes the acceleration-stage sensors (the accelerometer, the touch sensor)
of the state at the *start* of the step and then integrates, so after a step MuJoCo's
``sensordata`` describes the state one physics step old, while positions and velocities
(and the truth) are current. Reading it would put the IMU one step behind the truth and
make its accelerometer lag behind its own gyro after a reset. Instead :class:`ImuReader`
evaluates the *current* state on a scratch MjData: it copies the plant's integration state
(``mjSTATE_INTEGRATION``: time, qpos, qvel, act, ctrl, applied forces, solver warm start),
runs ``mj_step1``, the rear tyre's hook with the plant's current normal load (N of the
last step, as the next physics step will use) and the acceleration stage
(``mj_forwardSkip`` past the velocity stage). The readings are then exactly the sensordata
that the next physics step computes for the current state under the command in effect
(tested bit for bit), and the plant's own MjData is not touched (stepping stays
bit-identical whether or not anyone samples the IMU).

Cost: ~12-17 us per sample (one collision and constraint solve), so the plant never samples
by itself; callers ask once per period (``PlantIO``) or per emulated sensor tick.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim_bridge.plant.floors import Floor
from sim_bridge.plant.frames import local_to_frd_xyz, paper_attitude
from sim_bridge.plant.indices import RobotIndex
from sim_bridge.plant.mjcf import SimOptions
from sim_bridge.plant.tyre import RearTyre
from sttw_stack.core.msgs import AttitudeSample, ImuSample

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


class ImuReader:
    """Ideal IMU readings of one plant's MjData at its current state (see the module docstring).

    Args:
        model, data: the plant's compiled model and MjData (read only).
        index: the model's :class:`~sim_bridge.plant.indices.RobotIndex`.
        tyre: the plant's rear tyre (its ``normal_n`` is the load of the next step's hook).
        floor, options: as the plant's (the scratch tyre hook needs them).

    Raises:
        RuntimeError: if the ``imu`` site is not on the frame body with the frame's axes
            (the FRD conversion assumes it).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        index: RobotIndex,
        tyre: RearTyre,
        floor: Floor,
        options: SimOptions,
    ) -> None:
        site = index.imu_site
        if int(model.site_bodyid[site]) != index.frame or not np.array_equal(
            model.site_quat[site], [1.0, 0.0, 0.0, 0.0]
        ):
            raise RuntimeError("the imu site must be on the frame body with the frame's axes")
        self.model, self.data, self.index, self._tyre = model, data, index, tyre
        self._scratch = mujoco.MjData(model)
        # The scratch's own hook writes its qfrc_applied; it must not write the rear pair's
        # mu into the shared model (that would change the plant's next collision).
        self._scratch_tyre = RearTyre(model, self._scratch, index, floor, options, sets_pair_friction=False)
        self._state = np.empty(mujoco.mj_stateSize(model, _STATE))
        #: the frame is held still (a bring-up stand, :meth:`Plant.mount_on_stand`): whatever
        #: holds it cancels the frame's acceleration, so the readings use qacc = 0 for it.
        self.fixed_frame = False

    def set_floor(self, floor: Floor) -> None:
        """Evaluate on ``floor`` from now on (the plant's active floor changed)."""
        self._scratch_tyre.floor = floor

    def _evaluate(self) -> np.ndarray:
        """Sensordata of the plant's current state (a view into the scratch; see the module docstring)."""
        m, s = self.model, self._scratch
        mujoco.mj_getState(m, self.data, self._state, _STATE)
        mujoco.mj_setState(m, s, self._state, _STATE)
        mujoco.mj_step1(m, s)
        self._scratch_tyre.normal_n = self._tyre.normal_n
        self._scratch_tyre.mu = self._tyre.mu  # what the hook keeps past a finite floor's edge
        self._scratch_tyre.apply()
        mujoco.mj_forwardSkip(m, s, mujoco.mjtStage.mjSTAGE_VEL, 0)
        if self.fixed_frame:
            v = self.index.vadr["root"]
            s.qacc[v : v + 6] = 0.0
            mujoco.mj_rnePostConstraint(m, s)  # body accelerations from the held frame's qacc
            mujoco.mj_sensorAcc(m, s)
        return s.sensordata

    def imu(self, t_ns: int, device_id: int = 1) -> ImuSample:
        """Gyro (rad/s) and specific force (m/s^2) in the IMU's FRD frame at the current state.

        FRD: x forward, y right, z down, fixed to the frame (it rolls with the robot); at
        rest the specific force is (0, 0, -g). ``t_ns`` is both receive and sample time
        (an ideal device on the plant's clock).
        """
        sensors = self._evaluate()
        i, a = self.index.gyro_adr, self.index.accel_adr
        gx, gy, gz = local_to_frd_xyz(*sensors[i : i + 3].tolist())
        ax, ay, az = local_to_frd_xyz(*sensors[a : a + 3].tolist())
        return ImuSample(t_ns, t_ns, device_id, gx, gy, gz, ax, ay, az)

    def attitude(self, t_ns: int, device_id: int = 1) -> AttitudeSample:
        """Roll, pitch, yaw (paper signs, Z-X-Y as the truth) and FRD body rates at the current state.

        The angles are those of :class:`~sttw_stack.core.msgs.GroundTruth` (roll_rad, pitch_rad,
        heading_rad) bit for bit. The rates are body rates, as MAVLink's ATTITUDE reports
        them (rollspeed, pitchspeed, yawspeed): the FRD angular velocity, i.e. the ideal
        gyro, *not* the Euler rates (yaw_rate_rad_s is psidot cos(phi) at zero pitch, not
        the paper's psidot; see :func:`sim_bridge.plant.frames.body_rates_from_euler`).
        A real flight controller reports Z-Y-X angles instead: its pitch is
        asin(cos(phi) sin(theta)), its roll atan2(sin(phi), cos(phi) cos(theta)).
        Positions and velocities only: no scratch evaluation.
        """
        d, index = self.data, self.index
        roll, pitch, yaw = paper_attitude(d.xmat[index.frame].reshape(3, 3))
        root = index.vadr["root"]
        # The free joint's angular velocity is in the frame's local axes = the site's.
        p, q, r = local_to_frd_xyz(*d.qvel[root + 3 : root + 6].tolist())
        return AttitudeSample(t_ns, t_ns, device_id, roll, pitch, yaw, p, q, r)
