"""runtime/jit.py: kernels only in *_kernel.py modules, and a cache directory per kernel version."""

from __future__ import annotations

import shutil
import types

import pytest

import runtime.jit as jit


def test_a_kernel_outside_a_kernel_module_is_refused():
    def f(x: float) -> float:
        return x

    f.__module__ = "runtime.estimator.imm"
    with pytest.raises(TypeError, match=r"_kernel\.py"):
        jit.kernel(f)


def test_the_cache_directory_changes_with_any_kernel_source(tmp_path, monkeypatch):
    pkg = tmp_path / "runtime"
    (pkg / "a").mkdir(parents=True)
    shutil.copy(jit.__file__, pkg / "jit.py")
    (pkg / "a" / "x_kernel.py").write_text("def k(): return 1\n")
    (pkg / "a" / "plain.py").write_text("v = 1\n")
    fake = types.SimpleNamespace(__file__=str(pkg / "jit.py"))
    monkeypatch.setattr(jit, "_PACKAGE", pkg)
    monkeypatch.setattr(jit, "__file__", fake.__file__)
    first = jit._sources_hash()
    (pkg / "a" / "plain.py").write_text("v = 2\n")  # not a kernel: same cache
    assert jit._sources_hash() == first
    (pkg / "a" / "x_kernel.py").write_text("def k(): return 2\n")  # a callee changed: a new cache
    assert jit._sources_hash() != first


def test_prune_keeps_only_the_current_version(tmp_path, monkeypatch):
    current = tmp_path / ("0" * 16)
    old = tmp_path / ("1" * 16)
    other = tmp_path / "notes"
    for d in (current, old, other):
        d.mkdir()
    monkeypatch.setattr(jit, "CACHE_DIR", current)
    assert jit.prune_old_caches() == [old]
    assert current.is_dir() and other.is_dir() and not old.exists()


def test_an_unwritable_cache_root_falls_back_to_the_same_version_under_tmp(tmp_path, monkeypatch):
    monkeypatch.setattr(jit.tempfile, "gettempdir", lambda: str(tmp_path))
    got = jit._writable(jit.Path("/proc/no-such-home/.cache/ugv-runtime/numba/0123456789abcdef"))
    assert got.is_dir() and got.name == "0123456789abcdef" and got.is_relative_to(tmp_path)
    assert jit._writable(tmp_path / "ok" / "v1") == tmp_path / "ok" / "v1"  # a writable path as is
