"""formation-gcs: CLI and orchestration (fleet, agents, transport, logging, analysis)."""

import os as _os

# One BLAS thread in every process of ours, set before numpy loads OpenBLAS (an explicit setting
# of the user's is kept). Our matrices are small (21x21 to 175x55): split across threads they
# wait on each other, and beside any other load they spin. A 24x24 matrix exponential of the
# autopilot model (core.dmpc_model.discretise, each tick) took 7.9 ms with two threads and
# 0.14 ms with one. `gcs plan --from M --to A --autopilot-model prior` went from 12.4 to 4.3 s of
# CPU (with `--vehicle-model arducopter` 11.9 -> 6.5 s), with the same results to the bit.
# Nothing of ours gains from BLAS threads.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_name, "1")

__version__ = "0.1.0"
