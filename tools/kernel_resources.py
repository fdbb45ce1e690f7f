"""Registers and local memory (spills, local arrays) per thread of compiled Warp kernels (CUDA only).

Reads the driver's function attributes (cuFuncGetAttribute) of kernels already loaded on a CUDA
device: a kernel whose registers exceed 255 or that uses local memory runs latency-bound, which
is what to look at first when a kernel is far slower than its arithmetic.

Usage (after the kernels have been launched once on the device; benchmarks/bench_contacts.py does):
    from tools.kernel_resources import kernel_resources
    print(kernel_resources([kcontact.find_contact_candidates], "cuda:0"))
"""

from __future__ import annotations

import ctypes

import warp as wp

_ATTR = {"max_threads": 0, "shared_bytes": 1, "const_bytes": 2, "local_bytes": 3, "registers": 4}


def kernel_resources(kernels, device="cuda:0") -> list[dict]:
    """One dict per kernel: name, registers, local_bytes (per thread), shared_bytes, max_threads."""
    dev = wp.get_device(device)
    if not dev.is_cuda:
        return []
    cuda = ctypes.CDLL("libcuda.so.1")
    cuda.cuFuncGetAttribute.argtypes = [ctypes.POINTER(ctypes.c_int), ctypes.c_int, ctypes.c_void_p]
    rows = []
    with wp.ScopedDevice(dev):
        for k in kernels:
            k.module.load(dev)
            hooks = k.module.get_kernel_hooks(k, dev)
            row = {"kernel": k.key}
            for name, code in _ATTR.items():
                v = ctypes.c_int(-1)
                cuda.cuFuncGetAttribute(ctypes.byref(v), code, ctypes.c_void_p(hooks.forward))
                row[name] = int(v.value)
            rows.append(row)
    return rows


def format_resources(rows: list[dict]) -> str:
    lines = ["kernel | registers | local bytes | max threads/block"]
    lines += [f"{r['kernel']} | {r['registers']} | {r['local_bytes']} | {r['max_threads']}" for r in rows]
    return "\n".join(lines)
