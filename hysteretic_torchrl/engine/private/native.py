"""Calling a compiled block many times: its scratch buffers made once, its C calls replayed.

A block compiled by :class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop` is a graph that
writes its inputs in place and returns nothing. Inductor turns it into a Python wrapper that
allocates scratch buffers and calls one or more C++ kernels. Between two calls with the same
inputs, nothing of that changes but the values in memory, so :class:`CompiledBlock` allocates
the buffers once (:class:`_Pool`). Where the wrapper does nothing but allocate and call C++
kernels, it records the first call's kernel calls (function, pointers, sizes) and replays the
rest from a small C++ loop, called through :mod:`ctypes`: no Python per call, and the GIL is
released, so teams in other threads step meanwhile. The next block's tensors (new draws, say)
only move the recorded pointers into them: the replay goes on without a call from Python,
which would hold the GIL through a whole kernel call and keep the other teams waiting. A
wrapper that does anything else (an extern matmul, say) is called from Python, as before,
with the same results. The recorded calls, their pointers named (:class:`Calls`), replay
in another process too: :mod:`~hysteretic_torchrl.engine.private.block_store` keeps them.
"""

from __future__ import annotations

import ast
import ctypes
import dataclasses
import inspect
import textwrap
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

# The C++ loop over a recorded call: ``args`` holds the call's arguments as 64-bit integers
# (a pointer or a size each), cast back to the kernel's parameter kinds.
_LOOP = (Path(__file__).parent / "replay_loop.cpp").read_text()
_LOOPS: dict[str, Any] = {}  # by source: the loaded library
_LOCK = threading.Lock()  # building a loop (Inductor's code cache) is done one at a time


class _Pool:
    """The allocations of a compiled kernel's wrapper, made once per thread: the ``i``-th
    allocation of a call gets the buffer of the first call's ``i``-th. Only for a kernel that
    returns nothing, whose every buffer is dead when the call returns (the wrapper allocates
    the same sequence at every call); per thread, so that two threads can call one module."""

    def __init__(self, allocate: Callable[..., torch.Tensor]) -> None:
        self.allocate = allocate
        self.local = threading.local()

    def start(self) -> None:
        """Before a call: the next allocation is the call's first."""
        local = self.local
        if not hasattr(local, "buffers"):
            local.buffers, local.filled = [], False
        local.i, local.active = 0, True

    def done(self) -> None:
        """After a call: the buffers are all made."""
        self.local.filled, self.local.active = True, False

    def __call__(self, size, stride, dtype) -> torch.Tensor:
        local = self.local
        if not getattr(local, "active", False):  # a call from outside start/done: fresh
            return self.allocate(size, stride, dtype)
        if not local.filled:
            local.buffers.append(self.allocate(size, stride, dtype))
            return local.buffers[-1]
        local.i += 1
        return local.buffers[local.i - 1]


class _Recorder:
    """A C++ kernel of a wrapper, which records its calls' arguments in the threads that ask."""

    def __init__(self, kernel: Callable[..., None], library: str) -> None:
        self.kernel = kernel
        self.library = library
        self.local = threading.local()

    def __call__(self, *args: Any) -> None:
        calls = getattr(self.local, "calls", None)
        if calls is not None:
            calls.append((self, args))
        self.kernel(*args)


class CompiledBlock:
    """An Inductor kernel of a graph that returns nothing, called ``calls`` times in a row.

    Args:
        kernel: what ``torch._inductor.compile`` returned for the graph; None for a block
            made from its stored ``calls`` alone.
        described: called once with the block's :class:`Calls`, when its first replay is
            recorded (where its calls can be described), to keep them.
        calls: the kernel calls of such a block, stored: every call replays them.
        tables: tensors appended to every call's arguments (the graph's lifted module
            tensors: :func:`~hysteretic_torchrl.engine.fused._lift_tensors`).
    """

    def __init__(
        self,
        kernel: Callable[..., Any] | None,
        described: Callable[[Calls], None] | None = None,
        calls: Calls | None = None,
        tables: Sequence[torch.Tensor] = (),
    ) -> None:
        self.kernel = kernel
        self.tables = list(tables)
        self.described = described
        self.calls = calls
        self.pool: _Pool | None = None
        # The C++ kernels behind recorders, found after the first call (Inductor may load
        # them then); None: every call from Python.
        self.recorders: list[_Recorder] | None = None
        # Per thread, the last replay: called again on the same tensors (a block's chunks),
        # or on others of the same layouts (the next block's), it replays without a call
        # from Python.
        self._last = threading.local()
        self._module = None if kernel is None else _wrapper_globals(kernel)
        self._looked = self._module is None
        if self._module is not None:
            with _LOCK:  # loops of the same graph share the module: patch it once
                pool = self._module["empty_strided_cpu"]
                if not isinstance(pool, _Pool):
                    pool = self._module["empty_strided_cpu"] = _Pool(pool)
                self.pool = pool

    @property
    def native(self) -> bool:
        """Whether the calls replay from C (without the GIL), not from Python."""
        return bool(self.recorders) or self.calls is not None

    def __call__(self, args: Sequence[Any], calls: int) -> None:
        """``calls`` calls of the kernel on ``args`` (the same tensors every call)."""
        if self.tables:
            args = [*args, *self.tables]
        if self.calls is not None:
            if calls > 0:
                last = getattr(self._last, "replay", None)
                if last is None or not last.moved_to(args):
                    last = self._last.replay = self.calls.bind(args)
                last(calls)
            return
        if calls > 0 and not self._looked:
            self._call(args)
            calls -= 1
            with _LOCK:
                self.recorders = _recorders(self.kernel, self._module)
            self._looked = True
        if calls <= 0:
            return
        replay = None
        if self.recorders:
            last = getattr(self._last, "replay", None)
            if last is not None and last.moved_to(args):
                last(calls)
                return
            for recorder in self.recorders:
                recorder.local.calls = []
            self._call(args)
            recorded = [c for r in self.recorders for c in r.local.calls]
            for recorder in self.recorders:
                recorder.local.calls = None
            replay = _replay(recorded, len(self.recorders), args)
            self._last.replay = replay
            if replay is not None and self.described is not None:
                described = replay.described(self.pool.local.buffers)
                if described is not None:
                    self.described(described)
                self.described = None
            calls -= 1
        if replay is not None:
            if calls:
                replay(calls)
            return
        for _ in range(calls):
            self._call(args)

    def _call(self, args: Sequence[Any]) -> None:
        if self.pool is None:
            self.kernel(*args)
            return
        self.pool.start()
        self.kernel(*args)
        self.pool.done()


def _layout(args: Sequence[Any]) -> tuple:
    """What a recorded call depends on but the tensors' memory: each tensor's layout, each
    other value."""
    return tuple(
        (a.shape, a.stride(), a.dtype, a.device) if isinstance(a, torch.Tensor) else a for a in args
    )


def _pointers(args: Sequence[Any]) -> list[int]:
    """Each tensor argument's data pointer (0 for the other arguments)."""
    return [a.data_ptr() if isinstance(a, torch.Tensor) else 0 for a in args]


def _span(x: torch.Tensor) -> int:
    """The bytes from ``x``'s first element to past its last."""
    if x.numel() == 0:
        return 0
    last = sum((n - 1) * s for n, s in zip(x.shape, x.stride(), strict=True))
    return (last + 1) * x.element_size()


def _wrapper_globals(kernel: Callable[..., Any]) -> dict | None:
    """The globals of ``kernel``'s Python wrapper, if it is the CPU wrapper this expects."""
    call = getattr(kernel, "current_callable", None)
    module = getattr(getattr(call, "__func__", call), "__globals__", None)
    if not module or "empty_strided_cpu" not in module:
        return None
    return module


def _recorders(kernel: Callable[..., Any], module: dict) -> list[_Recorder] | None:
    """The wrapper's C++ kernels, each behind a :class:`_Recorder`, in the order its ``call``
    calls them; None where ``call`` does anything but unpack sizes, allocate, call them and
    return nothing (then it is called from Python)."""
    call = kernel.current_callable
    try:
        source = textwrap.dedent(inspect.getsource(getattr(call, "__func__", call)))
        (function,) = ast.parse(source).body
    except (OSError, TypeError, ValueError, SyntaxError):
        return None
    names = []
    for statement in function.body:
        kind = _statement_kind(statement)
        if kind is None:
            return None
        if kind == "call":
            names.append(statement.value.func.id)
    if not names:
        return None
    recorders = []
    for name in names:
        target = module.get(name)
        if not isinstance(target, _Recorder):
            library = getattr(getattr(target, "__self__", None), "__file__", None)
            if getattr(target, "__name__", None) != "kernel" or not str(library).endswith(".so"):
                return None
            target = module[name] = _Recorder(target, library)
        recorders.append(target)
    return recorders


_ALLOCATE = {"empty_strided_cpu", "reinterpret_tensor"}


def _statement_kind(node: ast.stmt) -> str | None:
    """What a statement of the wrapper's ``call`` is: ``"call"`` (a C++ kernel by name),
    ``"other"`` (unpacking, sizes, allocation, del, return nothing), None (anything else)."""
    if isinstance(node, ast.Delete):
        return "other"
    if isinstance(node, ast.Return):
        value = node.value
        empty = isinstance(value, (ast.Tuple, ast.List)) and not value.elts
        return "other" if value is None or empty else None
    if isinstance(node, ast.Assign):
        value = node.value
        if isinstance(value, ast.Name):
            return "other"  # the unpacking of args, or a buffer reused under another name
        if isinstance(value, ast.Subscript) and isinstance(value.value, ast.Name):
            return "other"  # a size from a .size() tuple
        if isinstance(value, ast.Call):
            func = value.func
            if isinstance(func, ast.Name) and func.id in _ALLOCATE:
                return "other"
            if isinstance(func, ast.Attribute) and func.attr in ("size", "stride"):
                return "other"
        return None
    if isinstance(node, ast.Expr) and isinstance(node.value, ast.Call):
        func = node.value.func
        if isinstance(func, ast.Attribute) and func.attr == "clear":
            return "other"  # args.clear()
        if isinstance(func, ast.Name) and func.id.startswith("cpp_"):
            return "call"
    return None


class _Replay:
    """Recorded kernel calls, made ``times`` times over from C++ with the GIL released.

    The calls hold pointers: into the block's arguments (its tensors), and into the buffers
    and constants of the wrapper, which stay. Given other tensors of the same layouts (the
    next block's draws, say), :meth:`moved_to` rewrites the pointers into the arguments, so
    the next block replays without a call from Python. A pointer that falls in no argument,
    or in several, stays as recorded; where one falls in several, the replay only runs on the
    very tensors it was recorded on.
    """

    def __init__(
        self,
        library: Any,
        functions: list[int],
        flat: list[int],
        args: Sequence[Any],
        source: tuple[list[str], list[list[str]]],
    ) -> None:
        self.calls = (ctypes.c_void_p * len(functions))(*functions)
        self.args = (ctypes.c_int64 * len(flat))(*flat)
        self.library = library
        # The wrapper's buffers and constants it points into, kept alive, with the position of
        # each pointer into them.
        self.keep: list[torch.Tensor] = []
        self.kept_at: list[int] = []
        self.layout, self.pointers = _layout(args), _pointers(args)
        # (position in the flat arguments, argument, offset into it) of every pointer into
        # exactly one argument; None: some pointer falls in several.
        self.moves: list[tuple[int, int, int]] | None = []
        self.libraries, self.kinds = source  # each call's kernel library and parameter kinds

    def locate(self, position: int, pointer: int, args: Sequence[Any]) -> bool:
        """Note where ``pointer`` (at ``position``) falls among ``args``; whether it does."""
        inside = [
            i
            for i, a in enumerate(args)
            if isinstance(a, torch.Tensor) and 0 <= pointer - a.data_ptr() < _span(a)
        ]
        if len(inside) > 1:
            self.moves = None
        elif inside and self.moves is not None:
            self.moves.append((position, inside[0], pointer - args[inside[0]].data_ptr()))
        return bool(inside)

    def moved_to(self, args: Sequence[Any]) -> bool:
        """Whether the replay runs on ``args``: the tensors it was recorded on, or tensors
        of the same layouts (then its pointers into them are rewritten)."""
        pointers = _pointers(args)
        if pointers == self.pointers:
            return self.layout == _layout(args)
        if self.moves is None or self.layout != _layout(args):
            return False
        for position, i, offset in self.moves:
            self.args[position] = pointers[i] + offset
        self.pointers = pointers
        return True

    def __call__(self, times: int) -> None:
        error = ctypes.create_string_buffer(512)
        if self.library.replay(self.calls, self.args, times, error, len(error)):
            raise RuntimeError(error.value.decode(errors="replace"))

    def described(self, buffers: Sequence[torch.Tensor]) -> Calls | None:
        """These calls with every pointer named: into an argument, into one of the wrapper's
        scratch ``buffers``, or into a constant of its (whose bytes it keeps); None where a
        pointer falls in several arguments."""
        if self.moves is None:
            return None
        slots: list[tuple] = [("int", int(v)) for v in self.args]
        for position, i, offset in self.moves:
            slots[position] = ("arg", i, offset)
        sizes = [b.untyped_storage().nbytes() for b in buffers]
        constants: list[torch.Tensor] = []
        for position, tensor in zip(self.kept_at, self.keep, strict=True):
            pointer = tensor.data_ptr()
            inside = [
                j for j, b in enumerate(buffers) if 0 <= pointer - b.data_ptr() < max(sizes[j], 1)
            ]
            if inside:
                slots[position] = ("buffer", inside[0], pointer - buffers[inside[0]].data_ptr())
            else:
                slots[position] = ("constant", len(constants), 0)
                constants.append(_bytes(tensor))
        return Calls(
            self.libraries,
            self.kinds,
            slots,
            sizes,
            constants,
            self.library._name,
            repr(self.layout),
        )


def _replay(
    recorded: list[tuple[_Recorder, tuple]], expected: int, block_args: Sequence[Any]
) -> _Replay | None:
    """The recorded kernel calls of one call of the wrapper on ``block_args``, to replay from
    C++; None where an argument is neither a tensor nor an int (then Python calls)."""
    if len(recorded) != expected:
        return None
    kinds, flat, tensors = [], [], []
    for _, args in recorded:
        kind = []
        for arg in args:
            if isinstance(arg, torch.Tensor):
                kind.append("void*")
                tensors.append((len(flat), arg))
                flat.append(arg.data_ptr())
            elif isinstance(arg, int) and not isinstance(arg, bool):
                kind.append("int64_t")
                flat.append(arg)
            else:
                return None
        kinds.append(kind)
    library = _loop_library(kinds)
    if library is None:
        return None
    functions = [
        ctypes.cast(ctypes.CDLL(recorder.library).kernel, ctypes.c_void_p).value
        for recorder, _ in recorded
    ]
    libraries = [recorder.library for recorder, _ in recorded]
    replay = _Replay(library, functions, flat, block_args, (libraries, kinds))
    for position, tensor in tensors:
        if not replay.locate(position, tensor.data_ptr(), block_args):
            replay.keep.append(tensor)  # a buffer or constant of the wrapper's
            replay.kept_at.append(position)
    return replay


def _bytes(tensor: torch.Tensor) -> torch.Tensor:
    """A copy of the bytes ``tensor`` spans, from its first element on."""
    storage = tensor.untyped_storage()
    start = tensor.data_ptr() - storage.data_ptr()
    whole = torch.empty(0, dtype=torch.uint8, device=tensor.device).set_(storage)
    return whole[start : start + _span(tensor)].clone()


@dataclasses.dataclass
class Calls:
    """A block's recorded kernel calls with their pointers named, not numbered, so that they
    replay on other tensors of the same layouts, in another process too (stored:
    :mod:`~hysteretic_torchrl.engine.private.block_store`).

    Attributes:
        libraries: each call's kernel library (a ``kernel`` function in a shared library).
        kinds: each call's parameter kinds (``void*`` or ``int64_t``).
        slots: each flat argument: ``("int", value)``, ``("arg", i, offset)`` (into the
            block's ``i``-th argument), ``("buffer", j, offset)`` (a scratch buffer of the
            wrapper's) or ``("constant", k, offset)``.
        buffers: the scratch buffers' sizes in bytes.
        constants: the bytes of the wrapper's constants (uint8 tensors).
        loop: the library of the C++ loop that replays the calls.
        layout: the arguments' layouts the calls were recorded on (``repr``).
    """

    libraries: list[str]
    kinds: list[list[str]]
    slots: list[tuple]
    buffers: list[int]
    constants: list[torch.Tensor]
    loop: str
    layout: str

    def bind(self, args: Sequence[Any]) -> _Replay:
        """The calls on ``args`` (of the recorded layouts), with scratch buffers of their
        own."""
        if repr(_layout(args)) != self.layout:
            raise ValueError("stored calls bound to arguments of other layouts")
        library = _loop_library(self.kinds, self.loop)
        if library is None:
            raise RuntimeError(f"the replay loop {self.loop} does not load")
        functions = [
            ctypes.cast(ctypes.CDLL(p).kernel, ctypes.c_void_p).value for p in self.libraries
        ]
        device = next(a.device for a in args if isinstance(a, torch.Tensor))
        buffers = [torch.empty(n, dtype=torch.uint8, device=device) for n in self.buffers]
        constants = [c.to(device) for c in self.constants]
        flat = []
        for slot in self.slots:
            kind = slot[0]
            if kind == "int":
                flat.append(slot[1])
            elif kind == "arg":
                flat.append(args[slot[1]].data_ptr() + slot[2])
            else:
                held = buffers if kind == "buffer" else constants
                flat.append(held[slot[1]].data_ptr() + slot[2])
        replay = _Replay(library, functions, flat, args, (self.libraries, self.kinds))
        replay.moves = [(p, s[1], s[2]) for p, s in enumerate(self.slots) if s[0] == "arg"]
        replay.keep = buffers + constants
        return replay


def _loop_library(kinds: list[list[str]], path: str | None = None) -> Any | None:
    """The compiled C++ loop for calls of these parameter kinds (built once, kept on disk by
    Inductor's code cache; ``path``: loaded from this library, built before); None where it
    cannot be built."""
    typedefs, calls, at = [], [], 0
    for i, kind in enumerate(kinds):
        typedefs.append(f"    typedef void (*kernel_{i})({', '.join(kind)});")
        values = []
        for k in kind:
            values.append(f"reinterpret_cast<void*>(args[{at}])" if k == "void*" else f"args[{at}]")
            at += 1
        calls.append(f"            reinterpret_cast<kernel_{i}>(calls[{i}])({', '.join(values)});")
    source = _LOOP.format(typedefs="\n".join(typedefs), calls="\n".join(calls))
    with _LOCK:
        if source not in _LOOPS:
            try:
                if path is None:
                    from torch._inductor.codecache import CppCodeCache

                    library = CppCodeCache.load(source)
                else:
                    try:
                        library = ctypes.CDLL(path)
                    except OSError:  # gone: not kept as unbuildable
                        return None
                library.replay.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64]
                library.replay.argtypes += [ctypes.c_char_p, ctypes.c_int64]
                library.replay.restype = ctypes.c_int
            except Exception:  # no compiler, say: the wrapper is called from Python
                library = None
            _LOOPS[source] = library
        return _LOOPS[source]
