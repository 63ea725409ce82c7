"""Reference frames, attitude math, the Earth model and units: written down once.

Frames
------
``n``  local NED (north, east, down).  Positions ``pos_n/e/d`` are expressed in the
       tangent plane at the trajectory origin; velocities ``v_n`` in the local-level NED
       frame at the vehicle (identical on a flat Earth).
``b``  body: x forward, y right, z down (FRD).
``e``  ECEF (WGS84).  Geodetic latitude/longitude/height on the WGS84 ellipsoid.
``i``  inertial; ``omega_ib_b`` is what an ideal gyro measures.

Names
-----
A vector is ``<quantity>_<frame>`` (``v_n``, ``f_b``, ``omega_ib_b``).  A rotation is
``C_nb`` (DCM) or ``q_nb`` (quaternion) and rotates body vectors into ``n``:
``v_n = C_nb @ v_b``; adjacent letters cancel.

Quaternions are Hamilton, scalar-last ``[x, y, z, w]``, as scipy's ``Rotation`` and Rerun
take them.  Euler angles are the aerospace ZYX sequence (yaw, pitch, roll), so that
``C_nb = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

Units
-----
SI and radians everywhere inside.  Non-SI values appear only at the edges (configs, CLI,
tables meant for people) with a suffix: ``lat_deg``, ``gyro_bias_dph``, ``arw_dpsh``
(deg/sqrt(h)).  Noise densities are one-sided root PSDs: a white noise of density ``N``
sampled at ``dt`` has standard deviation ``N / sqrt(dt)``.

This package imports nothing else of uavfusion; it is the root layer, so it also holds the
project's exception type (:mod:`.errors`) and the TOML config helper (:mod:`.config`).
"""

from uavfusion.frames.errors import UavfusionError

__all__ = ["UavfusionError"]
