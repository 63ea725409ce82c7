"""Seed lists written as text: ``"0-99"``, ``"3"`` or ``"1,5,9-12"`` (the CLI's ``--seeds``
and an experiment file's ``seeds = "A-B"``), and the random streams of a seed.

Randomness: each (trajectory, seed, stream) gets its own Generator from
``SeedSequence(entropy=seed, spawn_key=(h(trajectory id), h(stream names)...))`` with ``h``
a stable 32-bit hash (:func:`rng_for`; here, not in ``pipeline.generate``, so that a fusion
worker does not import the truth simulation: 0.8 s of its start).
"""

import hashlib

import numpy as np

from uavfusion.frames import UavfusionError


def stable_hash32(text):
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little")


def rng_for(traj_id, seed, *stream):
    """The Generator of one stream: ``rng_for(traj, seed, "imu")``, ``(..., "imu", "loss")``."""
    key = (stable_hash32(traj_id), *(stable_hash32(s) for s in stream))
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=key))


def parse_seeds(text):
    """``"0-99"``, ``"3"`` or ``"1,5,9-12"`` to a sorted list of non-negative seeds."""
    seeds = set()
    try:
        for part in str(text).split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                a, b = int(a), int(b)
                if b < a:
                    raise ValueError
                seeds.update(range(a, b + 1))
            else:
                seeds.add(int(part))
    except ValueError:
        raise UavfusionError(f"--seeds `{text}`: expected N, A-B or a comma list such as "
                             "0-9,20") from None
    if any(s < 0 or s >= 2**32 for s in seeds):
        raise UavfusionError(f"--seeds `{text}`: seeds must be in 0..4294967295")
    return sorted(seeds)
