"""One BLAS thread for our own processes unless the user asked for more."""

import os
import sys

# The matrices are small (D = 200 features): on a shared machine OpenBLAS's further threads spin
# against the other processes and slow a fit down (measured in docs/speed.md).
THREAD_VARIABLES = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')


def limit_blas_threads() -> bool:
    """
    Limit numpy's and scipy's BLAS to one thread, unless a *_NUM_THREADS variable is set.

    For executables (``cvf``, ``trainer_node``), not for library imports: the limit is process
    wide. The variables are set to 1 in this process's environment, so that the processes it
    starts (the fit's workers) start with one thread too, and numpy, if imported later, reads
    them; a BLAS already loaded is limited through threadpoolctl. Returns whether the limit
    was applied.
    """
    if any(name in os.environ for name in THREAD_VARIABLES):
        return False
    for name in THREAD_VARIABLES:
        os.environ[name] = '1'
    if 'numpy' in sys.modules:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            return True
        import scipy.linalg  # noqa: F401  (loaded too: the limit applies to loaded libraries)
        threadpool_limits(limits=1, user_api='blas')
    return True
