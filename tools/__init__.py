"""bfly's command line and the tools behind it.

The numerics use small matrices: a multithreaded BLAS only adds contention on a shared
2-core lab PC (measured: synthesis 1.3 s single-threaded, up to 13-28 s with threads under
load), so the application pins BLAS to one thread unless the user says otherwise. This must
happen before NumPy is first imported, hence here.
"""
import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
