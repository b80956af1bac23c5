"""assistlab: shared-autonomy studies on a modal-control grid world.

The pure engine lives in :mod:`server.engine`; the web study, training jobs,
admin tools and bots are thin adapters around it.
"""

import os as _os

# One BLAS thread unless the operator says otherwise. The engine's matrices are tiny
# (11 features, 5 inputs); with OpenBLAS's default pool on a 2-core machine each
# L-BFGS step waited ~1 ms on a spinning second thread: a 3-round simulation spent
# 6 of its 12 s there. Must run before numpy is first imported to take effect.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
