"""vdse stage tire_force_rls: pure core in core.py, the Zenoh process wrapper in service.py.

Single-threaded BLAS by default (before numpy is imported): the cores do tiny (3x3) linear algebra,
where a multi-threaded OpenBLAS spins its threads and makes a step ~5x slower on a busy 2-core host.
Set OPENBLAS_NUM_THREADS yourself to override."""
import os as _os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")
