"""Registers and local memory per thread of warpmag's CUDA kernels, measured offline with ptxas.

What it measures: for each listed module, Warp's ahead-of-time compiler (``wp.compile_aot_module``,
the NVRTC built into warp-lang; no GPU or CUDA driver needed) writes the module's PTX for
``sm_<arch>``, and ``ptxas -arch=sm_<arch> -O3 -v`` assembles it. Per kernel (forward pass) the
table gives the registers per thread, the spill stores and loads [bytes], the stack frame [bytes
per thread: spills plus local arrays that live in local memory], the static shared memory, and
the warps per SM that the register count leaves at the launch's block size (256 threads for a
``wp.launch``; sm_90: 64 K registers per SM, allocated per warp in units of 256). A kernel with spills, a stack frame or few resident
warps runs latency-bound on its local-memory traffic before its arithmetic.

Kernels built by factories are instantiated as the simulation does: the pair-list narrow phase
``kernels.contact.pair_list_kernel`` once per overlap measure (and its deep pass for "depth"), the
tile FFT ``kernels.lattice_fft.fft_rows_kernel`` for the row lengths of ``--fft-sizes`` with the
rows per block and block size that ``warpmag.lattice_fft`` launches them with. The near-field
kernels (``kernels.near_field.near_field_kernel``, one per pair evaluator) are built when their
module is imported and are listed under their own names (``near_field_dipole``, ...), as are
the direct far-field kernels (``kernels.far_field``: ``eval_far_cells_direct``, ``_order2``,
``_order3``, one per order from one factory).

Same numbers as the driver: Warp passes no register limit to NVRTC and adds ``__launch_bounds__`` /
``__maxnreg__`` only where a kernel asks (none in warpmag); the PTX's ``.maxntid`` / ``.maxnreg``
directives, which ptxas honours by itself, are reported in the ``bounds`` column. On a device Warp
loads this PTX (driver >= Warp's CUDA toolkit) or a CUBIN that NVRTC assembles with default
options, so ptxas of the toolkit version inside warp-lang gives the CUBIN's numbers exactly and the
driver JIT's up to its own ptxas version. The compile options are the project's own (release mode,
no fast math, each module's ``wp.set_module_options``).

Needs ptxas from NVIDIA's ``nvidia-cuda-nvcc`` wheel, which is NOT a project dependency; take the
version of the NVRTC inside warp-lang (warp-lang 1.19.0 ships CUDA 13.4, so nvidia-cuda-nvcc==13.4.92):

    python3 -m venv /tmp/nvcc && /tmp/nvcc/bin/pip install nvidia-cuda-nvcc==13.4.92
    python tools/ptxas_resources.py --ptxas /tmp/nvcc/lib/python3.11/site-packages/nvidia/cu13/bin/ptxas \\
        [--arch 90] [--modules contact dipole ...] [--json out.json] [--work-dir DIR]

An older ptxas (e.g. 12.9 from nvidia-cuda-nvcc-cu12) rejects the newer PTX ISA version; the
script then lowers the PTX's ``.version`` to the one that ptxas accepts and says so in the output
(the numbers are then that older assembler's).
"""

from __future__ import annotations

import argparse
import importlib
import re
import subprocess
import sys
import tempfile
import time
import types
from dataclasses import asdict, dataclass, field
from pathlib import Path

import warp as wp

if not __package__:  # run as a file: the repository root on the path, for benchmarks.harness
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402

# short name -> Python module; the default list is every module with kernels that a run launches
MODULES = {
    "contact": "warpmag.kernels.contact",
    "ellipsoid": "warpmag.kernels.ellipsoid",
    "colliders": "warpmag.kernels.colliders",
    "plate": "warpmag.kernels.plate",
    "integrate": "warpmag.kernels.integrate",
    "dipole": "warpmag.kernels.dipole",
    "far_field": "warpmag.kernels.far_field",
    "dipole_charges": "warpmag.kernels.dipole_charges",
    "near_field": "warpmag.kernels.near_field",
    "fields": "warpmag.kernels.fields",
    "magnetic_forces": "warpmag.kernels.magnetic_forces",
    "magnetize": "warpmag.kernels.magnetize",
    "lattice_fft": "warpmag.kernels.lattice_fft",
    "render": "warpmag.render.splat",
}

BLOCK = 256  # threads per block of a plain wp.launch (Warp's default block_dim)
TILED_BLOCK_DIM = {"transpose_batched": 256}  # module-level kernels launched tiled (warpmag.lattice_fft)


@dataclass
class Target:
    """One Warp module to compile, with a label for each of its kernels."""

    module: object  # warp Module
    labels: dict = field(default_factory=dict)  # kernel key -> label in the table
    block_dim: int | None = None  # module block_dim option for a tiled launch


@dataclass
class Row:
    module: str
    kernel: str
    registers: int = -1
    spill_stores: int = 0
    spill_loads: int = 0
    stack_frame: int = 0
    smem: int = 0
    barriers: int = 0
    bounds: str = ""
    warps_per_sm: int = 0
    block: int = BLOCK
    entry: str = ""
    callees: dict = field(default_factory=dict)  # non-inlined device functions: name -> frame, spills


def _module_kernels(pymod) -> list:
    """The wp.Kernel objects defined in ``pymod`` (not those it imports)."""
    return [k for k in vars(pymod).values() if isinstance(k, wp.Kernel) and k.func.__module__ == pymod.__name__]


def _factory_targets(name: str, pymod, fft_sizes) -> list[Target]:
    """Kernels the simulation builds through factories (module="unique"), instantiated as it does."""
    targets = []
    if name == "contact":
        from warpmag.stages.contacts import CONTACT_METHODS
        from warpmag.kernels.ellipsoid import CONTACT_METHOD_DEPTH

        for measure, code in CONTACT_METHODS.items():
            variants = [False, True] if code == CONTACT_METHOD_DEPTH else [False]
            for deep in variants:
                k = pymod.pair_list_kernel(code, deep)
                label = f"{k.func.__name__}[{measure}{', deep pass' if deep else ''}]"
                targets.append(Target(k.module, {k.key: label}))
    elif name == "lattice_fft":
        from warpmag.lattice_fft import _fft_block_dim

        cuda = types.SimpleNamespace(is_cpu=False)
        for n in fft_sizes:
            rows = max(1, 512 // n)  # per_block of warpmag.lattice_fft for a lattice of >= rows rows
            bd = _fft_block_dim(n, cuda)
            for inverse in (False, True):
                k = pymod.fft_rows_kernel(n, rows, inverse)
                label = f"fft_rows[n={n}, rows={rows}, {'inv' if inverse else 'fwd'}, block={bd}]"
                targets.append(Target(k.module, {k.key: label}, block_dim=bd))
    elif name == "fields":
        # the built-in scenes' field kernels hold only their own source kinds
        names = {v: k for k, v in vars(pymod).items() if k.startswith("KIND_") and isinstance(v, int)}
        for kinds in ((pymod.KIND_CUBOID,), (pymod.KIND_SHEET,), (pymod.KIND_WIRE,)):
            k = pymod.field_points_kernel(kinds)
            label = f"eval_field_points[{', '.join(names[c][5:].lower() for c in kinds)}]"
            targets.append(Target(k.module, {k.key: label}))
    return targets


def collect_targets(name: str, fft_sizes=(32, 64, 128)) -> list[Target]:
    """Every Warp module that holds kernels of ``MODULES[name]``, factory-built ones included."""
    pymod = importlib.import_module(MODULES[name])
    by_module: dict[int, Target] = {}
    for k in _module_kernels(pymod):
        t = by_module.setdefault(id(k.module), Target(k.module))
        # a module="unique" kernel's key carries a hash; a factory's kernel named by its factory
        # (kernels.near_field: near_field_<evaluator>) shares its function's name with its siblings
        t.labels[k.key] = k.key if "<locals>" in k.func.__qualname__ else k.func.__name__
        if k.func.__name__ in TILED_BLOCK_DIM:
            t.block_dim = TILED_BLOCK_DIM[k.func.__name__]
    return list(by_module.values()) + _factory_targets(name, pymod, fft_sizes)


_LINE_ENTRY = re.compile(r"Compiling entry function '([^']+)'")
_LINE_PROPS = re.compile(r"Function properties for (\S+)")
_LINE_FRAME = re.compile(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads")
_LINE_USED = re.compile(r"Used (\d+) registers")
_NUM = {"barriers": re.compile(r"used (\d+) barriers"), "smem": re.compile(r"(\d+) bytes smem")}


def parse_ptxas(text: str) -> dict:
    """ptxas -v output -> {entry: numbers}; a non-inlined device function that ptxas lists under an
    entry (a real call, its frame and spills its own) goes to that entry's ``callees``."""
    entries = {}
    entry = props = None
    for line in text.splitlines():
        if m := _LINE_ENTRY.search(line):
            entry = m.group(1)
            entries[entry] = {"callees": {}}
        elif m := _LINE_PROPS.search(line):
            props = m.group(1)
        elif m := _LINE_FRAME.search(line):
            d = {"stack_frame": int(m.group(1)), "spill_stores": int(m.group(2)), "spill_loads": int(m.group(3))}
            if props in entries:
                entries[props].update(d)
            elif entry is not None and props:
                entries[entry]["callees"][props] = d
        elif (m := _LINE_USED.search(line)) and entry is not None:
            entries[entry]["registers"] = int(m.group(1))
            for key, rx in _NUM.items():
                if mm := rx.search(line):
                    entries[entry][key] = int(mm.group(1))
    return entries


def _demangle(name: str) -> str:
    """The Warp function name inside a mangled device-function symbol (``..._<len>name_0E...``)."""
    m = re.search(r"cu_[0-9a-f]{8}(\d+)([A-Za-z_]\w*)", name)
    if m and len(m.group(2)) >= int(m.group(1)):
        return m.group(2)[: int(m.group(1))]
    return name


def _entry_bounds(ptx: str) -> dict:
    """Per .entry its .maxntid / .reqntid / .maxnreg / .minnctapersm directives (as ptxas sees them)."""
    out = {}
    for m in re.finditer(r"\.entry\s+(\S+?)\s*\((.*?)\)\s*((?:\.\w+[^{]*?)?)\{", ptx, re.S):
        out[m.group(1)] = " ".join(m.group(3).split())
    return out


def warps_per_sm(registers: int, block: int = BLOCK, regs_per_sm: int = 65536, max_warps: int = 64, max_blocks: int = 32) -> int:
    """Resident warps per SM that the registers allow (sm_80/sm_90 rules: registers allocated per
    warp in units of 256, at most 64 warps and 32 blocks per SM); shared memory not counted."""
    per_warp = -(-registers * 32 // 256) * 256
    warps_block = -(-block // 32)
    blocks = min(max_blocks, regs_per_sm // (per_warp * warps_block))
    return min(max_warps, blocks * warps_block)


def run_ptxas(ptxas: str, ptx_path: Path, arch: int, notes: list) -> str:
    """Assemble one PTX file; lowers ``.version`` once if this ptxas is older than the PTX."""
    ptx = ptx_path.read_bytes().replace(b"\0", b"")  # Warp's PTX ends in the C string's NUL
    clean = ptx_path.with_suffix(".clean.ptx")
    clean.write_bytes(ptx)
    cmd = [ptxas, f"-arch=sm_{arch}", "-O3", "-v", str(clean), "-o", str(clean.with_suffix(".cubin"))]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 and (m := re.search(r"Unsupported \.version (\S+); current version is '([^']+)'", res.stderr)):
        notes.append(f"PTX ISA {m.group(1)} lowered to {m.group(2)} for this ptxas (older than Warp's NVRTC)")
        clean.write_bytes(re.sub(rb"^\.version \S+", b".version " + m.group(2).encode(), ptx, count=1, flags=re.M))
        res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"ptxas failed on {ptx_path}:\n{res.stderr[-4000:]}")
    return res.stdout + res.stderr


def measure(name: str, ptxas: str, arch: int, work: Path, backward: bool, fft_sizes, notes: list) -> list[Row]:
    """Compile, assemble and parse every kernel of one module (``MODULES[name]``)."""
    rows = []
    for i, t in enumerate(collect_targets(name, fft_sizes)):
        if t.block_dim is not None:
            t.module.options["block_dim"] = t.block_dim
        out_dir = work / name / f"{i:02d}_{t.module.name[:40]}"
        t0 = time.perf_counter()
        paths = wp.compile_aot_module(t.module, arch=arch, module_dir=out_dir, use_ptx=True)
        t_nvrtc = time.perf_counter() - t0
        ptx_path = Path(paths[0])
        ptx_text = ptx_path.read_text(errors="replace")
        t0 = time.perf_counter()
        entries = parse_ptxas(run_ptxas(ptxas, ptx_path, arch, notes))
        t_ptxas = time.perf_counter() - t0
        print(f"  {name}: {t.module.name} (NVRTC {t_nvrtc:.1f} s, ptxas {t_ptxas:.1f} s)", file=sys.stderr)
        bounds = _entry_bounds(ptx_text)
        names = {}
        for k in t.module.kernels.values():
            if k.key in t.labels:
                names[f"{k.get_mangled_name()}_cuda_kernel_forward"] = t.labels[k.key]
                names[f"{k.get_mangled_name()}_cuda_kernel_backward"] = t.labels[k.key] + " (backward)"
        for entry, d in entries.items():
            if entry.endswith("_cuda_kernel_backward") and not backward:
                continue
            label = names.get(entry, re.sub(r"_[0-9a-f]{8}_cuda_kernel_(forward|backward)$", "", entry))
            callees = {_demangle(f): c for f, c in d.pop("callees").items()}
            r = Row(module=name, kernel=label, entry=entry, bounds=bounds.get(entry, ""), block=t.block_dim or BLOCK, callees=callees, **d)
            r.warps_per_sm = warps_per_sm(r.registers, t.block_dim or BLOCK)
            rows.append(r)
            for f, c in callees.items():
                if c["spill_stores"] or c["spill_loads"] or c["stack_frame"]:
                    notes.append(f"{label}: calls {f} (not inlined): {c['spill_stores']} B spill stores, {c['spill_loads']} B spill loads, {c['stack_frame']} B frame")
    return rows


def format_table(rows: list[Row]) -> str:
    """The rows as an aligned text table."""
    cols = [
        harness.Column("module", "module"),
        harness.Column("kernel", "kernel"),
        harness.Column("regs", "registers", "d"),
        harness.Column("spill st", "spill_stores", "d"),
        harness.Column("spill ld", "spill_loads", "d"),
        harness.Column("stack", "stack_frame", "d"),
        harness.Column("smem", "smem", "d"),
        harness.Column("warps/SM", "warps_per_sm", "d"),
        harness.Column("calls", lambda r: len(r["callees"]), "d"),
        harness.Column("bounds", lambda r: r["bounds"] or "-"),
    ]
    return harness.format_table([asdict(r) for r in rows], cols)


def _git_state() -> str:
    """HEAD of the repository, with "+dirty" when kernel sources differ from it."""
    head = harness.git_commit(short=True)
    if head is None:
        return "unknown"
    return head + ("+dirty" if harness.git_dirty("kernels", "render", untracked=True) else "")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ptxas", required=True, help="path to ptxas (nvidia-cuda-nvcc wheel: nvidia/cu13/bin/ptxas)")
    p.add_argument("--arch", type=int, default=90, help="SM architecture (default 90, H100)")
    p.add_argument("--modules", nargs="+", choices=sorted(MODULES), default=list(MODULES), metavar="NAME", help=f"modules to measure (default: all of {', '.join(MODULES)})")
    p.add_argument("--fft-sizes", type=int, nargs="+", default=[32, 64, 128], help="tile FFT row lengths (powers of two > 16)")
    p.add_argument("--backward", action="store_true", help="also list backward (adjoint) kernels (never launched by warpmag)")
    harness.add_arguments(p, device=False, json_help="write the rows and notes to this JSON file")
    p.add_argument("--work-dir", type=Path, help="keep the .cu / .ptx / .cubin here (default: a temporary directory)")
    args = p.parse_args(argv)

    harness.setup()
    ver = subprocess.run([args.ptxas, "--version"], capture_output=True, text=True).stdout.strip().splitlines()
    ptxas_version = next((line for line in ver if "release" in line), " ".join(ver))
    toolkit = ".".join(map(str, wp._src.context.runtime.toolkit_version or ()))
    git = _git_state()
    print(f"warpmag {git}, warp {wp.config.version} (NVRTC CUDA {toolkit}), ptxas: {ptxas_version}, sm_{args.arch}, -O3", file=sys.stderr)

    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="ptxas_resources_") as tmp:
        work = args.work_dir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows = [r for name in args.modules for r in measure(name, args.ptxas, args.arch, work, args.backward, args.fft_sizes, notes)]

    print(format_table(rows))
    notes = list(dict.fromkeys(notes))  # once each
    for n in notes:
        print("note:", n)
    meta = harness.provenance(None, args, warpmag=git, nvrtc_cuda=toolkit, ptxas=ptxas_version, arch=args.arch, block=BLOCK)
    harness.write_json(args.json, [asdict(r) for r in rows], meta, notes=notes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
