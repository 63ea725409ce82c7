import numpy as np

G = 9.80665


def static_truth(duration_s, rate_hz, *, gyr=(0.0, 0.0, 0.0)):
    """A level, north-facing, motionless truth table (ideal IMU: f = (0, 0, -g))."""
    n = int(round(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    z, one = np.zeros(n), np.ones(n)
    cols = {"t": t, "pos_n": z, "pos_e": z, "pos_d": z, "vel_n": z, "vel_e": z, "vel_d": z,
            "q_x": z, "q_y": z, "q_z": z, "q_w": one, "roll": z, "pitch": z, "yaw": z,
            "acc_x": z, "acc_y": z, "acc_z": -G * one,
            "gyr_x": gyr[0] * one, "gyr_y": gyr[1] * one, "gyr_z": gyr[2] * one,
            "lat": 40.4 * one, "lon": -3.6 * one, "alt": 600.0 * one}
    return cols


def rng(seed=0):
    return np.random.default_rng(seed)


def errors(meas, truth, prefix):
    return np.column_stack([meas[f"{prefix}_{a}"] - truth[f"{prefix}_{a}"] for a in "xyz"])


def autocorr(x, lag):
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))
