"""The kernel store: its key, its folder when it cannot be used, and two writers at once."""

import os
import subprocess
import sys
import textwrap

import pytest
import torch

from hysteretic_torchrl import cache
from hysteretic_torchrl.engine import store


def _graph_and_leaves():
    from torch.fx.experimental.proxy_tensor import make_fx

    def f(x):
        x.add_(1.0)
        return []

    x = torch.zeros(4)
    return make_fx(f)(x.clone()), [x]


def test_the_key_covers_threads_settings_options_and_machine(monkeypatch):
    from hysteretic_torchrl.engine.private import block_store

    graph, leaves = _graph_and_leaves()
    base = block_store.key(graph, leaves, {})
    assert block_store.key(graph, leaves, {}) == base  # the same inputs, the same name
    threads = torch.get_num_threads()
    torch.set_num_threads(threads + 1)
    try:
        assert block_store.key(graph, leaves, {}) != base  # OpenMP pragmas name the threads
    finally:
        torch.set_num_threads(threads)
    assert block_store.key(graph, leaves, {"cpp.simdlen": 1}) != base
    monkeypatch.setenv("TORCHINDUCTOR_MAX_AUTOTUNE", "1")
    assert block_store.key(graph, leaves, {}) != base
    monkeypatch.delenv("TORCHINDUCTOR_MAX_AUTOTUNE")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", "/elsewhere")  # where, not what
    assert block_store.key(graph, leaves, {}) == base
    from torch._inductor import config

    with config.patch({"cpp.threads": 3}):
        assert block_store.key(graph, leaves, {}) != base
    monkeypatch.setattr(block_store, "machine", lambda: "another CPU, another compiler")
    assert block_store.key(graph, leaves, {}) != base
    assert block_store.key(graph, [torch.zeros(4, dtype=torch.float64)], {}) != base


def test_a_cache_folder_that_cannot_be_used_warns_once_and_stores_nothing(
    monkeypatch, tmp_path, capfd
):
    plain = tmp_path / "a_file"
    plain.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(plain / "under"))
    assert store.writable() is None
    assert not store.write_bytes("x.json", b"{}")
    store.save_split(["a", "b"], (0, 3))
    assert store.load_split(["a", "b"]) is False
    lines = [x for x in capfd.readouterr().err.splitlines() if x.startswith("hysteretic_torchrl:")]
    assert len(lines) == 1 and "cannot be used" in lines[0] and str(plain) in lines[0]


def test_c_routines_build_beside_an_unusable_cache(monkeypatch, tmp_path):
    from hysteretic_torchrl import clib

    plain = tmp_path / "a_file"
    plain.write_text("")
    monkeypatch.setenv("XDG_CACHE_HOME", str(plain / "under"))
    monkeypatch.setattr(clib, "_LOADED", {})
    library = clib.load(
        "probe", "int probe(void) { return 7; }\n", {"probe": ([], __import__("ctypes").c_int)}
    )
    if clib.compiler_version(clib.compilers()[0]) is None:
        pytest.skip("no C compiler")
    assert library is not None and library.probe() == 7
    assert cache.scratch().exists()


def test_two_processes_writing_the_store_at_once_leave_whole_files(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    writer = textwrap.dedent(
        """
        import sys
        from hysteretic_torchrl.engine import store
        mark = sys.argv[1].encode()
        for i in range(200):
            store.write_bytes("entry.bin", mark * 200_000)
        """
    )
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", writer, mark], env=env) for mark in ("a", "b")]
    path = store.directory() / "entry.bin"
    seen = 0
    while any(p.poll() is None for p in procs):
        if path.exists():
            data = path.read_bytes()
            assert data in (b"a" * 200_000, b"b" * 200_000)  # never a torn or mixed file
            seen += 1
    assert all(p.returncode == 0 for p in procs)
    assert path.read_bytes() in (b"a" * 200_000, b"b" * 200_000)
    assert not list(store.directory().glob("*.tmp"))  # no temp file left behind
    assert seen > 0
