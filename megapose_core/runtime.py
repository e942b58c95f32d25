"""Torch runtime choices made on purpose: thread count and the bf16 fast path."""
from __future__ import annotations

import os

import torch


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def configure_runtime(num_threads: int | None = None) -> int:
    """Set torch's intra-op threads (default: ``$MEGAPOSE_NUM_THREADS`` or all cores) and numpy's BLAS to
    one thread (:func:`limit_blas_threads`); returns torch's count.

    A torch forward with as many threads as cores stalls badly when another process takes a core, so
    callers sharing the machine (a ROS node beside a camera driver) should pass fewer.
    """
    if num_threads is None:
        num_threads = int(os.environ.get("MEGAPOSE_NUM_THREADS", "0")) or (os.cpu_count() or 1)
    num_threads = max(1, int(num_threads))
    torch.set_num_threads(num_threads)
    limit_blas_threads()
    return num_threads


def limit_blas_threads() -> bool:
    """numpy's BLAS (OpenBLAS in its wheel) to one thread, unless the user set a thread count of their own
    (``BLAS_THREAD_VARIABLES``); True when it did. The package's numpy arrays are small (a few hundred points
    per object): a multi-threaded BLAS gains nothing there, while its threads, which spin after each call,
    take the cores that torch and the renderer need (a tracking step 2.1 ms instead of 1.35 ms on 2 cores
    when numpy is loaded before torch). threadpoolctl changes the loaded library at run time, so this works
    after numpy is imported."""
    if any(os.environ.get(name) for name in BLAS_THREAD_VARIABLES):
        return False
    from threadpoolctl import threadpool_limits
    threadpool_limits(limits=1, user_api="blas")
    return True


def cpu_has_fast_bf16() -> bool:
    """True where oneDNN runs bf16 natively (AVX512-BF16 or AMX), so bf16 autocast is a real speed-up."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except Exception:
        return False


def resolve_dtype(dtype: str, device: str | torch.device) -> torch.dtype | None:
    """Autocast dtype for "fp32" (None), "bf16" or "auto" (bf16 on CUDA and on CPUs with native bf16)."""
    if dtype == "fp32":
        return None
    if dtype == "bf16":
        return torch.bfloat16
    if dtype == "auto":
        if torch.device(device).type == "cuda":
            return torch.bfloat16
        return torch.bfloat16 if cpu_has_fast_bf16() else None
    raise ValueError(f"dtype must be 'fp32', 'bf16' or 'auto', got {dtype!r}")
