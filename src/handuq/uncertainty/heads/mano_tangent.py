"""A Gaussian in MANO's tangent space pushed through MANO: its draws are hands, and it covers
every joint and every vertex.

The head predicts, per hand, a Gaussian over the state ``x = (omega, dbeta, t) (61,)``: one
rotation vector ``omega_k`` per MANO joint, turning the predicted rotation ``R_k <- R_k
exp([omega_k]_x)`` (:mod:`handuq.hand.tangent`), a shape offset ``dbeta (10,)`` and a translation
``t (3,)`` of the whole hand (m), ``x = L eps`` with ``eps ~ N(0, I)`` and ``L (61, 61)`` the
state's scale (:attr:`ManoTangentGaussian.tangent_scale`). ``f(x) = MANO(pose moved by omega,
betas + dbeta) + t`` is always a hand: its bones change length only with ``dbeta``.

Over the 21 joints it is the Gaussian with the moments of ``f(x)`` about the predicted hand
``f(0)``, plus a small joint-space noise ``diag(exp(log_var))`` for what MANO cannot express::

    Sigma = V V^T + diag(exp(log_var)),   V (63, 61), or (63, 128) in a batch with draws
    V = [J L, 0]                         where every rotation's std is at most
                                         LINEAR_MAX_STD_RAD (J = df/dx at 0, exact, closed form)
    V = [f(L e_m) - f(0), f(-L e_m) - f(0)]_m / sqrt(2 M)   otherwise: the draws' second
                                         moment about f(0), M = MOMENT_DRAWS fixed antithetic pairs
                                         whose directions have sum_m e_m e_m^T = M I exactly

so density, draws and statistics are those of a low-rank plus diagonal Gaussian
(:class:`~handuq.uncertainty.heads.low_rank.LowRankGaussian`, Woodbury, O(d R^2)). The same
holds over the 778 vertices (:meth:`ManoTangentGaussian.vertex_gaussian`, the vertex Jacobian
in place of ``J``, isotropic vertex noise of the joints' mean variance), and
:meth:`ManoTangentGaussian.hands` draws whole MANO hands.

Two scales ``L``, measured side by side (``benchmarks/structured_heads.py``):

==================  ==============================================  ===================
kind                handuq readout                                  release key
==================  ==============================================  ===================
mano_tangent        ``rotation_log_std`` (F -> 48), ``rotation_     beyond the paper
                    offdiag`` (F -> 48), ``rotation_link`` (F ->
                    9 x 15), ``shape_log_std`` (F -> 10),
                    ``translation`` (F -> 6), ``log_var`` (F -> d)
mano_tangent_full   ``scale_tril`` (F -> 61 x 62 / 2), ``log_var``  beyond the paper
                    (F -> d)
==================  ==============================================  ===================
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor, nn

from handuq.hand.tangent import NUM_ROTATIONS, TANGENT_DIM, HandPose
from handuq.topology import JOINT_DIM, MANO_PARENTS, NUM_BETAS, OUT_DIM
from handuq.uncertainty.gaussian import check_shape, full_precision, promote
from handuq.uncertainty.heads.base import UncertaintyHead, register_head
from handuq.uncertainty.heads.low_rank import LowRankGaussian

__all__ = [
    "LINEAR_MAX_STD_RAD",
    "MOMENT_DRAWS",
    "STATE_DIM",
    "ManoTangentFullHead",
    "ManoTangentGaussian",
    "ManoTangentHead",
    "state_factor",
]

ROTATION_DIM = 3 * NUM_ROTATIONS  # 48
STATE_DIM = TANGENT_DIM + JOINT_DIM  # 61: rotations, shape offset, translation
LINEAR_MAX_STD_RAD = math.radians(4.0)  # above it the moments come from draws through MANO
MOMENT_DRAWS = 64  # antithetic pairs of the moments' draws (128 columns of the factor)
FACTOR_RANK = 2 * MOMENT_DRAWS
# the joint-space noise's floor, (0.1 mm)^2: the Woodbury capacitance I + V^T D^-1 V stays
# factorisable in float32 for factors V up to metres
NOISE_MIN_LOG_VAR = 2.0 * math.log(1e-4)
_MOMENT_SEED = 0  # the moments' draws are fixed: the same hand always gets the same Gaussian


def _moment_directions() -> Tensor:
    """``(M, 61)`` float64, the moments' fixed directions ``e_m``: Gaussian draws made
    orthogonal, so that ``sum_m e_m e_m^T = M I`` exactly and the draws' second moment holds
    the linearisation's ``J L L^T J^T`` without sampling error (and, by the antithetic pairs,
    no odd-order term). Made once, at import: an exported graph holds them as a constant."""
    gen = torch.Generator().manual_seed(_MOMENT_SEED)
    normals = torch.randn(MOMENT_DRAWS, STATE_DIM, generator=gen, dtype=torch.float64)
    orthonormal, _ = torch.linalg.qr(normals)  # (M, 61), orthonormal columns
    return math.sqrt(MOMENT_DRAWS) * orthonormal


_MOMENT_DIRECTIONS = _moment_directions()


def _moved(pose: HandPose, state: Tensor, vertices: bool) -> Tensor:
    """``(B, P)``: the flat joints (or vertices) of ``f(state (B, 61))``."""
    if vertices:
        points = pose.posed(state[:, :TANGENT_DIM]).vertices_m
    else:
        points = pose.moved_joints(state[:, :TANGENT_DIM])
    return (points + state[:, None, TANGENT_DIM:]).flatten(1)


def _drawn_moments(pose: HandPose, tangent_scale: Tensor, vertices: bool) -> Tensor:
    """``(n, P, 2M)``: the factor of the second moment about ``f(0)`` of the
    :data:`MOMENT_DRAWS` antithetic pairs ``x = +-L e_m`` for the ``n`` hands of ``pose``."""
    pose = pose.to(tangent_scale.dtype)
    count = tangent_scale.shape[0]
    normals = _MOMENT_DIRECTIONS.to(dtype=tangent_scale.dtype, device=tangent_scale.device)
    steps = torch.einsum("bij,mj->mbi", tangent_scale, normals)  # (M, n, 61)
    steps = torch.cat([steps, -steps]).flatten(0, 1)  # (2M n, 61), draw-major
    centre = _moved(pose, torch.zeros_like(tangent_scale[:, 0]), vertices)  # (n, P)
    draws = _moved(pose.repeat(FACTOR_RANK), steps, vertices).reshape(FACTOR_RANK, count, -1)
    return (draws - centre).permute(1, 2, 0) / math.sqrt(FACTOR_RANK)


def _linear_factor(pose: HandPose, tangent_scale: Tensor, vertices: bool) -> Tensor:
    """``J L (B, P, 61)``: the linearisation through MANO's exact Jacobian (closed form for the
    joints, forward-mode autodiff for the vertices) and the translation's identity."""
    jacobian = pose.vertex_jacobian() if vertices else pose.joint_jacobian()
    jacobian = jacobian.to(tangent_scale.dtype)
    points = jacobian.shape[1] // JOINT_DIM
    eye = torch.eye(JOINT_DIM, dtype=jacobian.dtype, device=jacobian.device)
    translation = eye.repeat(points, 1).expand(pose.batch_size, -1, -1)
    return torch.cat([jacobian, translation], dim=-1) @ tangent_scale


def state_factor(
    pose: HandPose, tangent_scale: Tensor, vertices: bool = False, linear_only: bool = False
) -> Tensor:
    """``V (B, P, 61 | 128)`` (61 columns where no hand needs draws) with ``V V^T`` the
    moments of ``f(x)``, ``x = L eps``, about ``f(0)`` for the 63 joint coordinates (``P =
    63``) or, with ``vertices``, the 2,334 vertex coordinates: the linearisation ``J L`` where
    every rotation's std is at most :data:`LINEAR_MAX_STD_RAD`, else the second moment of
    :data:`MOMENT_DRAWS` antithetic pairs of draws (see the module docstring); with
    ``linear_only`` the linearisation for every hand.

    Eagerly each hand gets only its own regime's work (no Jacobian for a hand that is drawn).
    Under ``torch.export`` (the ONNX export) every hand gets both and ``torch.where`` picks
    each hand's factor: the same numbers, without a branch on the predicted values."""
    rotation_std = tangent_scale[:, :ROTATION_DIM].square().sum(-1).amax(-1).sqrt()
    is_wide = rotation_std > LINEAR_MAX_STD_RAD
    if linear_only or not (torch.compiler.is_exporting() or is_wide.any()):
        return _linear_factor(pose, tangent_scale, vertices)  # 61 columns: no hand is drawn

    def padded(linear: Tensor) -> Tensor:
        return torch.cat([linear, linear.new_zeros(*linear.shape[:2], FACTOR_RANK - STATE_DIM)], -1)

    if torch.compiler.is_exporting():
        linear = padded(_linear_factor(pose, tangent_scale, vertices))
        drawn = _drawn_moments(pose, tangent_scale, vertices).to(linear.dtype)
        return torch.where(is_wide[:, None, None], drawn, linear)
    wide, narrow = torch.nonzero(is_wide).flatten(), torch.nonzero(~is_wide).flatten()
    moments = _drawn_moments(pose.index(wide), tangent_scale[wide], vertices)
    factor = moments.new_zeros(pose.batch_size, *moments.shape[1:]).index_copy(0, wide, moments)
    if len(narrow) == 0:
        return factor
    linear = _linear_factor(pose.index(narrow), tangent_scale[narrow], vertices)
    return factor.index_copy(0, narrow, padded(linear).to(factor.dtype))


class ManoTangentGaussian(LowRankGaussian):
    """The joints' Gaussian of a state ``x = L eps`` pushed through MANO (see the module
    docstring): ``N(mean, V V^T + diag(exp(log_var)))``.

    Args:
        mean: ``(B, 21, 3)`` (m), the predicted joints (``f(0)`` in the pose model).
        log_var: ``(B, 63)`` the joint-space noise's log-variances (log m^2).
        tangent_scale: ``(B, 61, 61)`` ``L``; rows and columns: 48 rotation (rad), 10 shape,
            3 translation (m) coordinates.
        pose: the ``B`` predicted MANO poses ``x`` moves.

    The capacitance is factorised in float64: the factor of a confident hand is large against
    the noise floor and float32 rounding can make it indefinite (the dense head's fine-tune hit
    it at 128 columns).
    """

    capacitance_dtype = torch.float64

    def __init__(
        self, mean: Tensor, log_var: Tensor, tangent_scale: Tensor, pose: HandPose
    ) -> None:
        mean = promote(mean)
        check_shape("mean", mean, (None, OUT_DIM // JOINT_DIM, JOINT_DIM))
        batch = mean.shape[0]
        check_shape("tangent_scale", tangent_scale, (batch, STATE_DIM, STATE_DIM))
        if pose.batch_size != batch:
            raise ValueError(f"pose: expected {batch} poses, got {pose.batch_size}")
        log_var = promote(log_var).to(mean.dtype)
        self.tangent_scale = promote(tangent_scale).to(mean.dtype)
        self.pose = pose
        with torch.autocast(device_type=mean.device.type, enabled=False):
            factor = state_factor(pose, self.tangent_scale)
            std = torch.exp(0.5 * log_var).unsqueeze(-1)
        super().__init__(mean, log_var, factor / std)

    def _parameters(self) -> tuple[Tensor, Tensor, Tensor]:
        return self._mean, self.log_var, self.tangent_scale

    def _options(self) -> dict[str, object]:
        return {"pose": self.pose}

    def to(self, dtype: torch.dtype) -> ManoTangentGaussian:
        """The same distribution in ``dtype``, its poses too (the factor is formed again)."""
        mean, log_var, scale = (p.to(dtype) for p in self._parameters())
        return ManoTangentGaussian(mean, log_var, scale, self.pose.to(dtype))

    def detach_mean(self) -> ManoTangentGaussian:
        """The gradient into ``mean`` and into the poses (through the Jacobian) stopped."""
        return ManoTangentGaussian(
            self._mean.detach(), self.log_var, self.tangent_scale, self.pose.detach()
        )

    @property
    def joint_factor(self) -> Tensor:
        """``V (B, 63, 61 | 128)`` (m), the joints' factor beside the noise."""
        return self.cov_factor

    @functools.cached_property
    @full_precision
    def vertex_factor(self) -> Tensor:
        """``V_v (B, 2334, 61 | 128)`` (m): the vertices' factor, as the joints' (vertex Jacobian by
        forward-mode autodiff; draws through MANO where the rotations are wide)."""
        return state_factor(self.pose.to(self.dtype), self.tangent_scale, vertices=True)

    @functools.cached_property
    @full_precision
    def vertex_noise_var(self) -> Tensor:
        """``(B,)`` (m^2): each vertex coordinate's noise variance, the joints' mean one."""
        return self.log_var.exp().mean(-1)

    @full_precision
    def vertex_gaussian(self, wrist_relative: bool = True) -> LowRankGaussian:
        """The Gaussian over the ``(B, 778, 3)`` vertices around the posed hands' vertices,
        ``N(v, V_v V_v^T + s^2 I)`` with ``s^2`` :attr:`vertex_noise_var`; with
        ``wrist_relative`` (the frame the evaluation scores) over ``v - wrist``: the factor
        ``V_v - V_wrist`` beside the wrist's own noise, which every vertex shares (3 more
        columns)."""
        posed = self.pose.to(self.dtype).posed()  # in the hand layer's dtype
        vertices, factor = posed.vertices_m.to(self.dtype), self.vertex_factor
        if wrist_relative:
            points = vertices.shape[1]
            vertices = vertices - posed.joints_m[:, :1].to(self.dtype)
            factor = factor - self.cov_factor[:, :JOINT_DIM].repeat(1, points, 1)
            wrist_std = torch.exp(0.5 * self.log_var[:, :JOINT_DIM])  # (B, 3)
            shared = -torch.diag_embed(wrist_std).repeat(1, points, 1)  # (B, 2334, 3)
            factor = torch.cat([factor, shared], dim=-1)
        noise = self.vertex_noise_var[:, None].expand(-1, factor.shape[1])
        return LowRankGaussian(vertices, noise.log(), factor / noise.sqrt()[..., None])

    @full_precision
    def hands(
        self, sample_shape: tuple[int, ...] = (), generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Whole MANO hands ``f(L eps)``: joints ``(*sample_shape, B, 21, 3)`` and vertices
        ``(*sample_shape, B, 778, 3)`` (m), without the joint-space noise, so every draw is a
        hand (its bones change only with the shape offset)."""
        shape = torch.Size(sample_shape)
        count, batch = math.prod(shape), self.batch_size
        eps = torch.randn(
            count, batch, STATE_DIM, generator=generator, device=self.device, dtype=self.dtype
        )
        state = torch.einsum("bij,sbj->sbi", self.tangent_scale, eps).flatten(0, 1)
        out = self.pose.to(self.dtype).repeat(count).posed(state[:, :TANGENT_DIM])
        shift = state[:, None, TANGENT_DIM:]
        joints = (out.joints_m.to(self.dtype) + shift).reshape(*shape, batch, -1, JOINT_DIM)
        vertices = (out.vertices_m.to(self.dtype) + shift).reshape(*shape, batch, -1, JOINT_DIM)
        return joints, vertices

    @full_precision
    def score_draws(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """``(N, B, 21, 3)``: hands through MANO (joints only, :meth:`HandPose.moved_joints`)
        around the mean, plus the joint-space noise: the draws the energy score reads."""
        batch = self.batch_size
        eps = torch.randn(num_samples, batch, STATE_DIM + self.dim, generator=generator,
                          device=self.device, dtype=self.dtype)  # fmt: skip
        state = torch.einsum("bij,sbj->sbi", self.tangent_scale, eps[..., :STATE_DIM])
        pose = self.pose.to(self.dtype)
        moved = _moved(pose.repeat(num_samples), state.flatten(0, 1), vertices=False)
        centre = _moved(pose, torch.zeros_like(state[0]), vertices=False)  # (B, 63)
        noise = torch.exp(0.5 * self.log_var) * eps[..., STATE_DIM:]  # (N, B, 63)
        draws = moved.reshape(num_samples, batch, -1) - centre + noise
        return self.flat_mean + draws


class _ManoTangentBase(UncertaintyHead):
    """Shared by the two scales: the joint-space noise ``log_var`` (F -> d) and the state's
    scale ``L`` (:meth:`tangent_scale`, per subclass)."""

    needs_pose = True
    joints_only = True
    covers_vertices = True
    noise_std_m = 0.003  # the joint-space noise a fresh head starts from
    rotation_std_rad = 0.03  # and the rotations' std (rad), inside the linear regime
    shape_std = 0.3
    translation_std_m = 0.005

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        self.log_var = nn.Linear(in_features, self.out_dim)
        nn.init.constant_(self.log_var.bias, 2.0 * math.log(self.noise_std_m))

    def tangent_scale(self, features: Tensor) -> Tensor:
        """``L (B, 61, 61)`` for ``features (B, F)``."""
        raise NotImplementedError

    def distribution(
        self, features: Tensor, mean: Tensor, pose: HandPose | None = None
    ) -> ManoTangentGaussian:
        assert pose is not None  # forward checks it
        dtype = torch.promote_types(features.dtype, torch.float32)
        raw = self.log_var(features).to(dtype)  # kept above NOISE_MIN_LOG_VAR, smoothly:
        log_var = NOISE_MIN_LOG_VAR + nn.functional.softplus(raw - NOISE_MIN_LOG_VAR)
        return ManoTangentGaussian(
            mean.to(dtype), log_var, self.tangent_scale(features).to(dtype), pose
        )


def _initial_log_std() -> Tensor:
    """``(61,)`` the log-std a fresh head starts from: rotations, shape, translation."""
    std = torch.cat(
        [
            torch.full((ROTATION_DIM,), _ManoTangentBase.rotation_std_rad),
            torch.full((NUM_BETAS,), _ManoTangentBase.shape_std),
            torch.full((JOINT_DIM,), _ManoTangentBase.translation_std_m),
        ]
    )
    return std.log()


@register_head
class ManoTangentHead(_ManoTangentBase):
    """The rotations follow MANO's kinematic tree: ``omega_k = A_k omega_p(k) + C_k e_k`` with
    ``C_k = diag(exp(a_k)) (I + N_k)`` lower triangular (``rotation_log_std``,
    ``rotation_offdiag``) and ``A_k (3, 3)`` (``rotation_link``, the 15 joints below the wrist),
    so a finger's joints bend together; the shape offset has independent stds
    (``shape_log_std``), the translation a 3x3 lower-triangular scale (``translation``: 3 log
    stds, 3 off-diagonals). ``48 + 48 + 135 + 10 + 6 + d = 310`` outputs."""

    kind = "mano_tangent"
    parameter_note = "beyond the paper: MANO's tangent space, 247 + d_o outputs"

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        state = 2 * ROTATION_DIM + 9 * (NUM_ROTATIONS - 1) + NUM_BETAS + 2 * JOINT_DIM
        return f"d_f (2 d_o + {state})", d_f * (2 * d_o + state)

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        initial = _initial_log_std()
        self.rotation_log_std = nn.Linear(in_features, ROTATION_DIM)
        self.rotation_offdiag = nn.Linear(in_features, ROTATION_DIM)
        self.rotation_link = nn.Linear(in_features, 9 * (NUM_ROTATIONS - 1))
        self.shape_log_std = nn.Linear(in_features, NUM_BETAS)
        self.translation = nn.Linear(in_features, 2 * JOINT_DIM)
        for layer in (self.rotation_offdiag, self.rotation_link, self.translation):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        # every hand starts inside the linear regime (a default initialisation would spread
        # the rotations' stds by exp(+-1) over the features, past LINEAR_MAX_STD_RAD)
        nn.init.zeros_(self.rotation_log_std.weight)
        with torch.no_grad():
            self.rotation_log_std.bias.copy_(initial[:ROTATION_DIM])
            self.shape_log_std.bias.copy_(initial[ROTATION_DIM:TANGENT_DIM])
            self.translation.bias[:JOINT_DIM].copy_(initial[TANGENT_DIM:])
        rows, cols = torch.tril_indices(JOINT_DIM, JOINT_DIM, offset=-1)
        self.register_buffer("_tril_rows", rows, persistent=False)
        self.register_buffer("_tril_cols", cols, persistent=False)

    def _tril(self, log_std: Tensor, offdiag: Tensor) -> Tensor:
        """``(..., 3)`` log stds and ``(..., 3)`` off-diagonals -> ``(..., 3, 3)`` scales."""
        unit = torch.eye(JOINT_DIM, dtype=log_std.dtype, device=log_std.device)
        unit = unit.expand(*log_std.shape[:-1], -1, -1).clone()
        unit[..., self._tril_rows, self._tril_cols] = offdiag
        return torch.exp(log_std).unsqueeze(-1) * unit

    def tangent_scale(self, features: Tensor) -> Tensor:
        b = features.shape[0]
        dtype = torch.promote_types(features.dtype, torch.float32)
        own = self._tril(
            self.rotation_log_std(features).to(dtype).reshape(b, NUM_ROTATIONS, JOINT_DIM),
            self.rotation_offdiag(features).to(dtype).reshape(b, NUM_ROTATIONS, JOINT_DIM),
        )  # (B, 16, 3, 3)
        links = self.rotation_link(features).to(dtype).reshape(b, -1, JOINT_DIM, JOINT_DIM)
        rows: list[Tensor] = []  # each joint's rows of L over the rotation columns, (B, 3, 48)
        for k, parent in enumerate(MANO_PARENTS):
            block = own.new_zeros(b, JOINT_DIM, ROTATION_DIM)
            block[:, :, JOINT_DIM * k : JOINT_DIM * (k + 1)] = own[:, k]
            if parent >= 0:
                block = block + links[:, k - 1] @ rows[parent]
            rows.append(block)
        rotations = torch.cat(rows, dim=1)  # (B, 48, 48)
        shape = torch.diag_embed(self.shape_log_std(features).to(dtype).exp())
        translation = self.translation(features).to(dtype)
        shift = self._tril(translation[:, :JOINT_DIM], translation[:, JOINT_DIM:])
        return _block_diagonal(rotations, shape, shift)


def _block_diagonal(*blocks: Tensor) -> Tensor:
    """``(B, n_i, n_i)`` blocks -> ``(B, sum n_i, sum n_i)`` block-diagonal."""
    size = sum(block.shape[-1] for block in blocks)
    out = blocks[0].new_zeros(blocks[0].shape[0], size, size)
    start = 0
    for block in blocks:
        end = start + block.shape[-1]
        out[:, start:end, start:end] = block
        start = end
    return out


@register_head
class ManoTangentFullHead(_ManoTangentBase):
    """A dense lower-triangular ``L`` over the whole state (``scale_tril``: its 61 x 62 / 2
    entries, the diagonal as log stds), ``1891 + d`` outputs."""

    kind = "mano_tangent_full"
    parameter_note = "beyond the paper: MANO's tangent space, dense scale, 1891 + d_o outputs"

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        entries = STATE_DIM * (STATE_DIM + 1) // 2
        return f"d_f (2 d_o + {entries})", d_f * (2 * d_o + entries)

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        rows, cols = torch.tril_indices(STATE_DIM, STATE_DIM)
        self.register_buffer("_rows", rows, persistent=False)
        self.register_buffer("_cols", cols, persistent=False)
        self.scale_tril = nn.Linear(in_features, len(rows))
        nn.init.zeros_(self.scale_tril.weight)
        self.register_buffer("_diagonal", rows == cols, persistent=False)
        with torch.no_grad():
            bias = torch.zeros(len(rows))
            bias[self._diagonal] = _initial_log_std()
            self.scale_tril.bias.copy_(bias)

    def tangent_scale(self, features: Tensor) -> Tensor:
        dtype = torch.promote_types(features.dtype, torch.float32)
        entries = self.scale_tril(features).to(dtype)
        entries = torch.where(self._diagonal, entries.exp(), entries)
        scale = entries.new_zeros(features.shape[0], STATE_DIM, STATE_DIM)
        scale[:, self._rows, self._cols] = entries
        return scale
