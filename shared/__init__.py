"""mrrctl's pure core.

Its numerics are small matrices, many of them inside real-time loops: the BLAS under numpy and scipy
(OpenBLAS) runs on one thread in every process that imports this package, and in the processes it
starts (OPENBLAS_NUM_THREADS, unless already set). A second BLAS thread only spins against the
loops and the other services; on a loaded 2-core machine it made the excitation design 39x slower
(168 s against 4.3 s)."""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # read when numpy or scipy loads OpenBLAS
