"""The arm in code nobody here wrote, for oracle tests and benchmarks: MuJoCo and Pinocchio.

Both are optional dependencies (``pip install ".[test]"`` or ``".[bench]"``): imported only
when these functions are called.
"""

from __future__ import annotations

import numpy as np


def mujoco_xml(arm, timestep: float = 1e-3, integrator: str = "RK4", actuated: bool = False, imu_mount=None) -> str:
    """MJCF of the 2-link arm: hinges about z, inertia ``I`` about the centre of mass, gravity -y.

    Parameters
    ----------
    arm : TwoLinkArm
        The arm (its ``masses``, ``lengths``, ``com``, ``inertias`` and ``gravity``, SI units).
    timestep : float, optional
        MuJoCo's integration step (s).
    integrator : str, optional
        MuJoCo's integrator (``"RK4"``, ``"Euler"``, ``"implicit"``, ...).
    actuated : bool, optional
        Add one motor per joint (gear 1, unlimited) so that ``ctrl`` is the joint torque (N m).
    imu_mount : sequence of float, optional
        (r1, r2): a site on each link at that distance from its joint (m), with a ``gyro`` and
        an ``accelerometer`` on each (sensordata: gyro 1, accelerometer 1, gyro 2,
        accelerometer 2, three values each, in the site's frame).

    Returns
    -------
    str
        The MJCF document, with contacts disabled.
    """
    (m1, m2), (l1, l2), (lc1, lc2), (i1, i2) = arm.masses, arm.lengths, arm.com, arm.inertias
    motors = ""
    if actuated:
        motors = '<actuator><motor joint="j1" gear="1"/><motor joint="j2" gear="1"/></actuator>'
    site1 = site2 = sensors = ""
    if imu_mount is not None:
        site1 = f'<site name="imu1" pos="{imu_mount[0]} 0 0"/>'
        site2 = f'<site name="imu2" pos="{imu_mount[1]} 0 0"/>'
        sensors = (
            '<sensor><gyro site="imu1"/><accelerometer site="imu1"/>'
            '<gyro site="imu2"/><accelerometer site="imu2"/></sensor>'
        )
    return f"""
    <mujoco>
      <option gravity="0 {-arm.gravity} 0" timestep="{timestep}" integrator="{integrator}">
        <flag contact="disable"/>
      </option>
      <worldbody>
        <body name="link1">
          <joint name="j1" type="hinge" axis="0 0 1"/>
          <inertial pos="{lc1} 0 0" mass="{m1}" diaginertia="{i1} {i1} {i1}"/>
          {site1}
          <body name="link2" pos="{l1} 0 0">
            <joint name="j2" type="hinge" axis="0 0 1"/>
            <inertial pos="{lc2} 0 0" mass="{m2}" diaginertia="{i2} {i2} {i2}"/>
            <site name="tip" pos="{l2} 0 0"/>
            {site2}
          </body>
        </body>
      </worldbody>
      {motors}
      {sensors}
    </mujoco>"""


def mujoco_model(arm, **kwargs):
    """(MjModel, MjData) of the arm.

    Parameters
    ----------
    arm : TwoLinkArm
        The arm.
    **kwargs
        ``timestep``, ``integrator``, ``actuated`` and ``imu_mount`` of :func:`mujoco_xml`.

    Returns
    -------
    tuple of (mujoco.MjModel, mujoco.MjData)
        The compiled model and its data.
    """
    import mujoco

    model = mujoco.MjModel.from_xml_string(mujoco_xml(arm, **kwargs))
    return model, mujoco.MjData(model)


def pinocchio_model(arm):
    """(Model, Data) of the arm in Pinocchio: two revolute-z joints.

    Parameters
    ----------
    arm : TwoLinkArm
        The arm (its ``masses``, ``lengths``, ``com``, ``inertias`` and ``gravity``, SI units);
        gravity along -y.

    Returns
    -------
    tuple of (pinocchio.Model, pinocchio.Data)
        The model and its data.
    """
    import pinocchio as pin

    (m1, m2), (l1, _), (lc1, lc2), (i1, i2) = arm.masses, arm.lengths, arm.com, arm.inertias
    model = pin.Model()
    model.gravity.linear = np.array([0.0, -arm.gravity, 0.0])
    j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "j1")
    model.appendBodyToJoint(j1, pin.Inertia(m1, np.array([lc1, 0, 0]), np.eye(3) * i1), pin.SE3.Identity())
    j2 = model.addJoint(j1, pin.JointModelRZ(), pin.SE3(np.eye(3), np.array([l1, 0, 0])), "j2")
    model.appendBodyToJoint(j2, pin.Inertia(m2, np.array([lc2, 0, 0]), np.eye(3) * i2), pin.SE3.Identity())
    return model, model.createData()
