"""Shorter first compiles of the kernels: numba's copy of an inlined function, in one pass.

The kernels inline their right-hand side, RK4 stages and mesh position into each caller
(core.jit's ``inlined``). numba 0.68 copies an inlined callee's IR block by block, each
block with a memo of its own, so every block's copy carries a copy of the whole variable
scope: blocks x variables, which made most of a first compile (numba issue 8989). Copied
in one deepcopy (one memo), the scope and its variables are copied once: the same IR, so
the same machine code (the kernels' outputs came out bit for bit those of numba's own copy,
single-pair and lanes), and a shorter compile: the twin's kernel 57 -> 39 s, the lane
kernel 62 -> 52 s on a quiet machine (empty cache, one after the other).

Where numba's source reads otherwise (another version), numba is left as it is.
"""

from __future__ import annotations

import inspect
import re
import textwrap

from numba.core import inline_closurecall

# numba 0.68's InlineWorker.inline_ir copies the callee like this
_BLOCK_BY_BLOCK = re.compile(
    r"( +)kernel_copy\.blocks = \{\}\n"
    r"\1for block_label, block in the_ir\.blocks\.items\(\):\n"
    r"\1    new_block = copy\.deepcopy\(the_ir\.blocks\[block_label\]\)\n"
    r"\1    kernel_copy\.blocks\[block_label\] = new_block\n")


def copy_inlined_ir_in_one_pass() -> bool:
    """Replace numba's block-by-block copy of an inlined callee by one deepcopy of its
    blocks; returns whether numba now copies so (False: its source was not the expected)."""
    worker = inline_closurecall.InlineWorker
    if getattr(worker.inline_ir, "one_pass_copy", False):
        return True
    try:
        source = textwrap.dedent(inspect.getsource(worker.inline_ir))
    except (OSError, TypeError):  # no source to read: numba's own copy
        return False
    patched, found = _BLOCK_BY_BLOCK.subn(r"\1kernel_copy.blocks = copy.deepcopy(the_ir.blocks)\n", source)
    if found != 1:
        return False
    space: dict = {}
    exec(compile(patched, inline_closurecall.__file__, "exec"), vars(inline_closurecall), space)
    space["inline_ir"].one_pass_copy = True
    space["inline_ir"].numbas_own = worker.inline_ir  # for the test that compares the two
    worker.inline_ir = space["inline_ir"]
    return True


ONE_PASS = copy_inlined_ir_in_one_pass()
