"""``python -m flock_envs.warmup``: compiles (or loads) the kernels, serially or in two processes."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

import flock_envs

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("flags", [[], ["--parallel"]])
def test_warmup_runs_and_reports_its_phases(flags):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    out = subprocess.run([sys.executable, "-m", "flock_envs.warmup", *flags], env=env, capture_output=True,
                         text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    line = out.stdout.strip().splitlines()[-1]
    assert line.startswith("flock_envs kernels ready in ") and "sensing" in line and "run loop" in line


def test_an_unknown_warmup_part_is_named(monkeypatch):
    from numba.core import ir_utils

    import flock_envs.warmup as w

    monkeypatch.setattr(w, "_compiler", False)
    monkeypatch.setattr(ir_utils, "copy", ir_utils.copy)  # (restored after the test, whatever happens)
    before = ir_utils.copy
    with pytest.raises(ValueError, match="unknown warm-up part 'everything'; parts: \\['act', 'gflock-brake'\\]"):
        w.compile_part("everything")
    assert w._compiler is False and ir_utils.copy is before  # a bad name marks nothing, patches nothing


def test_an_unknown_kernel_group_is_named(monkeypatch):
    import flock_envs.warmup as w

    monkeypatch.setattr(w, "_ensured", set())
    monkeypatch.setattr(w, "_compiler", False)
    with pytest.raises(ValueError, match=r"no kernel group for rule model 'gflock-fast'; groups: \['gflock', 'gflock-brake'\]"):
        w.ensure_cached("gflock-fast")
    with pytest.raises(ValueError, match=r"no kernel group for rule model\(s\) \['x'\]"):
        w.warmup(models=("x",))


def test_gflock_warmup_command(monkeypatch):
    from numba.core import ir_utils

    import flock_envs.warmup as w
    from optimizers.cli import main

    # the command makes this process the compiler: undone after the test, for the tests after it
    monkeypatch.setattr(w, "_compiler", w._compiler)
    monkeypatch.setattr(ir_utils, "copy", ir_utils.copy)
    assert main(["warmup"]) == 0


def test_a_bad_place_to_compile_is_named(monkeypatch):
    import flock_envs.warmup as w

    monkeypatch.setattr(w, "_ensured", set())
    monkeypatch.setattr(w, "_compiler", False)
    monkeypatch.setenv(w.COMPILE_ENV, "gpu")
    with pytest.raises(ValueError, match=r"FLOCK_ENVS_COMPILE='gpu': expected one of \['child', 'here'\]"):
        w.ensure_cached()


@pytest.mark.skipif(not os.path.exists("/bin/false"), reason="needs /bin/false")
def test_a_failing_compile_child_is_reported_and_this_process_goes_on(monkeypatch):
    import flock_envs.warmup as w

    monkeypatch.setattr(w, "_ensured", set())
    monkeypatch.setattr(w, "_compiler", False)
    monkeypatch.delenv(w.COMPILE_ENV, raising=False)
    monkeypatch.setattr(w, "_cached", lambda dispatcher, model=None: False)  # as if numba's cache were empty
    monkeypatch.setattr(w.sys, "executable", "/bin/false")
    with pytest.warns(RuntimeWarning, match=r"compiling the gflock kernels in a child process failed \(exit 1\)"):
        w.ensure_cached()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        w.ensure_cached()  # once per process: no second child, no second warning


def test_the_cache_check_sees_this_checkouts_kernels():
    from flock_envs.dynamics import _run_kernel
    from flock_envs.warmup import _cached

    flock_envs.evaluate(flock_envs.BREAM, n_agents=4, seeds=1, time_limit=1.0)  # compiled or loaded by now
    assert _cached(_run_kernel) is True and _cached(_run_kernel, "gflock") is True
    flock_envs.evaluate(flock_envs.brian_robust(), n_agents=4, seeds=1, time_limit=1.0)
    assert _cached(_run_kernel, "gflock-brake") is True


def test_the_cache_check_tells_the_two_kernel_groups_apart():
    # numba's own index of the run loop, cut to one group's signatures: the other group reads as missing
    from types import SimpleNamespace

    from numba.core import types as nbtypes

    from flock_envs.dynamics import _run_kernel
    from flock_envs.warmup import _cached

    flock_envs.evaluate(flock_envs.BREAM, n_agents=4, seeds=1, time_limit=1.0)  # both groups compiled or loaded
    flock_envs.evaluate(flock_envs.brian_robust(), n_agents=4, seeds=1, time_limit=1.0)
    index = _run_kernel._cache._cache_file._load_index()
    for paper in (True, False):
        part = {key: name for key, name in index.items() if isinstance(key[0][-1], nbtypes.NoneType) == paper}
        assert part, index
        only = SimpleNamespace(_cache=SimpleNamespace(_cache_file=SimpleNamespace(_load_index=lambda part=part: part)),
                               targetctx=_run_kernel.targetctx)
        assert (_cached(only, "gflock"), _cached(only, "gflock-brake"), _cached(only)) == (paper, not paper, True)


def test_numbas_copy_propagation_copies_its_tables_as_deepcopy_would():
    import copy

    from flock_envs.warmup import _copy_of_sets

    table = {0: {("a", "b"), ("c", "a")}, 4: set(), 7: {"x"}}
    copied = _copy_of_sets(table)
    assert copied == copy.deepcopy(table) and copied is not table
    assert all(copied[k] is not table[k] for k in table)  # new sets: the iteration mutates them
    nested = {0: [1, [2]]}  # anything else: copy.deepcopy
    other = _copy_of_sets(nested)
    assert other == nested and other[0][1] is not nested[0][1]

    class Box:  # hashable but mutable: deep-copied, as deepcopy would
        __hash__ = object.__hash__

    box = Box()
    assert next(iter(_copy_of_sets({0: {box}})[0])) is not box
    assert next(iter(_copy_of_sets({0: {("a", box)}})[0]))[1] is not box  # a tuple of more than names too


def test_the_copy_shim_is_the_copy_module_but_for_deepcopy(monkeypatch):
    import copy

    from numba.core import ir_utils

    import flock_envs.warmup as w

    monkeypatch.setattr(ir_utils, "copy", copy)
    assert w.faster_copy_propagation() is True and w.faster_copy_propagation() is True  # (once is enough)
    shim = ir_utils.copy
    assert shim is not copy and shim.deepcopy is w._copy_of_sets
    assert shim.copy is copy.copy and shim.Error is copy.Error


def test_one_stamp_covers_every_kernel_source_and_only_those(tmp_path):
    from flock_envs.numba_cache import package_stamp

    (tmp_path / "envs").mkdir()
    (tmp_path / "sub").mkdir()
    (tmp_path / "__pycache__").mkdir()
    (tmp_path / "sensing.py").write_text("A = 1\n")
    (tmp_path / "sub" / "grid.py").write_text("B = 2\n")
    (tmp_path / "envs" / "face.py").write_text("C = 3\n")
    before = package_stamp(str(tmp_path))
    (tmp_path / "envs" / "face.py").write_text("C = 4\n")  # a face holds no kernel
    (tmp_path / "__pycache__" / "x.py").write_text("junk\n")
    (tmp_path / "notes.txt").write_text("not a source\n")
    assert package_stamp(str(tmp_path)) == before
    (tmp_path / "sub" / "grid.py").write_text("B = 3\n")  # a helper another file's kernel inlines
    assert package_stamp(str(tmp_path)) != before


def test_every_cached_kernel_of_the_package_carries_the_package_stamp():
    import importlib
    import pkgutil

    import numba
    from numba.core.caching import NullCache

    from flock_envs import numba_cache

    kernels = 0
    for info in pkgutil.walk_packages(flock_envs.__path__, "flock_envs."):
        if info.name.split(".")[1] in numba_cache.NO_KERNELS:
            continue
        module = importlib.import_module(info.name)
        for obj in vars(module).values():
            if isinstance(obj, numba.core.registry.CPUDispatcher) and obj.__module__ == info.name \
                    and not isinstance(obj._cache, NullCache):
                kernels += 1
                assert obj._cache._cache_file._source_stamp == numba_cache._STAMP, obj.__qualname__
    assert kernels > 40


@pytest.mark.parametrize("idle, split", [(2.0, True), (0.5, False)])
def test_the_compile_child_splits_in_two_only_with_idle_cores(monkeypatch, idle, split):
    import flock_envs.warmup as w

    calls = []
    filled = []

    def child(argv, **kwargs):
        calls.append((argv, kwargs["env"][w.COMPILE_ENV]))
        filled.append(True)
        return subprocess.CompletedProcess(argv, 0, "", "")

    monkeypatch.setattr(w, "_ensured", set())
    monkeypatch.setattr(w, "_compiler", False)
    monkeypatch.delenv(w.COMPILE_ENV, raising=False)
    monkeypatch.setattr(w, "_cached", lambda dispatcher, model=None: bool(filled))  # empty until the child ran
    monkeypatch.setattr(w, "idle_cores", lambda: idle)
    monkeypatch.setattr(w.subprocess, "run", child)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        w.ensure_cached()
    (argv, where), = calls
    tail = ["flock_envs.warmup", "--quiet", "--model", "gflock"]
    assert argv[-5:-1] == tail if split else argv[-4:] == tail
    assert ("--parallel" in argv) == split and where == "here"
