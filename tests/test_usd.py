"""USD export and H5MD frame reading: stage validity, time samples and the quaternion order."""

import h5py
import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdValidation
from scipy.spatial.transform import Rotation

from warpmag.drawing import RenderScene, read_h5md_scene
from warpmag.io import Frame, Header, export
from warpmag.io.h5md import h5md_frame_count, read_h5md_frame
from warpmag.io.usd import WriterUSD, warp_quats_to_usd
from warpmag.scene import parse_scene

# quath stores half floats: 11-bit significand, so |q_k| <= 1 rounds within 2^-11.
QUAT_ATOL = 2.0**-11
FRAMES, PARTICLES = 4, 50

SCENE_TOML = """
[plate]
z = 0.0
size = [0.12, 0.08]
thickness = 1.0e-3

[[sources]]
type = "cuboid"
center = [0.0, 0.0, -0.008]
dimensions = [0.06, 0.012, 0.01]
polarization = [0.38, 0.0, 0.0]

[[sources]]
type = "solenoid"
center = [0.0, 0.03, -0.02]
axis = [1.0, 0.0, 0.0]
radius = 0.01
length = 0.03
turns = 100
current = 2.0

[[sources]]
type = "loop"
center = [0.03, 0.0, -0.01]
normal = [0.0, 0.0, 1.0]
radius = 0.01
current = 1.0

[[sources]]
type = "wire"
start = [-0.05, -0.03, -0.005]
end = [0.05, -0.03, -0.005]
current = 5.0

[[sources]]
type = "cylinder"
center = [-0.03, 0.0, -0.01]
axis = [0.0, 0.0, 1.0]
diameter = 0.01
height = 0.005
polarization = -1.2

[[sources]]
type = "dipole"
center = [0.0, 0.0, -0.03]
moment = [0.0, 0.0, 1.0]

[[sources]]
type = "uniform"
B = [0.0, 0.0, 0.001]
"""


@pytest.fixture
def trajectory(tmp_path):
    """A small H5MD file in warpmag's layout, with the arrays written into it."""
    rng = np.random.default_rng(42)
    pos = rng.uniform(-0.05, 0.05, (FRAMES, PARTICLES, 3)).astype(np.float32)
    quat = Rotation.random(FRAMES * PARTICLES, random_state=rng).as_quat().reshape(FRAMES, PARTICLES, 4).astype(np.float32)
    axes = np.sort(rng.uniform(5e-5, 6e-4, (PARTICLES, 3)), axis=1)[:, ::-1].astype(np.float32)
    steps = np.arange(FRAMES, dtype=np.int64) * 300
    times = steps * 5.0e-6
    path = tmp_path / "traj.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group("particles/filings")
        for name, data in (("position", pos), ("orientation", quat), ("moment", pos * 1e-6)):
            g[f"{name}/value"] = data
            g[f"{name}/step"] = steps
            g[f"{name}/time"] = times
        g["semi_axes"] = axes
        f["parameters/scene"] = SCENE_TOML
    return path, pos, quat, axes, steps, times


def test_read_h5md_frames(trajectory):
    """Read back every frame, the frame count and the scene of an H5MD file."""
    path, pos, quat, axes, steps, times = trajectory
    assert h5md_frame_count(path) == FRAMES
    for k in (0, FRAMES - 1, -1):
        p, q, a, step, time = read_h5md_frame(path, k)
        np.testing.assert_array_equal(p, pos[k])
        np.testing.assert_array_equal(q, quat[k])
        np.testing.assert_array_equal(a, axes)
        assert step == steps[k] and time == times[k]
    scene = read_h5md_scene(path)
    assert scene.plate_size == (0.12, 0.08) and [s.type_name for s in scene.sources][:2] == ["cuboid", "solenoid"]


def test_warp_quaternion_becomes_real_first():
    """Turn Warp (x, y, z, w) into Gf.Quath with GetReal() = w and GetImaginary() = (x, y, z)."""
    q = warp_quats_to_usd([[0.125, 0.25, 0.5, 0.75]])[0]
    assert q.GetReal() == 0.75
    assert tuple(q.GetImaginary()) == (0.125, 0.25, 0.5)


@pytest.mark.parametrize("suffix", [".usdc", ".usda"])
def test_export_usd_round_trip(trajectory, tmp_path, suffix):
    """Export H5MD to USD: valid stage, right time codes, samples equal to the H5MD frames."""
    path, pos, quat, axes, steps, times = trajectory
    out = export(path, tmp_path / f"traj{suffix}", fps=30.0)
    stage = Usd.Stage.Open(str(out))
    assert stage.GetRootLayer().GetFileFormat().formatId == ("usdc" if suffix == ".usdc" else "usda")

    errors = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators()).Validate(stage)
    bad = [e.GetErrorAsString() for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]
    assert bad == []

    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, FRAMES - 1.0)

    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Filings"))
    assert inst.GetPositionsAttr().GetTimeSamples() == [float(k) for k in range(FRAMES)]
    assert inst.GetOrientationsAttr().GetTimeSamples() == [float(k) for k in range(FRAMES)]
    np.testing.assert_array_equal(np.asarray(inst.GetScalesAttr().Get()), axes)
    assert list(inst.GetProtoIndicesAttr().Get()) == [0] * PARTICLES
    assert list(inst.GetIdsAttr().Get()) == list(range(PARTICLES))
    proto = stage.GetPrimAtPath(inst.GetPrototypesRel().GetTargets()[0])
    assert proto.IsA(UsdGeom.Sphere) and UsdGeom.Sphere(proto).GetRadiusAttr().Get() == 1.0
    step_attr = inst.GetPrim().GetAttribute("warpmag:step")
    for k in range(FRAMES):
        np.testing.assert_array_equal(np.asarray(inst.GetPositionsAttr().Get(k)), pos[k])
        # read through Gf's real-first API so the check does not depend on the memory layout
        got = np.array([[q.GetReal(), *q.GetImaginary()] for q in inst.GetOrientationsAttr().Get(k)])
        want = quat[k][:, [3, 0, 1, 2]]  # Warp (x, y, z, w) -> (w, x, y, z)
        np.testing.assert_allclose(got, want, atol=QUAT_ATOL)
        assert step_attr.Get(k) == steps[k]
    for p in ("/World/Plate", "/World/Camera", "/World/Lights/Sun", "/World/Lights/Dome", "/World/Sources/cuboid_0/North"):
        assert stage.GetPrimAtPath(p).IsValid(), p


def test_writer_streams_frames_at_given_time_codes(tmp_path):
    """Write frames one by one, each at its index as time code, and read exactly those samples back."""
    rng = np.random.default_rng(42)
    axes = np.full((10, 3), 1e-4, np.float32)
    codes = [0.0, 2.0, 5.0]
    frames = [rng.normal(size=(10, 3)).astype(np.float32) for _ in codes]
    quats = Rotation.random(10, random_state=rng).as_quat()
    with WriterUSD(tmp_path / "s.usdc", Header(axes), fps=24.0, save_every=2) as w:
        for tc, p in zip(codes, frames):
            w.write_frame(Frame(index=int(tc), step=0, time=0.0, positions=p, orientations=quats, moments=np.zeros_like(p)))
    stage = Usd.Stage.Open(str(tmp_path / "s.usdc"))
    attr = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Filings")).GetPositionsAttr()
    assert attr.GetTimeSamples() == codes
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 5.0)
    for tc, p in zip(codes, frames):
        np.testing.assert_array_equal(np.asarray(attr.Get(tc)), p)


def test_render_h5md_frame_matches_direct_render(trajectory):
    """Render a frame from the H5MD file exactly as from the arrays and scene written into it."""
    from warpmag.render import Camera, render_frame, render_h5md_frame

    path, pos, quat, axes, _, _ = trajectory
    scene = RenderScene.from_scene(parse_scene(SCENE_TOML))
    cam = Camera.top_down(scene.bounds(), width=48)
    from_file = render_h5md_frame(path, 1, camera=cam, aa=1, device="cpu")
    direct = render_frame(pos[1], quat[1], axes, scene, cam, aa=1, device="cpu")
    np.testing.assert_array_equal(from_file, direct)
