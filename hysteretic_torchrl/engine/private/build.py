"""The native path's build: a block of steps traced (``make_fx``), compiled by Inductor into
one kernel that writes its inputs in place, and called without ``torch.compile``'s per-call
guards (:class:`~hysteretic_torchrl.engine.private.native.CompiledBlock`), its calls kept on
disk (:mod:`~hysteretic_torchrl.engine.private.block_store`).

Private torch, reached only through :func:`hysteretic_torchrl.engine.private.compiler`.
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
import sys
from collections.abc import Callable
from functools import partial
from typing import Any

import torch
import torch._inductor
import torch.utils._pytree as pytree
from torch._guards import TracingContext, tracing
from torch._inductor import config as inductor_config
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.fx.experimental.proxy_tensor import make_fx
from torch.fx.experimental.symbolic_shapes import ShapeEnv

from hysteretic_torchrl.engine.private import block_store
from hysteretic_torchrl.engine.private.native import CompiledBlock, _layout, _span


def inductor_cxx() -> str:
    """The C++ compiler Inductor builds with (its own lookup; where that moved in another
    release, the name its config gives)."""
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler

        return get_cpp_compiler()
    except Exception:  # moved, or no compiler found: any type
        return str(inductor_config.cpp.cxx)


@functools.cache
def isa_options() -> dict[str, Any]:
    """Inductor's options that skip its vector ISA probes where the C++ compiler takes every
    ISA's flags that the CPU lists. On a fresh Inductor cache the probes (a build and a fresh
    process per ISA, one after the other) cost 10-12 s of a first run's build on a 2-core
    machine (benchmarks/README.md, "The first run"); what they guard against, a torch built
    without the ISA's Sleef routines, cannot happen on the official builds of the tested
    releases, and every block is checked against the eager steps at its first call."""
    if platform.machine() not in ("x86_64", "AMD64") or sys.platform != "linux":
        return {}
    try:
        from torch._inductor import cpu_vec_isa

        cpu = set(cpu_vec_isa.x86_isa_checker())
        isas = [i for i in cpu_vec_isa.supported_vec_isa_list if set(str(i).split()) <= cpu]
        flags = " ".join(isa.build_arch_flags() for isa in isas).split()
        done = subprocess.run(
            [inductor_cxx(), *flags, "-x", "c++", "-c", "-", "-o", os.devnull],
            input="int main() { return 0; }\n",
            capture_output=True,
            text=True,
            timeout=60,
        )
    except Exception:  # moved, no compiler, a timeout: Inductor probes as it would
        return {}
    return {"cpp.vec_isa_ok": True} if isas and done.returncode == 0 else {}


def compile_block(
    block: Callable[..., Any],
    args: tuple,
    leaves: list,
    options: dict[str, Any],
    store: bool = True,
    announce: Callable[[], None] | None = None,
) -> tuple[CompiledBlock, str | None]:
    """``block(*args)`` traced once (``make_fx``, on copies: the trace runs the writes) and
    compiled by Inductor with ``options`` into one kernel that writes its inputs in place and
    returns nothing; with ``store``, loaded from the block store where an earlier run kept it.
    ``leaves``: ``args``' leaves in the order the kernel takes them (checked against
    pytree's). ``announce()`` is called before Inductor builds. Returns the block and its
    stored name (None without ``store``). The trace holds for inputs shaped like ``args``,
    and the tensors of the modules it read (the rates, the env's tables) are the kernel's:
    the same tensors at every call."""
    flat, in_spec = pytree.tree_flatten(args)
    if len(flat) != len(leaves) or any(a is not b for a, b in zip(flat, leaves, strict=False)):
        # the kernel's arguments are in pytree's order, which the caller reproduces
        raise TypeError("a block's arguments hold a container the engine does not know")

    def flat_block(*flat: torch.Tensor) -> list:
        return block(*pytree.tree_unflatten(list(flat), in_spec))

    copies = [x.clone() if isinstance(x, torch.Tensor) else x for x in leaves]
    # Inductor's graph cache keys on a shape env, which a make_fx graph lacks: compiled in a
    # tracing context that holds one, a later run of the same graph loads the kernel from
    # disk instead of building it again. Traced in it too, make_fx takes its nodes' fake
    # values from the context's mode instead of building a mode per node (each one captures
    # the Python stack, which is slow).
    context = TracingContext(FakeTensorMode(shape_env=ShapeEnv()))
    with tracing(context):
        graph = make_fx(flat_block)(*copies)
    tables = _lift_tensors(graph, leaves)
    leaves = [*leaves, *tables]
    options = {"size_asserts": False, **isa_options(), **options}
    name = block_store.key(graph, leaves, options) if store else None
    stored = None if name is None else block_store.load(name)
    if stored is not None:  # compiled by an earlier run: its calls, without Inductor
        return CompiledBlock(None, calls=stored, tables=tables), name
    if announce is not None:
        announce()
    # Static fakes of the real inputs (the mode keeps which of them share memory): handed
    # real tensors, torch 2.14 makes some sizes symbols that its wrapper never assigns with
    # size_asserts off (NameError: name 's26' is not defined).
    mode = context.fake_mode
    fakes = [mode.from_tensor(x, static_shapes=True) if isinstance(x, torch.Tensor) else x
             for x in leaves]  # fmt: skip
    with inductor_config.patch(options), tracing(context):
        kernel = torch._inductor.compile(graph, fakes)
    described = None if name is None else partial(block_store.save, name)
    return CompiledBlock(kernel, described, tables=tables), name


def _lift_tensors(graph: torch.fx.GraphModule, leaves: list) -> list[torch.Tensor]:
    """Make the tensors ``graph`` read from the modules (the env's tables, the learners'
    rates: ``get_attr`` nodes) trailing inputs of it, and return them. The kernel then reads
    them from its arguments, not from its code: parts of a team that differ only in them (a
    game each, a sweep's points) share one graph, so one compile and one stored block. A
    tensor read at several steps of a block is one input; one whose memory overlaps another's
    stays a constant (a replayed pointer must fall in one argument)."""
    nodes = [n for n in graph.graph.nodes if n.op == "get_attr"]
    values = [functools.reduce(getattr, n.target.split("."), graph) for n in nodes]

    def key(x: Any) -> tuple | None:
        return (x.data_ptr(), _layout([x])) if isinstance(x, torch.Tensor) and x.numel() else None

    def span(x: torch.Tensor) -> tuple[int, int]:
        return x.data_ptr(), x.data_ptr() + _span(x)

    tables = {key(v): v for v in values if key(v) is not None}
    others = [span(x) for x in leaves if isinstance(x, torch.Tensor)]
    spans = [span(v) for v in tables.values()]

    def alone(x: torch.Tensor) -> bool:  # overlaps no other table (but itself) and no leaf
        a, b = span(x)
        touches = [p < b and a < q for p, q in spans + others]
        return sum(touches[: len(spans)]) == 1 and not any(touches[len(spans) :])

    lifted = {k: v for k, v in tables.items() if alone(v)}
    inputs: dict[tuple, torch.fx.Node] = {}
    after = [n for n in graph.graph.nodes if n.op == "placeholder"][-1]
    for node, value in zip(nodes, values, strict=True):
        k = key(value)
        if k not in lifted:
            continue
        if k not in inputs:
            with graph.graph.inserting_after(after):
                after = inputs[k] = graph.graph.placeholder(f"table_{len(inputs)}")
            after.meta.update(node.meta)
        node.replace_all_uses_with(inputs[k])
        graph.graph.erase_node(node)
    graph.recompile()
    return [lifted[k] for k in inputs]
