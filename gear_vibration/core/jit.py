"""The compile options every kernel function shares: ``@compiled`` and ``@inlined``.

* cache: compiled once per machine (and per change of the source), not per process;
* nogil: the node's executor thread runs Python beside a running kernel;
* error_model numpy: a division by zero gives inf or nan, caught by the blow-up check,
  instead of raising from the middle of a step;
* no NRT: the kernel allocates nothing, so it needs no reference counting;
* fastmath "contract" only: a * b + c may become one fused multiply-add, rounded once
  instead of twice (as accurate or better, and fewer instructions on the critical path).
  Nothing that assumes finite numbers or reorders sums: the blow-up check relies on nan
  and inf, and the results stay at rounding level of the plain evaluation.

Small functions are ``compiled``: LLVM inlines them into their callers by itself. The ones
it would leave as calls in the step loop are ``inlined`` by numba into each caller: the
right-hand side, the RK4 stages, the mesh position and the pairs in contact, the centre
geometry and the backlash series, the force law and its load sharing, the event split and
the blow-up check. A call there costs more than its work: it passes every array as a
descriptor of several words, and every floating-point register is the caller's to save
across it (all of them are live in the middle of a stage). The machine code is the check
(``benchmarks/bench_kernel.py --calls``): the calls left in ``run_block`` are libm's exact
branches, the fault table, the part of a step after a mesh event and the sample, all behind
branches that a running healthy pair takes rarely or never. Letting LLVM leave the backlash
series, the force law, the load sharing, the event split and the blow-up check as calls made
a step 1.12 times as long (persistent processes taking turns, 500 rounds; docs/performance.md).
The rest of a step split at a mesh event stays a call (``kernel.rest_of_step``): it runs
twice a mesh period, and a second inlined copy of the RK4 stages took the first compile
from 40 s to 140 s of CPU. Numba inlines by copying the callee's IR at each call site, so
inlining everything (nested) made the first compile take minutes; this split takes about
40 s on a quiet machine (numba copies an inlined function in one pass: ``numba_inline``).
"""

from numba import njit

from .. import numba_inline  # noqa: F401 (imported for its effect: shorter first compiles)

_OPTIONS = dict(cache=True, nogil=True, error_model="numpy", _nrt=False, fastmath={"contract"})

compiled = njit(**_OPTIONS)
inlined = njit(**_OPTIONS, inline="always")
