"""TOML configs as frozen keyword-only dataclasses, with errors that name the key and file.

A config class is a ``@dataclass(frozen=True, kw_only=True)`` whose ``__post_init__``
raises :class:`FieldError` for a bad value.  :func:`build` turns a TOML table into an
instance and reports problems as one :class:`UavfusionError` line::

    unknown key `gyro_noise` in [imu] of sensors.toml; did you mean `gyro_noise_density`?
"""

import dataclasses
import difflib
import hashlib
import math
import tomllib
from pathlib import Path

from uavfusion.frames.errors import UavfusionError


class FieldError(ValueError):
    """A bad value for one key, raised by a config's ``__post_init__``."""

    def __init__(self, key, message):
        super().__init__(message)
        self.key = key
        self.message = message


def load_toml(path):
    """Read a TOML file into a dict; a missing or malformed file is a UavfusionError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise UavfusionError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise UavfusionError(f"{path}: not valid TOML ({exc})") from None


def suggest(name, options):
    """`` did you mean `x`?`` for the nearest of ``options``, or an empty string."""
    close = difflib.get_close_matches(name, list(options), n=1, cutoff=0.5)
    return f"; did you mean `{close[0]}`?" if close else ""


def check_keys(table, allowed, where, source):
    """Raise on the first key of ``table`` not in ``allowed``."""
    for key in table:
        if key not in allowed:
            raise UavfusionError(
                f"unknown key `{key}` in {where} of {source}{suggest(key, allowed)}"
            )


def build(cls, table, *, where, source, extra=()):
    """Instantiate config dataclass ``cls`` from a TOML ``table``.

    Parameters
    ----------
    cls : dataclass type
    table : dict
        The TOML table; ints are accepted for float fields.
    where : str
        Where the table sits, for messages (``"[imu]"``, ``"segment 3 (turn)"``).
    source : str
        The file name, for messages.
    extra : iterable of str
        Keys that are allowed in the table but not passed to ``cls``.
    """
    if not isinstance(table, dict):
        raise UavfusionError(f"{where} of {source} must be a table, got {table!r}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    check_keys(table, set(fields) | set(extra), where, source)
    for name, f in fields.items():
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if required and name not in table:
            raise UavfusionError(f"missing required key `{name}` in {where} of {source}")
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            continue
        ftype = fields[key].type
        if (ftype is float or float in getattr(ftype, "__args__", ())) and isinstance(
            value, int
        ) and not isinstance(value, bool):
            value = float(value)
        if fields[key].type in (tuple, "tuple") and isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except FieldError as exc:
        raise UavfusionError(f"`{exc.key}` in {where} of {source}: {exc.message}") from None
    except TypeError as exc:
        raise UavfusionError(f"{where} of {source}: {exc}") from None


def require(cond, key, message):
    """Raise :class:`FieldError` for ``key`` unless ``cond``."""
    if not cond:
        raise FieldError(key, message)


def positive(value, key):
    require(isinstance(value, int | float) and math.isfinite(value) and value > 0, key,
            f"must be a positive number, got {value!r}")


def non_negative(value, key):
    require(isinstance(value, int | float) and math.isfinite(value) and value >= 0, key,
            f"must be zero or positive, got {value!r}")


def to_dict(cfg, *, skip_defaults=False):
    """A config dataclass as a plain dict (tuples become lists), for TOML and hashing."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if skip_defaults and f.default is not dataclasses.MISSING and value == f.default:
            continue
        if dataclasses.is_dataclass(value):
            value = to_dict(value, skip_defaults=skip_defaults)
        elif isinstance(value, tuple):
            value = [to_dict(v) if dataclasses.is_dataclass(v) else _plain(v) for v in value]
        out[f.name] = value
    return out


def _plain(v):
    return list(v) if isinstance(v, tuple) else v


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if math.isnan(v):
            return "nan"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data, _prefix=""):
    """Write a dict of scalars, lists, tables and arrays of tables as TOML text."""
    lines, tables = [], []
    for key, value in data.items():
        if value is None:
            continue
        if isinstance(value, dict):
            tables.append((key, value, False))
        elif isinstance(value, list) and value and all(isinstance(x, dict) for x in value):
            tables.append((key, value, True))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value, many in tables:
        name = f"{_prefix}{key}"
        for item in value if many else [value]:
            lines.append("")
            lines.append(f"[[{name}]]" if many else f"[{name}]")
            lines.append(dump_toml(item, _prefix=f"{name}.").strip("\n"))
    return "\n".join(line for line in lines).strip("\n") + "\n"


def content_hash(text, length=6):
    """Short stable hash (hex) of a canonical TOML text."""
    return hashlib.sha256(text.encode()).hexdigest()[:length]
