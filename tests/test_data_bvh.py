import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sdm_jax.data import bvh
from sdm_jax.skeletons import get_skeleton

# Root at (1, 2, 3) via its position channels; one child 10 units along x, rotated 90 degrees
# about z at the root in frame 1, and an end site 5 units along x of the child.
SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Arm
  {
    OFFSET 10 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 5 0 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 0 0 0 0 0 0
1 2 3 90 0 0 0 0 90
"""


def test_small_file_known_positions():
    b = bvh.parse_bvh(SMALL)
    assert b.joint_names == ("Hips", "Arm", "Arm_End") and b.parents == (-1, 0, 1)
    assert b.num_frames == 2 and b.fps == 2.0
    pos = b.positions()
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [11, 2, 3], [16, 2, 3]], atol=1e-12)
    # frame 1: root turns x into y; the arm then turns its child by a further 90 degrees about y
    # (in the arm's frame, whose y is world -x): the end site goes along world -z.
    np.testing.assert_allclose(pos[1], [[1, 2, 3], [1, 12, 3], [1, 12, -2]], atol=1e-12)


@pytest.mark.parametrize("order", ["XYZ", "ZXY", "YZX", "ZYX"])
def test_rotation_orders_against_scipy(order):
    rng = np.random.default_rng(0)
    angles = rng.uniform(-120, 120, size=(4, 3))
    chans = " ".join(f"{a}rotation" for a in order)
    text = (f"HIERARCHY\nROOT R\n{{\n OFFSET 0 0 0\n CHANNELS 3 {chans}\n End Site\n {{\n"
            f"  OFFSET 1 2 3\n }}\n}}\nMOTION\nFrames: 4\nFrame Time: 0.1\n"
            + "\n".join(" ".join(f"{v:.17g}" for v in row) for row in angles) + "\n")
    pos = bvh.parse_bvh(text).positions()
    # intrinsic rotations in the listed order = product R_a R_b R_c (scipy upper-case axes)
    R = Rotation.from_euler(order, angles, degrees=True).as_matrix()
    np.testing.assert_allclose(pos[:, 1], R @ np.array([1.0, 2.0, 3.0]), atol=1e-10)


def test_malformed_files():
    with pytest.raises(ValueError, match="HIERARCHY"):
        bvh.parse_bvh("hello")
    with pytest.raises(ValueError, match="Frames says 3 but 2 motion lines.*truncated"):
        bvh.parse_bvh(SMALL.replace("Frames: 2", "Frames: 3"))
    with pytest.raises(ValueError, match=r"line 20: motion line has 8 values.*9 channels"):
        bvh.parse_bvh(SMALL.rsplit(" 90", 1)[0] + "\n")
    with pytest.raises(ValueError, match="ends inside HIERARCHY"):
        bvh.parse_bvh(SMALL[:120])
    with pytest.raises(ValueError, match="unknown channel"):
        bvh.parse_bvh(SMALL.replace("Zrotation Xrotation Yrotation\n    End",
                                    "Zrotation Xrotation Wrotation\n    End"))
    with pytest.raises(ValueError, match="line 8: OFFSET needs 3 finite numbers"):
        bvh.parse_bvh(SMALL.replace("OFFSET 10 0 0", "OFFSET 10 0"))
    with pytest.raises(ValueError, match="expected MOTION"):
        bvh.parse_bvh(SMALL.split("MOTION")[0])


def test_rig_name_mapping():
    mixamo = ["mixamorig:Hips", "mixamorig:Spine", "mixamorig:Spine1", "mixamorig:Neck",
              "mixamorig:Head", "mixamorig:HeadTop_End", "mixamorig:LeftShoulder",
              "mixamorig:LeftArm", "mixamorig:LeftForeArm", "mixamorig:LeftHand",
              "mixamorig:RightShoulder", "mixamorig:RightArm", "mixamorig:RightForeArm",
              "mixamorig:RightHand", "mixamorig:LeftUpLeg", "mixamorig:LeftLeg",
              "mixamorig:LeftFoot", "mixamorig:RightUpLeg", "mixamorig:RightLeg",
              "mixamorig:RightFoot"]
    m = bvh.rig_mapping(mixamo, "cmu15")
    sk = get_skeleton("cmu15")
    named = {sk.joint_names[j]: mixamo[i].split(":")[1] for j, i in m.items()}
    assert named == {"Pelvis": "Hips", "RHip": "RightUpLeg", "RKnee": "RightLeg",
                     "RAnkle": "RightFoot", "LHip": "LeftUpLeg", "LKnee": "LeftLeg",
                     "LAnkle": "LeftFoot", "Neck": "Neck", "Head": "HeadTop_End",
                     "RShoulder": "RightArm", "RElbow": "RightForeArm", "RWrist": "RightHand",
                     "LShoulder": "LeftArm", "LElbow": "LeftForeArm", "LWrist": "LeftHand"}
    cmu_bvh = ["Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "RHipJoint",
               "RightUpLeg", "RightLeg", "RightFoot", "LowerBack", "Spine", "Spine1", "Neck",
               "Neck1", "Head", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
               "RightShoulder", "RightArm", "RightForeArm", "RightHand"]
    m = bvh.rig_mapping(cmu_bvh, "h36m17")
    assert len(m) == 17
    h = get_skeleton("h36m17")
    assert cmu_bvh[m[h.index("LHip")]] == "LeftUpLeg" and cmu_bvh[m[h.index("Thorax")]] == "Neck"
    assert cmu_bvh[m[h.index("Neck/Nose")]] == "Head" and cmu_bvh[m[h.index("Spine")]] == "Spine1"
    b = bvh.parse_bvh(SMALL)
    with pytest.raises(ValueError, match="no BVH joint matches cmu15 joint"):
        bvh.to_skeleton(b, "cmu15")


@pytest.fixture(scope="module")
def bandai(shared_dir):
    files = sorted((shared_dir / "data" / "bandai").glob("*.bvh"))
    if not files:
        pytest.skip("no bandai data in the shared folder")
    return files


def test_bandai_all_files_parse(bandai):
    total = sum(bvh.load_bvh(f).num_frames for f in bandai)
    assert len(bandai) == 60 and total == 12153   # counts of the data README


def test_bandai_walk_geometry(bandai):
    (walk,) = [f for f in bandai if f.name == "dataset-1_walk_normal_001.bvh"]
    b = bvh.load_bvh(walk)
    assert b.fps == pytest.approx(30, rel=1e-4)
    X = bvh.to_skeleton(b, "cmu15", scale=0.01)     # cm -> m, y up -> z up
    sk = get_skeleton("cmu15")
    assert X.shape == (b.num_frames, 3, 15)
    # limb bones are rigid (the links from pelvis and neck pass over extra joints)
    bones = {sk.joint_names[j]: np.linalg.norm(X[:, :, j] - X[:, :, p], axis=1)
             for j, p in enumerate(sk.parents) if p not in (-1, 0, 7)}
    assert max(v.std() for v in bones.values()) < 1e-6
    assert 0.3 < bones["LKnee"].mean() < 0.5
    assert (X[:, 2, sk.index("Head")] > X[:, 2, sk.index("LAnkle")] + 1.0).all()
    # The left hip lies on the subject's left of the toe direction (z up, right-handed).
    names = list(b.joint_names)
    P = b.positions()[:, [names.index(j) for j in ("Toes_L", "Foot_L", "Toes_R", "Foot_R")]]
    P = np.stack([P[..., 0], -P[..., 2], P[..., 1]], axis=-1)
    fwd = (P[:, 0] - P[:, 1]) + (P[:, 2] - P[:, 3])
    fwd[:, 2] = 0.0
    lr = X[:, :, sk.index("LHip")] - X[:, :, sk.index("RHip")]
    left_of_forward = np.cross([0, 0, 1.0], fwd)       # z x forward points left
    assert (np.sum(lr * left_of_forward, axis=1) > 0).mean() == 1.0   # README: 100 % of frames
    Y = bvh.to_skeleton(b, "h36m17", scale=0.01)
    assert Y.shape == (b.num_frames, 3, 17)
