"""Where the robot's named parts live in a compiled model (ids and addresses, looked up once).

The names are the MJCF's (:func:`sim_bridge.plant.mjcf.robot_xml`); every plant module reads
the model through one :class:`RobotIndex` instead of repeating ``mj_name2id`` calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

#: The robot's joints, in the order of :attr:`RobotIndex.qadr` / :attr:`RobotIndex.vadr`.
JOINTS = ("root", "steer", "front_spin", "rear_spin")


@dataclass(frozen=True)
class RobotIndex:
    """Ids of the robot's bodies, geoms, actuators, sensors and its joints' addresses.

    Attributes:
        frame, front_body, rear_body: body ids of ``frame``, ``front_wheel``, ``rear_wheel``.
        front_geom, rear_geom: geom ids of the tyres ``front_tire``, ``rear_tire``.
        qadr, vadr: joint name -> first index in ``qpos`` / ``qvel`` (keys :data:`JOINTS`).
        act_steer, act_rear: actuator ids of ``steer`` (intvelocity, or a motor) and ``rear_drive``.
        steer_act_adr: index of the steering servo's setpoint in ``act``; -1 when the steer
            actuator has no activation (``SimOptions(actuation="motor")``: no setpoint in MuJoCo).
        rear_pair: id of the explicit rear tyre-floor pair ``rear_floor``.
        touch_adr: ``sensordata`` index of ``rear_touch`` (N_r, newtons).
        imu_site: site id of ``imu`` (on the frame body).
        gyro_adr, accel_adr, quat_adr: ``sensordata`` indices of ``imu_gyro`` (3),
            ``imu_accel`` (3) and ``imu_quat`` (4).
    """

    frame: int
    front_body: int
    rear_body: int
    front_geom: int
    rear_geom: int
    qadr: dict[str, int]
    vadr: dict[str, int]
    act_steer: int
    act_rear: int
    steer_act_adr: int
    rear_pair: int
    touch_adr: int
    imu_site: int
    gyro_adr: int
    accel_adr: int
    quat_adr: int

    @classmethod
    def of(cls, model: mujoco.MjModel) -> RobotIndex:
        """Look everything up in ``model``.

        Raises:
            KeyError: a name the plant relies on is missing from the model.
        """
        obj = mujoco.mjtObj

        def find(kind: mujoco.mjtObj, name: str) -> int:
            index = mujoco.mj_name2id(model, kind, name)
            if index < 0:
                raise KeyError(f"the model has no {kind.name[6:].lower()} named {name!r}")
            return int(index)

        def sensor(name: str) -> int:
            return int(model.sensor_adr[find(obj.mjOBJ_SENSOR, name)])

        joints = {j: find(obj.mjOBJ_JOINT, j) for j in JOINTS}
        act_steer = find(obj.mjOBJ_ACTUATOR, "steer")
        return cls(
            frame=find(obj.mjOBJ_BODY, "frame"),
            front_body=find(obj.mjOBJ_BODY, "front_wheel"),
            rear_body=find(obj.mjOBJ_BODY, "rear_wheel"),
            front_geom=find(obj.mjOBJ_GEOM, "front_tire"),
            rear_geom=find(obj.mjOBJ_GEOM, "rear_tire"),
            qadr={j: int(model.jnt_qposadr[i]) for j, i in joints.items()},
            vadr={j: int(model.jnt_dofadr[i]) for j, i in joints.items()},
            act_steer=act_steer,
            act_rear=find(obj.mjOBJ_ACTUATOR, "rear_drive"),
            steer_act_adr=int(model.actuator_actadr[act_steer]),
            rear_pair=find(obj.mjOBJ_PAIR, "rear_floor"),
            touch_adr=sensor("rear_touch"),
            imu_site=find(obj.mjOBJ_SITE, "imu"),
            gyro_adr=sensor("imu_gyro"),
            accel_adr=sensor("imu_accel"),
            quat_adr=sensor("imu_quat"),
        )
