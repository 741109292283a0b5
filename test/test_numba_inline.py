"""numba_inline: numba copies an inlined function in one pass, and compiles the same code."""

import re

import numpy as np
from numba import njit
from numba.core import inline_closurecall

from gear_vibration import numba_inline


def _nested():
    """A fresh function that inlines a function that inlines another twice, with branches
    and loops (blocks of their own), as the kernels' right-hand side does."""
    @njit(inline="always")
    def inner(x, a):
        s = 0.0
        for i in range(a.shape[0]):
            s += a[i] * x if x > 0.0 else -a[i] * x * x
        return s

    @njit(inline="always")
    def middle(x, a):
        return inner(x, a) - 2.0 * inner(-x, a)

    @njit
    def outer(x, a):
        total = 0.0
        for k in range(3):
            total += middle(x + k, a)
        return total

    return outer


def _instructions(asm: str) -> list[str]:
    """The machine code's mnemonics and operands, without labels, symbols and comments."""
    lines = []
    for line in asm.splitlines():
        line = line.split("#")[0].strip()
        if line and not line.endswith(":") and not line.startswith("."):
            lines.append(re.sub(r"[_\w$.]*(outer|middle|inner)[_\w$.<>]*", "F", line))
    return lines


def test_the_pinned_numba_copies_an_inlined_function_in_one_pass():
    # requirements.txt pins numba: an upgrade that changes inline_ir shows here, not as a
    # first compile that silently takes a minute longer again
    assert numba_inline.ONE_PASS
    assert inline_closurecall.InlineWorker.inline_ir.one_pass_copy


def test_the_one_pass_copy_compiles_the_same_machine_code_as_numbas_own():
    worker = inline_closurecall.InlineWorker
    one_pass = worker.inline_ir
    a = np.linspace(-1.0, 2.0, 7)
    compiled = {}
    try:
        for name, inline_ir in (("numba's", one_pass.numbas_own), ("one pass", one_pass)):
            worker.inline_ir = inline_ir
            f = _nested()
            compiled[name] = (f(0.7, a), _instructions(f.inspect_asm(f.signatures[0])))
    finally:
        worker.inline_ir = one_pass
    (value_own, asm_own), (value_one, asm_one) = compiled["numba's"], compiled["one pass"]
    assert value_own == value_one
    assert len(asm_own) > 50 and asm_own == asm_one
