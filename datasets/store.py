"""The dataset store: a directory of hive-partitioned Parquet files and TOML specs.

Layout (see DESIGN.md)::

    trajectories/<traj_id>.toml
    truth/trajectory=<traj_id>/truth.parquet
    forces/trajectory=<traj_id>/forces.parquet
    measurements/trajectory=<traj_id>/seed=<seed>/<sensor>.parquet
    estimates/trajectory=<traj_id>/seed=<seed>/filter=<filter_id>/estimates.parquet

Every Parquet file carries its provenance as key-value metadata (``uavfusion.*`` keys).
Writes go to a temporary file in the same directory and are renamed into place, so a
reader never sees half a file and an interrupted write leaves nothing behind.
"""

import json
import os
import re
import shutil
import tempfile
import tomllib
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uavfusion.frames import UavfusionError

DEFAULT_STORE = "uavfusion-store"
_UMASK = os.umask(0)
os.umask(_UMASK)


def package_version():
    try:
        return version("uavfusion")
    except PackageNotFoundError:  # running from a source tree
        return "0+unknown"


_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")


def default_root(store=None):
    """The store root: ``store`` if given, else ``$UAVFUSION_STORE``, else ``./uavfusion-store``.

    A ``file://`` URI is its local path; any other ``scheme://`` root (``s3://``,
    ``gs://``, ``http://``, ...) is refused rather than taken as a local folder named
    ``s3:``.
    """
    if isinstance(store, Path):
        return store
    value = str(store or os.environ.get("UAVFUSION_STORE") or DEFAULT_STORE)
    m = _SCHEME.match(value)
    if m is None:
        return Path(value)
    if m.group(1).lower() == "file":
        from urllib.parse import unquote, urlsplit

        parts = urlsplit(value)
        if parts.netloc in ("", "localhost") and parts.path:
            return Path(unquote(parts.path))
        raise UavfusionError(f"store `{value}`: a file:// URI names a local path "
                             "(file:///abs/dir); only local directories are supported yet")
    raise UavfusionError(f"store `{value}`: only local directories are supported yet, not "
                         f"`{m.group(1)}://` (object stores are a later part of issue 17)")


def table_from_columns(columns, metadata=None, float32=()):
    """A pyarrow Table from ``{name: 1-D array}``; names in ``float32`` are stored as float32."""
    arrays, names = [], []
    for name, values in columns.items():
        a = np.asarray(values)
        if name in float32:
            a = a.astype(np.float32)
        arrays.append(pa.array(a))
        names.append(name)
    meta = {f"uavfusion.{k}": (v if isinstance(v, str) else json.dumps(v))
            for k, v in (metadata or {}).items()}
    meta["uavfusion.version"] = package_version()
    return pa.Table.from_arrays(arrays, names=names).replace_schema_metadata(meta)


def write_atomic(path, write):
    """Call ``write(tmp_path)`` then rename onto ``path`` (same directory, so atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_table(path, table, plain=()):
    """Write a pyarrow Table to Parquet atomically.

    zstd with byte-stream-split floats and no dictionary: noisy float columns do not
    repeat, so dictionary encoding only costs time (measured on one racetrack seed:
    0.31 s and 18.3 MB with pyarrow's defaults, 0.08 s and 10.7 MB with these).
    Columns named in ``plain`` keep the plain encoding: polars decodes byte-stream-split
    at about half the speed, so the columns every evaluation scans are stored plain (an
    EKF run's estimates: 11.4 MB instead of 10.4 MB, evaluated in 0.24 s instead of
    0.40 s for 16 runs, polars 2.2).
    """
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)
              and f.name not in plain]
    # integer columns (fixed-point counts: datasets.schema.fixed_point) as deltas
    ints = {f.name: "DELTA_BINARY_PACKED" for f in table.schema
            if f.type in (pa.int32(), pa.int64()) and f.name not in plain}
    write_atomic(path, lambda tmp: pq.write_table(
        table, tmp, compression="zstd", use_dictionary=False,
        use_byte_stream_split=floats or False, column_encoding=ints or None))


def write_text(path, text):
    def w(tmp):
        Path(tmp).write_text(text)
    write_atomic(path, w)


def read_metadata(path):
    """The ``uavfusion.*`` key-value metadata of a Parquet file (JSON values decoded)."""
    return _decode_metadata(pq.read_schema(path).metadata)


def _decode_metadata(meta):
    meta = meta or {}
    out = {}
    for k, v in meta.items():
        k = k.decode()
        if k.startswith("uavfusion."):
            v = v.decode()
            try:
                out[k[10:]] = json.loads(v)
            except ValueError:
                out[k[10:]] = v
    return out


def reason_of(exc):
    """A short reason from a reader's exception (its first sentence)."""
    text = str(exc).strip().split("\n")[0].split(". Either")[0].rstrip(".")
    return text or type(exc).__name__


def metadata_or_reason(path):
    """``(metadata, None)`` of a readable Parquet file, ``(None, reason)`` otherwise.

    Reads the footer and decodes the ``uavfusion.*`` metadata (what a resumed run
    checks of each stored file): a truncated, empty or overwritten file gives its reason
    here rather than a traceback later.
    """
    try:
        schema = pq.read_schema(path)
    except FileNotFoundError:
        return None, "no such file"
    except Exception as exc:  # any failure to read is the answer, not an error
        return None, reason_of(exc)
    try:
        return _decode_metadata(schema.metadata), None
    except Exception as exc:  # as above
        return None, f"bad uavfusion metadata: {reason_of(exc)}"


def unreadable(path, full=False):
    """Why a Parquet file of the store cannot be read, or None if it can.

    The footer and metadata only (cheap), or with ``full`` every column decoded too (what
    ``datasets verify`` checks)."""
    _, reason = metadata_or_reason(path)
    if reason is None and full:
        try:
            pq.read_table(path)
        except Exception as exc:  # as above
            reason = reason_of(exc)
    return reason


def read_columns(path, columns=None):
    """Read a Parquet file into ``{name: numpy array}`` (float32 widened to float64, the
    fixed-point columns of ``uavfusion.fixed_point`` metadata as count x step)."""
    try:
        table = pq.read_table(path, columns=columns)
    except FileNotFoundError:
        raise UavfusionError(f"{path}: no such file in the store") from None
    except (pa.ArrowInvalid, OSError) as exc:
        raise UavfusionError(f"{path}: cannot read Parquet ({exc})") from None
    meta = table.schema.metadata or {}
    steps = json.loads(meta.get(b"uavfusion.fixed_point", b"{}"))
    out = {}
    for name in table.column_names:
        a = table.column(name).to_numpy()
        out[name] = a.astype(np.float64) if a.dtype == np.float32 else a
        if name in steps:  # counts of a step (datasets.schema.fixed_point)
            out[name] = a.astype(np.float64) * steps[name]
    return out


class Store:
    """Paths and read/write helpers over one store root directory."""

    def __init__(self, root=None):
        self.root = default_root(root)

    # -- paths ------------------------------------------------------------------------
    def spec_path(self, traj_id):
        return self.root / "trajectories" / f"{traj_id}.toml"

    def truth_path(self, traj_id):
        return self.root / "truth" / f"trajectory={traj_id}" / "truth.parquet"

    def reference_path(self, traj_id):
        return self.root / "reference" / f"trajectory={traj_id}" / "reference.parquet"

    def forces_path(self, traj_id):
        return self.root / "forces" / f"trajectory={traj_id}" / "forces.parquet"

    def seed_dir(self, traj_id, seed):
        return self.root / "measurements" / f"trajectory={traj_id}" / f"seed={seed}"

    def measurement_path(self, traj_id, seed, sensor):
        return self.seed_dir(traj_id, seed) / f"{sensor}.parquet"

    def estimates_path(self, traj_id, seed, filter_id):
        return (self.root / "estimates" / f"trajectory={traj_id}" / f"seed={seed}"
                / f"filter={filter_id}" / "estimates.parquet")

    # -- queries ----------------------------------------------------------------------
    def trajectories(self):
        d = self.root / "trajectories"
        return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []

    def scoring_path(self, traj_id):
        """What estimates are scored against: the truth table, else an imported log's
        reference (its onboard estimate), else None (a log with neither)."""
        for p in (self.truth_path(traj_id), self.reference_path(traj_id)):
            if p.is_file():
                return p
        return None

    def has_trajectory(self, traj_id):
        """Whether the trajectory is complete: its spec, and its truth (or, for an imported
        log, its measurements: a log may have no reference and no truth)."""
        if not self.spec_path(traj_id).is_file():
            return False
        return self.scoring_path(traj_id) is not None or (
            self.is_log(traj_id) and bool(self.sensors(traj_id, 0)))

    def resolve(self, name):
        """A trajectory id from an exact id or a unique prefix / spec name."""
        ids = self.trajectories()
        if name in ids:
            return name
        matches = [i for i in ids if i.startswith(name)]
        if len(matches) == 1:
            return matches[0]
        if not matches:
            raise UavfusionError(f"no trajectory `{name}` in the store {self.root} "
                                 f"(have: {', '.join(ids) or 'none'})")
        raise UavfusionError(f"`{name}` is ambiguous in {self.root}: {', '.join(matches)}")

    def spec_or_reason(self, traj_id):
        """``(spec dict, None)`` of the trajectory's spec file (``{}`` when there is none),
        ``(None, reason)`` when it cannot be read."""
        p = self.spec_path(traj_id)
        try:
            return (tomllib.loads(p.read_text()) if p.is_file() else {}), None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            return None, reason_of(exc)

    def is_log(self, traj_id):
        """Whether the trajectory is an imported log (its measurements are seed 0, its
        truth, where it has one, a simulator's; nothing can be generated from it)."""
        spec, reason = self.spec_or_reason(traj_id)
        if reason is not None:
            raise UavfusionError(f"{self.spec_path(traj_id)}: unreadable ({reason}); "
                                 "`uavfusion datasets verify --repair` re-makes a simulated "
                                 "trajectory's spec")
        return spec.get("kind") == "log"

    def seeds(self, traj_id):
        d = self.root / "measurements" / f"trajectory={traj_id}"
        if not d.is_dir():
            return []
        return sorted(int(p.name[5:]) for p in d.glob("seed=*") if p.is_dir())

    def sensors(self, traj_id, seed):
        d = self.seed_dir(traj_id, seed)
        return sorted(p.stem for p in d.glob("*.parquet")) if d.is_dir() else []

    def remove_trajectory(self, traj_id):
        for sub in ("truth", "forces", "reference", "measurements", "estimates", "recordings"):
            shutil.rmtree(self.root / sub / f"trajectory={traj_id}", ignore_errors=True)
        self.spec_path(traj_id).unlink(missing_ok=True)

    def remove_seed(self, traj_id, seed):
        for sub in ("measurements", "estimates", "recordings"):
            shutil.rmtree(self.root / sub / f"trajectory={traj_id}" / f"seed={seed}",
                          ignore_errors=True)


def file_size(path):
    p = Path(path)
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0
