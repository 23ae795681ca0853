"""arcpose's service: the sequencer, the job store, the REST API and the ``arcpose`` command.

The numerical work of a calibration is on small matrices (tens of columns, a few thousand rows),
where a multi-threaded BLAS is slower than one thread, and its threads compete for the cores with
the device loops and the API. So, unless the environment already says otherwise, the service asks
numpy's BLAS for one thread. This must run before numpy is first imported, which is why it sits
here, in the package every entry point imports first (``arcpose``, ``python -m service...``).
"""

import os

__version__ = "0.1.0"

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
