"""Fixed column names of the store's tables (DESIGN.md), so any Parquet tool can read them."""

TRUTH = ["t", "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "q_x", "q_y", "q_z", "q_w",
         "roll", "pitch", "yaw", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z",
         "lat", "lon", "alt"]
#: the wind and the air-relative velocity (NED m/s), in every simulated truth written since
#: the wind model (older stores lack them: optional)
WIND = ["wind_n", "wind_e", "wind_d", "vel_air_n", "vel_air_e", "vel_air_d"]
FORCES = ["t", "F_x", "F_y", "F_z", "M_x", "M_y", "M_z"]
SENSORS = {
    # the true error terms (acc_bias_*, gyr_bias_*, err_*, bias) are there where the model
    # has them: simulated generations, not imported logs
    "imu": ["t", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"],
    "gps": ["t", "lat", "lon", "alt", "pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d",
            "eph", "epv"],
    "baro": ["t", "alt"],
    "mag": ["t", "mag_x", "mag_y", "mag_z"],
}


def expected_columns(kind, sensor=None):
    if kind in ("truth", "reference"):
        return ["t"] if kind == "reference" else TRUTH
    if kind == "forces":
        return FORCES
    if kind == "measurements":
        return SENSORS.get(sensor, ["t"])
    return ["t"]
