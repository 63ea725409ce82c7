"""numba's ``njit`` with a compilation cache that follows the compiled code.

numba keys a cached kernel on its own source file only, so a kernel that calls a kernel of
another module keeps running the old callee's machine code after that module changes (an
edited ``filters/ekf.py`` left ``filters/ukf.py``'s cached sigma-point prediction on the old
strapdown, bit for bit).  Every uavfusion kernel is compiled through this module, which
points ``numba.config.CACHE_DIR`` at a directory named by a hash of every uavfusion module
that compiles kernels: a change to any of them compiles everything afresh, once.  The cache
lives under ``$XDG_CACHE_HOME/uavfusion/numba`` (``~/.cache``), or where
``NUMBA_CACHE_DIR`` says (then as numba keeps it).
"""

import hashlib
import os
from pathlib import Path

import numba

#: the package folders whose modules may compile kernels
_PACKAGES = ("frames", "sensors", "filters", "datasets", "pipeline")
_ROOT = Path(__file__).resolve().parents[1]


def code_hash(root=_ROOT):
    """A hash (16 hex digits) of the modules under ``root`` (the repository's package
    folders) that compile numba kernels."""
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for f in sorted((Path(root) / pkg).rglob("*.py")):
            src = f.read_bytes()
            if b"njit" in src:
                h.update(f.relative_to(root).as_posix().encode())
                h.update(src)
    return h.hexdigest()[:16]


def cache_dir():
    """The directory the kernels of this code are cached in."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "uavfusion" / "numba" / code_hash()


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = str(cache_dir())

njit = numba.njit
