"""MPI for a distributed run: the world communicator, each rank's device, and how buffers travel.

``mpiexec -n K warpmag run SCENE`` starts K copies of the command; :func:`world` gives them the
communicator (``None`` for a run of one process, which then runs exactly as without MPI). Each
rank takes the GPU of its node-local rank (:func:`select_device`, before anything is allocated);
ranks without a GPU run on the CPU.

Buffers cross between ranks through host memory unless the MPI library can read device memory:
the MPI of PyPI's ``mpich`` wheel cannot. :func:`cuda_aware` asks the library
(``MPIX_Query_cuda_support``, MPICH and Open MPI), and ``WARPMAG_MPI_CUDA_AWARE=1`` forces device
buffers (``0`` forbids them); forcing them with a library that says it cannot is refused.
"""

from __future__ import annotations

import ctypes
import os

__all__ = ["DistributedError", "world", "launched_by_mpiexec", "node_local_rank", "select_device", "cuda_aware", "use_device_buffers", "abort"]

_LAUNCHER_VARS = ("PMI_RANK", "PMI_SIZE", "PMIX_RANK", "OMPI_COMM_WORLD_SIZE", "MPI_LOCALNRANKS", "HYDRA_CONTROL_FD", "SLURM_STEP_NUM_TASKS")


class DistributedError(RuntimeError):
    """A distributed run cannot start or go on (no MPI library, a device the ranks cannot share)."""


def launched_by_mpiexec() -> bool:
    """Whether an MPI launcher (mpiexec, mpirun, srun) started this process."""
    return any(v in os.environ for v in _LAUNCHER_VARS)


def world():
    """``MPI.COMM_WORLD`` when this process is one of several MPI ranks, else ``None``.

    Raises:
        DistributedError: an MPI launcher started this process, but mpi4py finds no MPI library.
    """
    if not launched_by_mpiexec():
        return None
    try:
        from mpi4py import MPI
    except (ImportError, RuntimeError) as exc:  # mpi4py without a loadable libmpi raises RuntimeError
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DistributedError(
            f"started by an MPI launcher, but mpi4py cannot load an MPI library ({first}); install one "
            "(pip install 'warpmag[mpi]' brings MPICH) and launch with its mpiexec"
        ) from None
    comm = MPI.COMM_WORLD
    return comm if comm.Get_size() > 1 else None


def node_local_rank(comm) -> int:
    """This rank's index among the ranks of its node (``COMM_TYPE_SHARED`` split)."""
    from mpi4py import MPI

    local = comm.Split_type(MPI.COMM_TYPE_SHARED, key=comm.Get_rank())
    try:
        return local.Get_rank()
    finally:
        local.Free()


def select_device(name: str | None, comm) -> str:
    """This rank's Warp device: ``cuda`` (or ``None`` with GPUs present) takes GPU
    ``node-local rank mod GPUs``; ``cpu`` and ``cuda:K`` are taken as given."""
    import warp as wp

    wp.init()
    gpus = [d.alias for d in wp.get_cuda_devices()] if wp.is_cuda_available() else []
    key = None if name is None else str(name).strip().lower()
    if key == "cpu" or (key is None and not gpus):
        return "cpu"
    if key in (None, "cuda"):
        if not gpus:
            raise DistributedError("device 'cuda': no CUDA device is available on this rank's node (use --device cpu)")
        return gpus[node_local_rank(comm) % len(gpus)]
    return key


def _libmpi() -> ctypes.CDLL | None:
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({tok for line in f for tok in line.split() if "/libmpi" in tok and ".so" in tok})
    except OSError:
        return None
    for p in paths:
        try:
            return ctypes.CDLL(p)
        except OSError:
            continue
    return None


def cuda_aware() -> bool:
    """Whether the loaded MPI library reads and writes device memory (``MPIX_Query_cuda_support``;
    False where the library has no such query)."""
    lib = _libmpi()
    fn = getattr(lib, "MPIX_Query_cuda_support", None) if lib is not None else None
    if fn is None:
        return False
    fn.restype = ctypes.c_int
    return bool(fn())


def use_device_buffers(device: str) -> bool:
    """Whether this run hands device buffers to MPI: on a CUDA device whose MPI says it can, or
    when ``WARPMAG_MPI_CUDA_AWARE=1`` forces it (``0`` forbids it).

    Raises:
        DistributedError: ``WARPMAG_MPI_CUDA_AWARE`` is not 0 or 1, or it is 1 and the MPI
            library says it cannot read device memory.
    """
    flag = os.environ.get("WARPMAG_MPI_CUDA_AWARE", "").strip()
    if flag not in ("", "0", "1"):
        raise DistributedError(f"WARPMAG_MPI_CUDA_AWARE={flag!r}: allowed are 0 (host buffers) and 1 (device buffers)")
    if flag == "0":
        return False
    aware = cuda_aware()
    if flag == "1":
        if not aware:
            raise DistributedError(
                "WARPMAG_MPI_CUDA_AWARE=1, but this MPI library cannot read device memory (MPIX_Query_cuda_support "
                "says no; PyPI's mpich is not CUDA-aware): unset it to stage buffers through host memory"
            )
        return True
    return aware and device != "cpu"


def abort(comm, message: str, code: int = 1):
    """Print ``message`` (one line, naming this rank) and stop every rank of ``comm``."""
    import sys

    print(f"warpmag: error: rank {comm.Get_rank()} of {comm.Get_size()}: {message}", file=sys.stderr, flush=True)
    comm.Abort(code)
