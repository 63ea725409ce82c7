"""Seed lists written as text: ``"0-99"``, ``"3"`` or ``"1,5,9-12"`` (the CLI's ``--seeds``
and an experiment file's ``seeds = "A-B"``)."""

from uavfusion.frames import UavfusionError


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
