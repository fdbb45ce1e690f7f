"""Export a trajectory for the particle tools physicists use: GSD (OVITO, HOOMD-blue, MDAnalysis)
and VTK XML unstructured grids (ParaView), with orientations and semi-axes.

Lengths stay in metres as in the H5MD file (GSD has no unit field; VTK neither), so positions,
semi-axes and moments compare one to one with ``trajectory.h5``.

* **GSD** (``export_gsd``, needs the ``gsd`` package): one GSD frame per H5MD frame, with
  ``configuration/step``, a box around the plate, ``particles/position``, ``particles/orientation``
  in HOOMD's order (w, x, y, z; warpmag stores x, y, z, w), one particle type ``filing`` whose
  ``type_shapes`` entry is the ellipsoid of the mean semi-axes, and per particle
  ``log/particles/semi_axes`` (a, b, c) [m], the same as ``log/particles/Aspherical Shape``
  (OVITO reads a log entry of that name as its per-particle shape, so each filing is drawn at
  its own size), and ``log/particles/moment`` [A m^2].
* **VTK** (``export_vtk``): ``OUT.pvd`` (a ParaView collection, one time step per frame) and
  ``OUT_frames/frame_NNNNN.vtu``, each an unstructured grid of vertex cells with point data
  ``orientation`` (x, y, z, w), ``semi_axes``, ``moment`` and ``shape_tensor``
  R diag(a, b, c) R^T (9 components): ParaView's Tensor Glyph filter with a sphere source
  (symmetric tensors, no colouring by eigenvalue needed) draws each filing as its ellipsoid.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import h5py
import numpy as np

from .rotation import quat_to_matrix

__all__ = ["export_gsd", "export_vtk", "shape_tensors", "quat_xyzw_to_wxyz"]

_FILINGS = "particles/filings"


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) -> (w, x, y, z) (HOOMD's and OVITO's order)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def shape_tensors(q: np.ndarray, semi_axes: np.ndarray) -> np.ndarray:
    """(N, 3, 3) symmetric R diag(a, b, c) R^T: eigenvectors the body axes, eigenvalues the semi-axes."""
    r = quat_to_matrix(np.asarray(q, dtype=np.float64).reshape(-1, 4))
    return np.einsum("nij,nj,nkj->nik", r, np.asarray(semi_axes, dtype=np.float64), r)


def _frames(path, progress: bool, desc: str):
    from .io_h5md import read_h5md_frame

    with h5py.File(path, "r") as f:
        count = int(f[f"{_FILINGS}/position/value"].shape[0])
        has_moment = f"{_FILINGS}/moment/value" in f
    it = range(count)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=count, desc=desc, unit="frame", dynamic_ncols=True, mininterval=0.5)
    for k in it:
        pos, quat, axes, step, time = read_h5md_frame(path, k)
        if has_moment:
            with h5py.File(path, "r") as f:
                mom = np.asarray(f[f"{_FILINGS}/moment/value"][k], dtype=np.float32)
        else:
            mom = np.zeros_like(pos)
        yield k, pos, quat, axes, mom, step, time


def _box(path, pos) -> list[float]:
    """A box (Lx, Ly, Lz, 0, 0, 0) around the plate and the filings [m]."""
    from .drawing import read_h5md_scene

    scene = read_h5md_scene(path)
    if scene is not None:
        lo, hi = (np.asarray(v, dtype=np.float64) for v in scene.bounds())
    else:
        lo, hi = pos.min(0), pos.max(0)
    ext = np.maximum(hi - lo, 1e-6) * 1.1
    return [float(ext[0]), float(ext[1]), float(ext[2]), 0.0, 0.0, 0.0]


def export_gsd(h5_path, out_path, progress: bool = False) -> Path:
    """Write a GSD (HOOMD schema) file of the trajectory; see the module docstring."""
    try:
        import gsd.hoomd
    except ImportError as err:
        raise ImportError("GSD output needs the gsd package (pip install gsd)") from err
    out_path = Path(out_path)
    box = None
    with gsd.hoomd.open(out_path, mode="w") as traj:
        for _, pos, quat, axes, mom, step, _time in _frames(h5_path, progress, f"exporting {Path(h5_path).name}"):
            if box is None:
                box = _box(h5_path, pos)
                mean = axes.mean(0) if len(axes) else np.zeros(3)
            fr = gsd.hoomd.Frame()
            fr.configuration.step = int(step)
            fr.configuration.dimensions = 3
            fr.configuration.box = box
            fr.particles.N = len(pos)
            fr.particles.types = ["filing"]
            fr.particles.typeid = np.zeros(len(pos), dtype=np.uint32)
            fr.particles.type_shapes = [{"type": "Ellipsoid", "a": float(mean[0]), "b": float(mean[1]), "c": float(mean[2])}]
            fr.particles.position = np.asarray(pos, dtype=np.float32)
            fr.particles.orientation = quat_xyzw_to_wxyz(quat).astype(np.float32)
            fr.log["particles/semi_axes"] = np.asarray(axes, dtype=np.float32)
            # the same under OVITO's name: its GSD reader then draws each filing at its own size
            fr.log["particles/Aspherical Shape"] = fr.log["particles/semi_axes"]
            fr.log["particles/moment"] = np.asarray(mom, dtype=np.float32)
            traj.append(fr)
    return out_path


def _data_array(name: str, a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    comps = 1 if a.ndim == 1 else int(np.prod(a.shape[1:]))
    vtk_type = {np.dtype(np.float32): "Float32", np.dtype(np.float64): "Float64", np.dtype(np.int64): "Int64", np.dtype(np.uint8): "UInt8"}[a.dtype]
    raw = a.tobytes()
    payload = base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")
    return f'<DataArray type="{vtk_type}" Name="{name}" NumberOfComponents="{comps}" format="binary">{payload}</DataArray>'


def _write_vtu(path: Path, pos, quat, axes, mom):
    n = len(pos)
    point_data = "".join(
        [
            _data_array("orientation", np.asarray(quat, np.float32)),
            _data_array("semi_axes", np.asarray(axes, np.float32)),
            _data_array("moment", np.asarray(mom, np.float32)),
            _data_array("shape_tensor", shape_tensors(quat, axes).reshape(n, 9).astype(np.float32)),
        ]
    )
    cells = _data_array("connectivity", np.arange(n, dtype=np.int64)) + _data_array("offsets", np.arange(1, n + 1, dtype=np.int64)) + _data_array("types", np.ones(n, dtype=np.uint8))
    xml = (
        '<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
        f'<UnstructuredGrid><Piece NumberOfPoints="{n}" NumberOfCells="{n}">'
        f'<Points>{_data_array("points", np.asarray(pos, np.float32))}</Points>'
        f"<Cells>{cells}</Cells>"
        f'<PointData Scalars="semi_axes" Tensors="shape_tensor">{point_data}</PointData>'
        "</Piece></UnstructuredGrid>\n</VTKFile>\n"
    )
    path.write_text(xml)


def export_vtk(h5_path, out_path, progress: bool = False) -> Path:
    """Write ``OUT.pvd`` and ``OUT_frames/frame_NNNNN.vtu`` (see the module docstring)."""
    out_path = Path(out_path)
    folder = out_path.with_name(out_path.stem + "_frames")
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for k, pos, quat, axes, mom, step, time in _frames(h5_path, progress, f"exporting {Path(h5_path).name}"):
        name = f"frame_{k:05d}.vtu"
        _write_vtu(folder / name, pos, quat, axes, mom)
        entries.append(f'<DataSet timestep="{time!r}" part="0" file="{folder.name}/{name}"/>')
    meta = json.dumps({"source": str(h5_path), "length_unit": "m"})
    out_path.write_text(
        '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
        f"<!-- warpmag export {meta} -->\n<Collection>\n" + "\n".join(entries) + "\n</Collection>\n</VTKFile>\n"
    )
    return out_path
