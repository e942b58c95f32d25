"""How long torch's OpenMP threads busy-wait after a parallel op — set before torch is imported.

torch's CPU wheel uses GNU OpenMP (libgomp). Between two parallel regions its worker threads spin
(``GOMP_SPINCOUNT`` iterations of a PAUSE loop, 300 000 by default: milliseconds on this CPU) before they
sleep. Inference alternates torch ops with OpenGL rendering, whose llvmpipe rasteriser threads need the
same cores: a spinning OpenMP thread takes one of them for most of a 4-view render (``perf``: a quarter
of a tracking step's CPU time was libgomp; a 50 µs torch op before a render made the render ~2 ms
slower). A short spin keeps torch's back-to-back ops fast and hands the cores to the renderer sooner.

libgomp reads its environment once, when torch loads it, so :func:`prefer_short_openmp_spin` must run
before ``import torch``: entry points (the node, the CLIs) call it first thing. A setting of the
user's (``GOMP_SPINCOUNT`` or ``OMP_WAIT_POLICY``) is left alone. No torch import here.
"""
from __future__ import annotations

import os
import sys

SHORT_SPIN_COUNT = 10_000  # PAUSE iterations: well under a millisecond


def prefer_short_openmp_spin(environ: dict | None = None) -> bool:
    """Set ``GOMP_SPINCOUNT`` to :data:`SHORT_SPIN_COUNT` unless the user chose a policy or torch is loaded.

    Returns True when it was set. ``environ``: the mapping to change (default ``os.environ``; child
    processes inherit it).
    """
    env = os.environ if environ is None else environ
    if "GOMP_SPINCOUNT" in env or "OMP_WAIT_POLICY" in env:
        return False
    if environ is None and "torch" in sys.modules:  # too late for this process: libgomp has read it
        return False
    env["GOMP_SPINCOUNT"] = str(SHORT_SPIN_COUNT)
    return True
