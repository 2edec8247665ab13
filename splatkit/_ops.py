"""Custom ops that cost little to call.

Each op is registered with ``torch.library`` (so it works under ``torch.compile`` and passes
``opcheck``), but in eager mode it is called through a plain ``torch.autograd.Function`` over the
same implementation, ``setup_context`` and backward: the dispatcher's Python path cost 25-80 us
per call on a 2-core CPU (growing with the argument count), the Function about 6 us, and a
rasterization makes three such calls.
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch._subclasses.fake_tensor import is_fake


def _tracing(first: Any) -> bool:
    """Under torch.compile / export / AOT tracing, where only the registered op may be called."""
    if type(first) is torch.Tensor:  # a plain tensor is never fake (is_fake costs ~1.6 us a call)
        return torch.compiler.is_compiling()
    return torch.compiler.is_compiling() or (isinstance(first, torch.Tensor) and is_fake(first))


def _check_plain(name: str) -> None:
    """Refuses torch.func transforms: the implementations need real tensors' data pointers."""
    if torch._C._are_functorch_transforms_active():
        raise ValueError(f"{name}: torch.func transforms (grad, vmap, ...) are not supported; use torch.autograd")


def define(name: str, impl: Callable, fake: Callable, setup_context: Callable, backward: Callable) -> Callable:
    """Registers ``impl`` (type-annotated, no mutation) as the custom op ``name`` with its fake
    (meta) implementation and autograd formula; returns the callable to use, with the registered
    op as its ``.op`` attribute."""
    op = torch.library.custom_op(name, mutates_args=())(impl)
    op.register_fake(fake)
    op.register_autograd(backward, setup_context=setup_context)

    def forward(ctx: Any, *args: Any) -> Any:
        out = impl(*args)
        setup_context(ctx, args, out)
        ctx.n_args = len(args)  # defaulted trailing arguments get no gradient slot
        return out

    def backward_(ctx: Any, *grads: Any) -> Any:
        if torch.is_grad_enabled():  # create_graph=True: the gradients would be constants, silently
            raise RuntimeError(f"{name}: double backward (create_graph=True) is not supported; the backward "
                               "kernels have no derivative of their own")
        return tuple(backward(ctx, *grads))[: ctx.n_args]

    # Named after the op, so that profiles and autograd graphs show "splatkit_composite" and
    # "splatkit_compositeBackward" (the backward node's name is fixed when the class is made).
    Eager = type(name.replace("::", "_"), (torch.autograd.Function,),
                 {"forward": staticmethod(forward), "backward": staticmethod(backward_)})

    # The C entry point itself: Function.apply's Python wrapper adds ~1 us per argument
    # (functorch bookkeeping; these ops do not support torch.func anyway, see _check_plain).
    return _dispatch(name, op, impl, super(torch.autograd.Function, Eager).apply)


def define_plain(name: str, impl: Callable, fake: Callable) -> Callable:
    """Registers ``impl`` as the custom op ``name`` without autograd (backward passes, binning), so
    that torch.compile traces it as one opaque op; called directly in eager mode."""
    op = torch.library.custom_op(name, mutates_args=())(impl)
    op.register_fake(fake)
    return _dispatch(name, op, impl, impl)


def _dispatch(name: str, op: Any, impl: Callable, eager: Callable) -> Callable:
    """The op's callable: the registered op while tracing, ``eager`` otherwise; ``.op`` is the op."""

    def call(*args: Any) -> Any:
        if _tracing(args[0]):
            return op(*args)
        _check_plain(name)
        return eager(*args)

    call.op = op
    call.__name__ = call.__qualname__ = impl.__name__
    call.__doc__ = impl.__doc__
    return call
