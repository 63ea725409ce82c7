"""The dataset store: hive-partitioned Parquet files and TOML specs, in a local directory
or under an object-store prefix (``s3://bucket/prefix``, any fsspec filesystem).

Layout (see DESIGN.md)::

    trajectories/<traj_id>.toml
    truth/trajectory=<traj_id>/truth.parquet
    forces/trajectory=<traj_id>/forces.parquet
    measurements/trajectory=<traj_id>/seed=<seed>/<sensor>.parquet
    estimates/trajectory=<traj_id>/seed=<seed>/filter=<filter_id>/estimates.parquet

Every Parquet file carries its provenance as key-value metadata (``uavfusion.*`` keys).
Writes go to a temporary file in the same directory and are renamed into place, so a
reader never sees half a file and an interrupted write leaves nothing behind.

On an object store there is no rename: a file is written to a local temporary file and
uploaded to its key, and the object appears only when the upload completes (one PUT, or
the CompleteMultipartUpload of a large one), so a reader again sees it whole or not at all.
What takes several files is published by the file written last: a trajectory by its spec
(after truth and forces), an evaluation by its ``summary.json``, and a seed's generation by
``measurements/trajectory=<id>/seed=<n>/_published.json``, written once all its sensor files
are there (:meth:`Store.publish_seed`); on an object store a seed without it is not listed.
Paths of a remote store are ``upath.UPath`` objects (pathlib's API over fsspec), so the
code that builds and tests paths is the same for both.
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
#: the object published last in a seed's directory on an object store (Store.publish_seed)
PUBLISHED = "_published.json"
_UMASK = os.umask(0)
os.umask(_UMASK)


def package_version():
    try:
        return version("uavfusion")
    except PackageNotFoundError:  # running from a source tree
        return "0+unknown"


_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")


#: fsspec protocols that cannot hold a store: read-only, archives, or wrappers
_NOT_A_STORE = {"http", "https", "zip", "tar", "libarchive", "github", "git", "gist",
                "reference", "data", "cached", "blockcache", "filecache", "simplecache",
                "dir", "generic", "async_wrapper", "asyncwrapper", "jupyter", "jlab",
                "pyscript", "dask", "wandb", "hf"}
#: where a protocol's filesystem comes from (the one-line hint when it is not installed)
_PACKAGE = {"s3": "s3fs (pip install uavfusion[s3])", "s3a": "s3fs (pip install uavfusion[s3])",
            "gs": "gcsfs", "gcs": "gcsfs", "az": "adlfs", "abfs": "adlfs", "abfss": "adlfs"}


def is_remote(path):
    """Whether a store path is on an object store (not a local ``pathlib.Path``)."""
    return not isinstance(path, (Path, str))


def _remote_root(value, scheme):
    """An ``upath.UPath`` for a remote root; refused in one line when it cannot be one.

    Endpoint and credentials come as each filesystem takes them: for S3 the
    ``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY`` (and ``AWS_*``
    profile) environment that botocore and polars both read, and fsspec's own config
    (``FSSPEC_S3_*`` variables or ``~/.config/fsspec``).  Listings are not cached: other
    processes write the store while this one reads it.
    """
    import fsspec

    if scheme not in fsspec.available_protocols() or scheme in _NOT_A_STORE:
        raise UavfusionError(f"store `{value}`: `{scheme}://` is not a filesystem a store can "
                             "live on (a local directory, file:///dir, or an object store "
                             "such as s3://bucket/prefix)")
    try:
        fsspec.get_filesystem_class(scheme)
        from upath import UPath
    except ImportError:
        need = _PACKAGE.get(scheme, f"the fsspec filesystem for `{scheme}://`")
        raise UavfusionError(f"store `{value}`: `{scheme}://` needs {need}") from None
    return UPath(scheme + value[len(scheme):].rstrip("/"), use_listings_cache=False)


def default_root(store=None):
    """The store root: ``store`` if given, else ``$UAVFUSION_STORE``, else ``./uavfusion-store``.

    A path or a ``file://`` URI is a local directory (a ``pathlib.Path``); an object-store
    URI (``s3://bucket/prefix``, any writable fsspec protocol whose package is installed)
    is an ``upath.UPath``; any other ``scheme://`` is refused in one line rather than taken
    as a local folder named ``s3:``.
    """
    if isinstance(store, Path) or (store is not None and is_remote(store)):
        return store
    value = str(store or os.environ.get("UAVFUSION_STORE") or DEFAULT_STORE)
    m = _SCHEME.match(value)
    if m is None:
        return Path(value)
    scheme = m.group(1).lower()
    if scheme == "file":
        from urllib.parse import unquote, urlsplit

        parts = urlsplit(value)
        if parts.netloc in ("", "localhost") and parts.path:
            return Path(unquote(parts.path))
        raise UavfusionError(f"store `{value}`: a file:// URI names a local path "
                             "(file:///abs/dir)")
    return _remote_root(value, scheme)


def table_from_columns(columns, metadata=None, float32=()):
    """A pyarrow Table from ``{name: 1-D array}``; names in ``float32`` are stored as float32,
    the masked values of a ``numpy.ma`` array as nulls."""
    arrays, names = [], []
    for name, values in columns.items():
        a = np.asanyarray(values)
        if name in float32:
            a = a.astype(np.float32)
        arrays.append(pa.array(a))
        names.append(name)
    meta = {f"uavfusion.{k}": _encode_value(v) for k, v in (metadata or {}).items()}
    meta["uavfusion.version"] = package_version()
    return pa.Table.from_arrays(arrays, names=names).replace_schema_metadata(meta)


def write_atomic(path, write):
    """Call ``write(tmp_path)`` then rename onto ``path`` (same directory, so atomic).

    On an object store ``tmp_path`` is a local temporary file, uploaded to ``path`` after
    ``write`` returns: the object appears only once the upload completes."""
    if is_remote(path):
        with tempfile.TemporaryDirectory(prefix="uavfusion-") as d:
            tmp = os.path.join(d, path.name)
            write(tmp)
            put_file(tmp, path)
        return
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


def write_table(path, table, plain=(), level=None, statistics=True):
    """Write a pyarrow Table to Parquet atomically.

    zstd with byte-stream-split floats and no dictionary: noisy float columns do not
    repeat, so dictionary encoding only costs time (measured on one racetrack seed:
    0.31 s and 18.3 MB with pyarrow's defaults, 0.08 s and 10.7 MB with these).
    Columns named in ``plain`` keep the plain encoding: polars decodes byte-stream-split
    at about half the speed, so the columns every evaluation scans are stored plain (an
    EKF run's estimates: 11.4 MB instead of 10.4 MB, evaluated in 0.24 s instead of
    0.40 s for 16 runs, polars 2.2).  ``level``: the zstd level (None: pyarrow's, 1);
    ``statistics``: True, or the columns whose min/max the footer holds (each costs time
    and footer bytes: 10 ms and 12 kB of a 10-minute run's 80 estimates columns).
    """
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)
              and f.name not in plain]
    # integer columns (fixed-point counts: datasets.schema.fixed_point) as deltas
    ints = {f.name: "DELTA_BINARY_PACKED" for f in table.schema
            if f.type in (pa.int32(), pa.int64()) and f.name not in plain}
    write_atomic(path, lambda tmp: pq.write_table(
        table, tmp, compression="zstd", compression_level=level, use_dictionary=False,
        write_statistics=statistics,
        use_byte_stream_split=floats or False, column_encoding=ints or None))


def put_file(local, path):
    """Upload a local file to a remote store path (rename-free: it appears whole)."""
    try:
        path.fs.put_file(str(local), path.path)
    except FileNotFoundError:
        raise UavfusionError(f"{path}: cannot write (no such bucket or container)") from None


#: bytes fetched from a remote file's end to read its footer (one ranged GET; the rare
#: larger footer costs a second)
_TAIL = 1 << 16


def _remote_tail(path):
    """A buffer with the end of a remote Parquet file: its footer, in one request."""
    fs, where = path.fs, path.path
    try:
        tail = fs.cat_file(where, start=-_TAIL)
    except FileNotFoundError:
        raise
    except OSError:  # an empty object has no range to give
        tail = fs.cat_file(where)
    if len(tail) == _TAIL and tail[-4:] == b"PAR1":
        need = int.from_bytes(tail[-8:-4], "little") + 8
        if need > len(tail):
            tail = fs.cat_file(where, start=-need)
    return pa.BufferReader(tail)


def cat(path):
    """A remote file's bytes in one GET (a ranged one: a plain read asks its size first)."""
    try:
        return path.fs.cat_file(path.path, start=0)
    except FileNotFoundError:
        raise
    except OSError:  # an empty object has no range to give
        return path.fs.cat_file(path.path)


def read_table(path, columns=None):
    """A stored Parquet file as a pyarrow Table (local, or remote in one GET)."""
    if is_remote(path):
        return pq.read_table(pa.BufferReader(cat(path)), columns=columns)
    return pq.read_table(path, columns=columns)


def parquet_metadata(path):
    """The Parquet footer (``pyarrow.parquet.FileMetaData``) of a stored file."""
    return pq.read_metadata(_remote_tail(path) if is_remote(path) else path)


def _read_schema(path):
    return pq.read_schema(_remote_tail(path) if is_remote(path) else path)


def write_text(path, text):
    def w(tmp):
        Path(tmp).write_text(text)
    write_atomic(path, w)


def read_metadata(path):
    """The ``uavfusion.*`` key-value metadata of a Parquet file (JSON values decoded)."""
    return _decode_metadata(_read_schema(path).metadata)


def _encode_value(v):
    """A metadata value as text: JSON, except a string that is no JSON text stays as it is
    (readable in any Parquet tool); one that is (a hash of digits only, ``"true"``) is
    quoted, so it reads back as the string (:func:`_decode_metadata`)."""
    if not isinstance(v, str):
        return json.dumps(v)
    try:
        json.loads(v)
    except ValueError:
        return v
    return json.dumps(v)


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
        schema = _read_schema(path)
    except FileNotFoundError:
        return None, "no such file"
    except Exception as exc:  # any failure to read is the answer, not an error
        return None, reason_of(exc)
    return _meta_of_schema(schema)


def _meta_of_schema(schema):
    try:
        return _decode_metadata(schema.metadata), None
    except Exception as exc:  # any failure to read is the answer, not an error
        return None, f"bad uavfusion metadata: {reason_of(exc)}"


def stored_metadata(store, sub, traj_id, paths):
    """``{path: (metadata, reason)}`` of those of ``paths`` (under ``<sub>/trajectory=<id>``)
    that exist, as :func:`metadata_or_reason` gives them.

    Local: a test and a footer read each.  An object store: one listing of the prefix (a
    request a thousand keys) and the footers read concurrently, where a test and a read
    each were two sequential requests a file (20,000 for a 10,000-run resume)."""
    if not is_remote(store.root):
        return {p: metadata_or_reason(p) for p in paths if p.is_file()}
    d = store.root / sub / f"trajectory={traj_id}"
    try:
        have = set(d.fs.find(d.path))
    except FileNotFoundError:
        have = set()
    found = [p for p in paths if p.path in have]
    tails = d.fs.cat_ranges([p.path for p in found], [-_TAIL] * len(found),
                            [None] * len(found), on_error="return") if found else []
    out = {}
    for p, tail in zip(found, tails, strict=True):
        complete = isinstance(tail, bytes) and (len(tail) < _TAIL or tail[-4:] != b"PAR1" or (
            int.from_bytes(tail[-8:-4], "little") + 8 <= len(tail)))
        if not complete:  # an error (an empty object has no range), or a longer footer
            out[p] = metadata_or_reason(p)
            continue
        try:
            schema = pq.read_schema(pa.BufferReader(tail))
        except Exception as exc:  # as in metadata_or_reason
            out[p] = None, reason_of(exc)
            continue
        out[p] = _meta_of_schema(schema)
    return out


def unreadable(path, full=False):
    """Why a Parquet file of the store cannot be read, or None if it can.

    The footer and metadata only (cheap), or with ``full`` every column decoded too (what
    ``datasets verify`` checks)."""
    _, reason = metadata_or_reason(path)
    if reason is None and full:
        try:
            read_table(path)
        except Exception as exc:  # as above
            reason = reason_of(exc)
    return reason


def read_columns(path, columns=None):
    """Read a Parquet file into ``{name: numpy array}`` (float32 widened to float64, the
    fixed-point columns of ``uavfusion.fixed_point`` metadata as count x step, a null as
    NaN)."""
    try:
        table = read_table(path, columns=columns)
    except FileNotFoundError:
        raise UavfusionError(f"{path}: no such file in the store") from None
    except (pa.ArrowInvalid, OSError) as exc:
        raise UavfusionError(f"{path}: cannot read Parquet ({exc})") from None
    steps = fixed_point_steps(table.schema.metadata)
    out = {}
    for name in table.column_names:
        a = table.column(name).to_numpy()
        if name in steps:  # counts of a step (datasets.schema.fixed_point), in one pass
            out[name] = np.multiply(a, steps[name], dtype=np.float64)
        else:
            out[name] = a.astype(np.float64) if a.dtype == np.float32 else a
    return out


def fixed_point_steps(meta):
    """``{column: step}`` of a file's fixed-point columns, from its key-value metadata (a
    ``pyarrow.parquet.FileMetaData``'s ``metadata`` or a schema's); ``{}`` for none."""
    return json.loads((meta or {}).get(b"uavfusion.fixed_point", b"{}"))


def fixed_point_exprs(steps):
    """Polars expressions decoding fixed-point columns as :func:`read_columns` does: count x
    step in float64, a null as NaN."""
    import polars as pl

    return [(pl.col(c).cast(pl.Float64) * s).fill_null(float("nan")).alias(c)
            for c, s in steps.items()]


class Store:
    """Paths and read/write helpers over one store root (a directory or an object-store
    prefix)."""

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
            if self.remote:  # one GET, where a test then a read are three requests
                try:
                    return tomllib.loads(cat(p).decode()), None
                except FileNotFoundError:
                    return {}, None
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
        """The seeds with a generation; on an object store only the published ones."""
        d = self.root / "measurements" / f"trajectory={traj_id}"
        if self.remote:
            return sorted(int(p.parent.name[5:]) for p in d.glob(f"seed=*/{PUBLISHED}"))
        if not d.is_dir():
            return []
        return sorted(int(p.name[5:]) for p in d.glob("seed=*") if p.is_dir())

    def sensors(self, traj_id, seed):
        """The sensors of a seed's generation; on an object store those its
        ``_published.json`` names (a seed not published has none)."""
        d = self.seed_dir(traj_id, seed)
        if self.remote:
            p = d / PUBLISHED
            try:
                return sorted(json.loads(cat(p))["sensors"])
            except FileNotFoundError:
                return []
            except (ValueError, KeyError, TypeError):  # damaged: what the files say
                return sorted(p.stem for p in d.glob("*.parquet"))
        return sorted(p.stem for p in d.glob("*.parquet")) if d.is_dir() else []

    @property
    def remote(self):
        return is_remote(self.root)

    def publish_seed(self, traj_id, seed):
        """Publish a seed's generation once its files are written (an object store: write
        ``_published.json`` naming its sensor files, last; a local store needs nothing,
        each file being renamed into place)."""
        if not self.remote:
            return
        d = self.seed_dir(traj_id, seed)
        files = {p.stem: p.stat().st_size for p in d.glob("*.parquet")}
        write_text(d / PUBLISHED, json.dumps({"sensors": files}, sort_keys=True))

    def unpublished_seeds(self, traj_id):
        """Seeds with files but no ``_published.json`` (a generation killed before it was
        published; an object store only)."""
        if not self.remote:
            return []
        d = self.root / "measurements" / f"trajectory={traj_id}"
        have = {int(p.parent.name[5:]) for p in d.glob("seed=*/*.parquet")}
        return sorted(have - set(self.seeds(traj_id)))

    def remove_unpublished(self, traj_id, seed):
        """Delete the files of a generation that was never published."""
        if seed in self.unpublished_seeds(traj_id):
            self._rmtree(self.seed_dir(traj_id, seed))

    def check(self):
        """Raise one line when an S3 store's bucket does not exist or cannot be listed
        (one ListObjectsV2 of the store's prefix: what a prefix-only policy allows)."""
        if not self.remote or self.root.protocol not in ("s3", "s3a"):
            return
        bucket, _, prefix = self.root.path.partition("/")
        try:
            self.root.fs.call_s3("list_objects_v2", Bucket=bucket, MaxKeys=1,
                                 Prefix=prefix.rstrip("/") + "/" if prefix else "")
        except FileNotFoundError:
            raise UavfusionError(f"store `{self.root}`: no bucket `{bucket}` (create it "
                                 "first, or check AWS_ENDPOINT_URL)") from None
        except Exception as exc:  # any failure to reach it is the answer
            raise UavfusionError(f"store `{self.root}`: cannot list it "
                                 f"({reason_of(exc)})") from None

    def _rmtree(self, d):
        if self.remote:
            try:
                d.fs.rm(d.path, recursive=True)
            except FileNotFoundError:
                pass
        else:
            shutil.rmtree(d, ignore_errors=True)

    def remove_trajectory(self, traj_id):
        for sub in ("truth", "forces", "reference", "measurements", "estimates", "recordings"):
            self._rmtree(self.root / sub / f"trajectory={traj_id}")
        self.spec_path(traj_id).unlink(missing_ok=True)

    def remove_seed(self, traj_id, seed):
        for sub in ("measurements", "estimates", "recordings"):
            self._rmtree(self.root / sub / f"trajectory={traj_id}" / f"seed={seed}")


def file_size(path):
    if is_remote(path):
        try:
            return int(path.fs.du(path.path))
        except FileNotFoundError:
            return 0
    p = Path(path)
    if p.is_file():
        return p.stat().st_size
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else 0
