"""VTK XML output for ParaView: :class:`WriterVTK`, format ``vtk``.

``OUT.pvd`` (a ParaView collection, one time step per frame) and ``OUT_frames/frame_NNNNN.vtu``,
each an unstructured grid of vertex cells with point data ``orientation`` (x, y, z, w),
``semi_axes``, ``moment`` and ``shape_tensor`` R diag(a, b, c) R^T (9 components): ParaView's
Tensor Glyph filter with a sphere source (symmetric tensors, no colouring by eigenvalue needed)
draws each filing as its ellipsoid. Each frame's ``.vtu`` is written as it comes and the ``.pvd``
last, on ``close``, so an interrupted export leaves no collection.

Lengths stay in metres as in the H5MD file (VTK has no unit field), so positions, semi-axes and
moments compare one to one with ``trajectory.h5``.
"""

from __future__ import annotations

import base64
import json

import numpy as np

from ..rotation import quat_to_matrix
from .writer import Frame, Header, Writer

__all__ = ["WriterVTK", "shape_tensors"]


def shape_tensors(q: np.ndarray, semi_axes: np.ndarray) -> np.ndarray:
    """(N, 3, 3) symmetric R diag(a, b, c) R^T: eigenvectors the body axes, eigenvalues the semi-axes."""
    r = quat_to_matrix(np.asarray(q, dtype=np.float64).reshape(-1, 4))
    return np.einsum("nij,nj,nkj->nik", r, np.asarray(semi_axes, dtype=np.float64), r)


def _data_array(name: str, a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    comps = 1 if a.ndim == 1 else int(np.prod(a.shape[1:]))
    vtk_type = {np.dtype(np.float32): "Float32", np.dtype(np.float64): "Float64", np.dtype(np.int64): "Int64", np.dtype(np.uint8): "UInt8"}[a.dtype]
    raw = a.tobytes()
    payload = base64.b64encode(np.uint64(len(raw)).tobytes() + raw).decode("ascii")
    return f'<DataArray type="{vtk_type}" Name="{name}" NumberOfComponents="{comps}" format="binary">{payload}</DataArray>'


def _write_vtu(path, pos, quat, axes, mom):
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


class WriterVTK(Writer, format="vtk", suffix=".pvd"):
    """Writes ``frame_NNNNN.vtu`` (NNNNN the frame's index) into ``OUT_frames/`` per frame and
    ``OUT.pvd`` listing them on ``close`` (see the module docstring)."""

    description = "ParaView; OUT.pvd with its .vtu frames in OUT_frames/"
    whole_file = False  # the frames folder beside the .pvd; the .pvd comes last

    def __init__(self, path, header: Header):
        super().__init__(path, header)
        self.folder = self.path.with_name(self.path.stem + "_frames")
        self.folder.mkdir(parents=True, exist_ok=True)
        self._entries: list[str] | None = []

    def write_frame(self, frame: Frame) -> None:
        name = f"frame_{frame.index:05d}.vtu"
        _write_vtu(self.folder / name, frame.positions, frame.orientations, self.header.semi_axes, frame.moments)
        self._entries.append(f'<DataSet timestep="{frame.time!r}" part="0" file="{self.folder.name}/{name}"/>')

    def close(self) -> None:
        """Write the ``.pvd`` collection of the frames written."""
        if self._entries is None:
            return
        source = None if self.header.source is None else str(self.header.source)
        meta = json.dumps({"source": source, "length_unit": "m"})
        self.path.write_text(
            '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
            f"<!-- warpmag export {meta} -->\n<Collection>\n" + "\n".join(self._entries) + "\n</Collection>\n</VTKFile>\n"
        )
        self._entries = None

    def abort(self) -> None:
        """After an error: the frames written stay, no ``.pvd`` claims the rest."""
        self._entries = None
