"""Imported by a local cluster's fork server only (``scheduler.FORK_SERVER_PRELOAD``): numba's
typing and lowering registries loaded there once (0.56 s: the first use of numba in a process
imports numba.np and, for its BLAS check, scipy.linalg), so that each forked worker loads its
first cached kernel in ~10 ms instead of paying that again. Reads no setting of ours."""

from numba.core.registry import cpu_target

cpu_target.typing_context.refresh()
cpu_target.target_context.refresh()
