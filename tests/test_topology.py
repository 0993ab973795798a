from handuq import topology as T


def test_dimensions_are_derived():
    assert T.OUT_DIM == 63 == T.NUM_JOINTS * T.JOINT_DIM
    assert len(T.JOINT_NAMES) == len(T.JOINT_PARENTS) == T.NUM_JOINTS
    assert len(T.BONES) == T.NUM_JOINTS - 1


def test_orderings_are_permutations():
    assert sorted(T.MANO_TO_OPENPOSE) == list(range(21))
    assert sorted(T.OPENPOSE_TO_HO3D) == list(range(21))
    # HO3D's order is [16 MANO joints, 5 tips], which MANO_TO_OPENPOSE permutes into OpenPose.
    assert T.HO3D_TO_OPENPOSE == T.MANO_TO_OPENPOSE
    assert [T.OPENPOSE_TO_HO3D[T.HO3D_TO_OPENPOSE[k]] for k in range(21)] == list(range(21))
    # MANO joint 13 is the thumb's first joint, which is OpenPose joint 1.
    assert T.MANO_TO_OPENPOSE[1] == 13
    # Each finger's joints run base to tip and chain through their parents.
    for joints in T.FINGER_JOINTS.values():
        assert T.JOINT_PARENTS[joints[0]] == 0
        for a, b in zip(joints, joints[1:], strict=False):
            assert T.JOINT_PARENTS[b] == a
