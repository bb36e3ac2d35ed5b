"""mfi_drake._jit: the package-wide kernel-cache invalidation (a numba cache keys a function on
its own file only, so an edit of a callee's file must drop the caller's cached machine code)."""

from mfi_drake._jit import invalidate_stale_kernels, njit, sources_fingerprint


def _package(tmp_path):
    (tmp_path / "a.py").write_text("from mfi_drake._jit import njit\n")
    (tmp_path / "b.py").write_text("from mfi_drake._jit import njit  # y = 2\n")
    (tmp_path / "c.py").write_text("z = 1  # no kernel here\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    return cache


def test_an_edit_of_any_source_drops_the_cached_kernels(tmp_path):
    cache = _package(tmp_path)
    assert invalidate_stale_kernels(tmp_path) is False       # nothing cached yet: stamp only
    for name in ("a.caller-1.py311.nbi", "a.caller-1.py311.1.nbc"):
        (cache / name).write_bytes(b"compiled")
    assert invalidate_stale_kernels(tmp_path) is False       # sources unchanged: kept
    assert (cache / "a.caller-1.py311.nbi").exists()
    (tmp_path / "c.py").write_text("z = 2\n")                # a file with no kernel: kept
    assert invalidate_stale_kernels(tmp_path) is False
    (tmp_path / "b.py").write_text("from mfi_drake._jit import njit  # y = 3\n")  # callee
    assert invalidate_stale_kernels(tmp_path) is True
    assert not list(cache.glob("*.nb*"))
    assert (cache / "mfi_drake_kernel_sources.sha256").read_text() == \
        sources_fingerprint(tmp_path)


def test_a_kernel_in_a_subfolder_is_covered(tmp_path):
    cache = _package(tmp_path)
    sub = tmp_path / "control" / "law"
    (sub / "__pycache__").mkdir(parents=True)
    (sub / "_kernels.py").write_text("from mfi_drake._jit import njit  # k = 1\n")
    invalidate_stale_kernels(tmp_path)
    (sub / "__pycache__" / "_kernels.f-1.py311.nbi").write_bytes(b"compiled")
    (cache / "a.g-1.py311.nbi").write_bytes(b"compiled")
    (sub / "_kernels.py").write_text("from mfi_drake._jit import njit  # k = 2\n")
    assert invalidate_stale_kernels(tmp_path) is True
    assert not list(sub.glob("__pycache__/*.nb*")) and not list(cache.glob("*.nb*"))


def test_fingerprint_sees_names_and_bytes(tmp_path):
    _package(tmp_path)
    before = sources_fingerprint(tmp_path)
    (tmp_path / "a.py").rename(tmp_path / "d.py")
    assert sources_fingerprint(tmp_path) != before


def test_njit_defaults_compile_and_run():
    import numpy as np

    @njit(cache=False)
    def total(values):
        return values.sum()

    assert total(np.arange(4.0)) == 6.0


def test_a_kernel_file_in_a_subpackage_counts_and_its_cache_is_dropped(tmp_path):
    """The guard covers every subfolder: an edit in ``control/x.py`` drops the cached kernels
    of ``robot/__pycache__`` too (a kernel there may inline it), and vice versa."""
    _package(tmp_path)
    for sub in ("control", "robot"):
        (tmp_path / sub / "__pycache__").mkdir(parents=True)
        (tmp_path / sub / "k.py").write_text("from mfi_drake._jit import njit  # v1\n")
    assert invalidate_stale_kernels(tmp_path) is False
    cached = tmp_path / "robot" / "__pycache__" / "k.f-1.py311.nbi"
    cached.write_bytes(b"compiled")
    assert invalidate_stale_kernels(tmp_path) is False
    assert cached.exists()
    (tmp_path / "control" / "k.py").write_text("from mfi_drake._jit import njit  # v2\n")
    assert invalidate_stale_kernels(tmp_path) is True
    assert not cached.exists()


def test_a_stale_cache_another_process_holds_is_left_alone(tmp_path):
    """A second open of the lock file stands for another live process that imported the
    package (flock locks belong to the open file, so this conflicts within one process too)."""
    import fcntl

    from mfi_drake._jit import cache_in_use_elsewhere

    cache = _package(tmp_path)
    assert invalidate_stale_kernels(tmp_path) is False       # stamp written
    (cache / "a.caller-1.py311.nbi").write_bytes(b"compiled")
    other = open(cache / "mfi_drake_kernel_cache.lock", "a+b")
    try:
        fcntl.flock(other, fcntl.LOCK_SH)                    # another process loads the cache
        (tmp_path / "b.py").write_text("from mfi_drake._jit import njit  # y = 4\n")
        assert invalidate_stale_kernels(tmp_path) is False   # stale, but in use: kept
        assert (cache / "a.caller-1.py311.nbi").exists()
        assert cache_in_use_elsewhere(tmp_path)
        assert (cache / "mfi_drake_kernel_sources.sha256").read_text() != \
            sources_fingerprint(tmp_path)                    # still marked stale
    finally:
        other.close()                                        # that process exits
    assert invalidate_stale_kernels(tmp_path) is True        # now the guard deletes
    assert not (cache / "a.caller-1.py311.nbi").exists()
    assert not cache_in_use_elsewhere(tmp_path)


def test_the_importing_process_holds_the_shared_lock():
    """This process imported mfi_drake._jit: an exclusive lock on the package's cache lock
    (what a deleting guard needs) is refused while it lives."""
    import fcntl

    import mfi_drake._jit as jit

    lock = jit._PACKAGE / "__pycache__" / "mfi_drake_kernel_cache.lock"
    with open(lock, "a+b") as probe:
        try:
            fcntl.flock(probe, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            held = True
        else:
            held = False
    assert held
