"""Thread settings of our processes. Call before numpy or torch is imported: BLAS and OpenMP read them at load.

On 2 shared cores, threaded BLAS on the MDP's small arrays (the 600 x 600 pile distances of a reset) is several
times slower, not faster, and idle OpenMP threads that spin-wait steal the cores: with other processes busy, a
2-thread PPO update ran 15-20x slower with OpenMP's default active waiting (bench.learner: 125-145 vs 2,450-2,500
samples/s, load ~3.5), and without MKL_NUM_THREADS=1 the last update of a run repeatedly took 10-100x its normal
time. torch's own thread count is still set by each entry point (torch.set_num_threads overrides at run time).
"""

import os

BLAS_THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_thread(force: bool = True) -> None:
    """Actors, workers, tests, benches: one BLAS/OpenMP thread (`force=False` keeps what the user set)."""
    for var in BLAS_THREADS:
        if force:
            os.environ[var] = "1"
        else:
            os.environ.setdefault(var, "1")


def learner_threads() -> None:
    """Learners (torch may use several threads): passive OpenMP waiting, one BLAS thread; user settings win."""
    for var, val in (("OMP_WAIT_POLICY", "PASSIVE"), ("OPENBLAS_NUM_THREADS", "1"), ("MKL_NUM_THREADS", "1")):
        os.environ.setdefault(var, val)
