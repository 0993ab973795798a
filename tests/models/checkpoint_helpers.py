"""What the checkpoint and import tests compare: two models' outputs on the same crops."""

import torch

from handuq.models import HandPoseModel, ModelOutput


def assert_same_outputs(a: HandPoseModel, b: HandPoseModel, img: torch.Tensor) -> ModelOutput:
    """Both models, in eval mode, give identical outputs on ``img``; returns ``b``'s."""
    a.eval(), b.eval()
    with torch.no_grad():
        out_a, out_b = a(img), b(img)
    for name in ("joints_m", "vertices_m", "joints_2d_crop", "cam_t", "hand_pose", "betas"):
        assert torch.equal(getattr(out_a, name), getattr(out_b, name)), name
    if out_a.distribution is None:
        assert out_b.distribution is None
    else:
        assert torch.equal(out_a.distribution.covariance, out_b.distribution.covariance)
    return out_b
