"""The kernels' cache follows the code of every module that compiles kernels."""

import os

import numba

from uavfusion.frames import jit


def test_the_hash_changes_with_any_kernel_module_and_only_those(tmp_path):
    for pkg, name, text in (("filters", "a.py", "from x import njit\n@njit\ndef f(): return 1\n"),
                            ("pipeline", "b.py", "from x import njit\n"),
                            ("pipeline", "c.py", "def g(): return 2\n")):
        (tmp_path / pkg).mkdir(exist_ok=True)
        (tmp_path / pkg / name).write_text(text)
    h0 = jit.code_hash(tmp_path)
    (tmp_path / "pipeline" / "c.py").write_text("def g(): return 3\n")  # no kernels
    assert jit.code_hash(tmp_path) == h0
    (tmp_path / "filters" / "a.py").write_text("from x import njit\n@njit\ndef f(): return 2\n")
    h1 = jit.code_hash(tmp_path)
    assert h1 != h0  # a callee's change reaches every caller's cache
    (tmp_path / "pipeline" / "b.py").write_text("from x import njit\n# edited\n")
    assert jit.code_hash(tmp_path) != h1


def test_kernels_compile_into_the_cache_of_this_code():
    import uavfusion.filters.ekf  # noqa: F401  (its kernels are decorated on import)

    if os.environ.get("NUMBA_CACHE_DIR"):
        assert numba.config.CACHE_DIR == os.environ["NUMBA_CACHE_DIR"]
    else:
        assert numba.config.CACHE_DIR == str(jit.cache_dir())
        assert jit.cache_dir().name == jit.code_hash()
