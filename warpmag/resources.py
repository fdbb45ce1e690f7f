"""How much memory a run needs, worked out from its scene before anything is built.

``estimate_memory(scene, particles, device)`` adds up the arrays a
:class:`~warpmag.simulation.Simulation` allocates on its device (state and model per particle,
the contact stage's pair and history lists, the hash grids' points and cells, the magnetics
stage's per-particle fields, the far field's cell arrays and FFT lattice, selective mass
scaling) and the host memory the run takes (strewing, the frames and observables each frame
writes, the far field's kernel spectra), plus the final picture when it is rendered. It reads
only the scene: no strewing, no Warp allocation. The sizes follow the allocations in
``warpmag/stages/contacts.py``, ``warpmag/stages/magnetics.py``, ``warpmag/dipole.py`` and
``warpmag/lattice_fft.py``; ``tests/test_resources.py`` holds them to what a built simulation
really holds (within 3 %, in total and per particle), so a change there that grows the arrays
shows up. Contact lists that grow during a run (a pile denser than their defaults) are counted at
their default sizes.

``available_memory(device)`` is what the device can still give: on the CPU the kernel's
``MemAvailable`` (``/proc/meminfo``), lowered to a cgroup's memory limit and to the address-space
limit (``ulimit -v``) when those are smaller; on CUDA ``wp.get_device().free_memory`` (and the
host's for the host part). ``check_memory`` refuses a run whose estimate exceeds it, with both
numbers in the message (``warpmag run --dry-run`` prints the estimate and stops).
"""

from __future__ import annotations

import os
import resource
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["MemoryEstimate", "ResourceError", "estimate_memory", "available_memory", "check_memory", "format_bytes"]

# bytes of Warp's dtypes
_I32, _F32, _VEC3, _QUAT, _MAT33 = 4, 4, 12, 16, 36

# per particle, as allocated (see the module docstring for where)
_STATE = 6 * _VEC3 + _QUAT + _I32  # pos, vel, omega, moment, f, tau; quat; particle id
_MODEL = _VEC3 + 3 * _F32 + _VEC3  # axes; volume, mass, 1/mass; inertia
_MASS_SCALING = 2 * _F32 + _F32 + _VEC3  # scale, demand; mass_eff, inertia_eff
_MAGNETICS = _VEC3 + _VEC3 + _MAT33 + _F32 + _F32 + _QUAT  # demag, b_ext, g_ext, radius, rate_sq, moment_quat
_DIPOLE_NEAR = _I32 + 5 * _VEC3 + 2 * _MAT33 + 12 + _F32  # neighbour count, fields/forces, grads, cell (vec3i), zero radius
_HASH_POINT = 24  # wp.HashGrid.reserve(n): point cells and ids, 1.5 n each, twice for the radix sort
_HASH_CELL = 8  # cell start and end, int32 each
_RENDER_SAMPLE = 8 + 12  # per supersample: depth-sort key, colour (render/renderer.py)
_RENDER_PARTICLE = 48 + 64  # AABBs and splat rects/counts/offsets; the wp.Bvh's nodes (about 2 per particle)

# host bytes per particle (numpy), measured with tracemalloc over strewing, model building and
# a frame with its observables (tests/test_resources.py checks it)
_HOST_PER_PARTICLE = 900
_HOST_FIXED = 64 << 20  # Python, Warp, h5py and the kernel modules themselves


class ResourceError(RuntimeError):
    """A run that would need more memory than its device has (or one that cannot be built)."""


@dataclass
class MemoryEstimate:
    """Estimated peak memory of a run [bytes], by part.

    Attributes:
        device: bytes on the simulation device by part (``"particles"``, ``"contacts"``, ...).
        host: bytes in host memory by part.
        particles: the particle count the estimate is for.
        device_name: ``"cpu"`` or ``"cuda:K"``.
    """

    particles: int
    device_name: str
    device: dict = field(default_factory=dict)
    host: dict = field(default_factory=dict)

    @property
    def device_total(self) -> int:
        return int(sum(self.device.values()))

    @property
    def host_total(self) -> int:
        return int(sum(self.host.values()))

    @property
    def total(self) -> int:
        """Everything, device and host: what one machine needs when the device is the CPU."""
        return self.device_total + self.host_total

    def lines(self) -> list[str]:
        """One line per part, largest first, for ``warpmag run --dry-run``."""
        out = []
        where = "device (CPU memory)" if self.device_name == "cpu" else f"device {self.device_name}"
        for title, parts in ((where, self.device), ("host", self.host)):
            out.append(f"  {title}: {format_bytes(sum(parts.values()))}")
            for k, v in sorted(parts.items(), key=lambda kv: -kv[1]):
                if v:
                    out.append(f"    {k:22s} {format_bytes(v):>10s}")
        return out


def format_bytes(n: float) -> str:
    """``1536`` -> ``"1.5 KiB"``."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024.0 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} PiB"


def _a_max(scene) -> float:
    """The largest long semi-axis the scene's shapes can draw [m] (the upper end of each range)."""
    best = 0.0
    for s in scene.particles.shapes:
        for v in (s.a, s.b, s.c):
            best = max(best, float(v[1]) if isinstance(v, tuple) else float(v))
    return best


def _contacts_share_grid(scene, n: int) -> bool:
    """Whether the contacts query the magnetic near field's hash grid (``stages.build_stages``)."""
    from .stages import SHARE_NEIGHBOR_GRID

    return SHARE_NEIGHBOR_GRID and bool(scene.physics.magnetism and scene.sources and scene.magnetics.dipole and n > 1)


def _contact_grid_cells(scene, a_max: float) -> int:
    from .stages.contacts import hash_grid_dims

    return int(np.prod(hash_grid_dims(scene.plate.size, 2.0 * a_max)))


def _dipole_lattice(scene, a_max: float):
    """(cell size, lattice dims, near-field hash-grid cells) as ``MagneticStage`` and
    ``DipoleInteractions`` compute them."""
    from . import dipole as dp

    cfg = scene.magnetics
    cell = cfg.cell_size or 4.0 * a_max * 3.0 / (2 * cfg.near_block + 1)
    hx, hy = (0.5 * float(s) for s in scene.plate.size)
    z0 = float(scene.plate.z)
    lo = np.array([-hx, -hy, z0 - cell])
    hi = np.array([hx, hy, z0 + float(scene.strew.height[1]) + 2.0 * a_max + cell])
    inv = np.float32(np.float32(1.0) / np.float32(cell))
    origin = np.floor(lo.astype(np.float32) * inv).astype(np.int64)
    dims = np.floor(hi.astype(np.float32) * inv).astype(np.int64) - origin + 1
    span = 2 * cfg.near_block + 2
    gd = np.clip(dims + 2, span, 1024)
    total = float(np.prod(gd))
    if total > dp._GRID_CELLS_MAX:
        gd = np.maximum(span, (gd / (total / dp._GRID_CELLS_MAX) ** (1.0 / 3.0)).astype(np.int64))
    return cell, tuple(int(v) for v in dims), int(np.prod(gd))


def _far_field_per_particle(order: int, every: int, lattice_source: bool) -> int:
    b = 2 * 2 * _I32 + 4 * _I32 + 12 + 6 * _VEC3 + 2 * _MAT33  # sort keys/index (2n), runs, cell index; cell (vec3i); vec3s; grads
    if order >= 2:
        b += _MAT33 + 3 * _MAT33  # cell quadrupole, Hessian
    if order == 3:
        b += 40 + 60 + (3 * _MAT33 if lattice_source else 0)  # octupole (vec10), third derivatives (vec15), raw octupole
    if every > 1:
        b += _I32 + 2 * _VEC3 + _MAT33 + _I32 + (3 * _MAT33 if order >= 2 else 0) + (60 if order == 3 else 0)
    return b


def _fft_lattice(dims, order: int) -> tuple[int, int]:
    """(device bytes, host bytes) of ``LatticeFFT`` for a lattice: float32 spectra, complex
    source, output and scratch grids; on the host the float64 spectra and one complex128 FFT."""
    from .lattice_fft import padded_shape, term_table, _outputs, _sources

    size = int(np.prod(padded_shape(dims)))
    spectra = len(term_table(order)[0])
    src = (len(_sources(order)) + 1) // 2
    out = (len(_outputs(order)) + 1) // 2
    device = spectra * size * 4 + (src + out + max(src, out)) * size * 8
    host = spectra * size * 8 + 12 * size * 8  # the spectra, and the offsets, distances and one FFT's temporaries
    return device, host


def estimate_memory(scene, particles: int | None = None, device: str = "cpu", render: bool = False, render_width: int = 1600, render_aa: int = 2) -> MemoryEstimate:
    """Estimate a run's peak memory from its scene, allocating nothing.

    Args:
        scene: the :class:`~warpmag.scene.Scene`.
        particles: particle count (default: the scene's ``particles.count``).
        device: the Warp device name the run would use.
        render: add the final picture (``warpmag run`` renders ``final.png`` unless ``--no-render``).
        render_width, render_aa: its width in pixels and supersampling per axis.
    """
    n = int(scene.particles.count if particles is None else particles)
    est = MemoryEstimate(n, str(device))
    dev, host = est.device, est.host
    a_max = _a_max(scene)
    dev["particles"] = n * (_STATE + _MODEL) + _I32
    host["particles"] = n * _HOST_PER_PARTICLE + _HOST_FIXED
    if scene.contact.mass_scaling and n:
        dev["mass scaling"] = n * _MASS_SCALING
    if scene.simulation.sort_every and n > 1:
        # warpmag.reorder: sort keys and values (2n each), the inverse permutation, and one
        # scratch array per distinct per-particle (dtype, shape): vec3, quat, float, int32 and
        # the contact history's (n, k) float, vec3 and int32 lists
        from .stages.contacts import ContactStage as C

        k = C.history_slots if scene.physics.contacts else 0
        dev["particle sorting"] = n * (5 * _I32 + _VEC3 + _QUAT + _F32 + _I32 + k * (_F32 + _VEC3 + _I32))
    if scene.physics.contacts and n > 1:
        from .stages.contacts import ContactStage as C

        k, p, nb = C.history_slots, C.pair_slots, C.neighbor_slots
        per = _I32 + k * (_I32 + _F32 + _VEC3) + nb * _I32 + _I32 + p * _I32 + 3 * _I32 + 2 * p * _I32 + p * (3 * _VEC3 + _F32 + _VEC3 + _F32)
        dev["contact lists"] = n * per + 3 * _I32
        if not _contacts_share_grid(scene, n):
            dev["contact hash grid"] = n * _HASH_POINT + _HASH_CELL * _contact_grid_cells(scene, a_max)
    if scene.colliders or (scene.physics.wire_colliders and any(s.type == "wire" for s in scene.sources)):
        dev["colliders"] = n * _I32 if n else 0
    if scene.physics.magnetism and scene.sources and n:
        cfg = scene.magnetics
        dev["magnetics"] = n * _MAGNETICS
        if cfg.dipole and n > 1:
            cell, dims, grid_cells = _dipole_lattice(scene, a_max)
            per = _DIPOLE_NEAR + (_VEC3 + _F32 if cfg.close_range == "charges" else _F32)  # charge offsets + smear, or the zero smear
            dev["dipole near field"] = n * per
            dev["dipole hash grid"] = n * _HASH_POINT + _HASH_CELL * grid_cells
            if cfg.far_field != "none":
                dev["dipole far field"] = n * _far_field_per_particle(cfg.far_order, cfg.far_every, cfg.far_field == "fft")
                if cfg.far_field == "fft":
                    d, h = _fft_lattice(dims, cfg.far_order)
                    dev["far-field FFT lattice"] = d
                    host["far-field spectra"] = h
    if render and n:
        aspect = scene.plate.size[1] / scene.plate.size[0]
        w = int(render_width)
        h = max(1, int(round(w * aspect)))
        samples = w * h * render_aa * render_aa
        dev["final picture"] = samples * _RENDER_SAMPLE + w * h * 3 + n * _RENDER_PARTICLE
        host["final picture"] = n * 40 + w * h * 3
    return est


def _proc_meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    """Room left under a cgroup v2 (or v1) memory limit, if the process runs under one."""
    for limit_p, usage_p in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"), ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            raw = Path(limit_p).read_text().strip()
            if raw == "max":
                return None
            limit = int(raw)
            if limit >= 1 << 60:  # v1's "no limit"
                return None
            return max(0, limit - int(Path(usage_p).read_text().strip()))
        except (OSError, ValueError):
            continue
    return None


def _address_space_available() -> int | None:
    """Room left under ``ulimit -v`` (RLIMIT_AS), if set."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    try:
        used = int(Path("/proc/self/statm").read_text().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        used = 0
    return max(0, soft - used)


def host_available() -> tuple[int, str]:
    """Free host memory [bytes] and where the number comes from."""
    cands = []
    mem = _proc_meminfo_available()
    if mem is not None:
        cands.append((mem, "available RAM"))
    else:
        try:
            cands.append((os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "free RAM"))
        except (ValueError, OSError):
            pass
    cg = _cgroup_available()
    if cg is not None:
        cands.append((cg, "room under the cgroup's memory limit"))
    asl = _address_space_available()
    if asl is not None:
        cands.append((asl, "room under the address-space limit (ulimit -v)"))
    if not cands:
        return (1 << 62), "unknown"
    return min(cands, key=lambda c: c[0])


def available_memory(device: str) -> tuple[int, str]:
    """Free memory of a Warp device [bytes] and a few words on where the number comes from."""
    if str(device) == "cpu":
        return host_available()
    import warp as wp

    d = wp.get_device(device)
    return int(d.free_memory), f"free memory of {d.alias} ({d.name})"


def check_memory(scene, particles: int | None, device: str, render: bool = False, estimate: MemoryEstimate | None = None) -> MemoryEstimate:
    """Raise :class:`ResourceError` when the run's estimate exceeds what the device (and, for a
    GPU run, the host) has free; return the estimate otherwise."""
    est = estimate or estimate_memory(scene, particles, device, render=render)
    n = est.particles
    what = f"scene '{scene.name}' with {n:,d} particles"
    hint = "lower particles.count (--particles N or -o particles.count=N), or use a device with more memory"
    if str(device) == "cpu":
        have, src = host_available()
        if est.total > have:
            raise ResourceError(f"{what} needs about {format_bytes(est.total)} of memory on the CPU (estimate; --dry-run shows its parts); this machine has {format_bytes(have)} ({src}); {hint}")
        return est
    have, src = available_memory(device)
    if est.device_total > have:
        raise ResourceError(f"{what} needs about {format_bytes(est.device_total)} on {device} (estimate; --dry-run shows its parts); it has {format_bytes(have)} free ({src}); {hint}")
    hhave, hsrc = host_available()
    if est.host_total > hhave:
        raise ResourceError(f"{what} needs about {format_bytes(est.host_total)} of host memory (estimate); this machine has {format_bytes(hhave)} ({hsrc}); {hint}")
    return est
