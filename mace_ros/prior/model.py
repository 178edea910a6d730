"""The paper's autoregressive IK prior: p(q | c) = prod_i p(q_i | c, q_1..q_{i-1}).

The condition c is the tip position (3, the paper's prior) or the tip pose: position and the 6-D
rotation representation (the first two columns of R, continuous where quaternions and Euler angles
are not), 9 values. Positions are standardised with the training data's statistics; the 6-D part is
already of unit scale.

Each joint has its own 5 x 200 LeakyReLU net that outputs a 2-component 1-D Gaussian mixture,
truncated to the joint's limits so that every sample is valid and `log_prob` is the density the
samples were drawn from (the IS baseline needs that). The 7 nets are stored as stacked weight
tensors: `log_prob` evaluates all of them in one batched matmul per layer, `sample` runs them in
sequence (joint i needs joint i-1) but still batches over every sample and target.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import torch
from torch import nn
from torch.nn import functional as F

from mace_ros.errors import InvalidInputError
from mace_ros.prior import kernel
from mace_ros.world.robot import axis_rotations, rotation_generators
from mace_ros.world.rotation import six_d

LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)
CONDITION_DIMS = {"position": 3, "pose": 9}
# A compiled pass of fewer rows runs in float32 whatever the precision: bfloat16's matmuls are torch's,
# ~40 dispatches a pass, and below this many rows they cost more than float32's arithmetic (one
# thread, 16 rows: 0.97 ms float32 against 1.62 ms bfloat16; 64 rows: even; 256: 6.9 against 3.6).
FLOAT32_PASS_BELOW = 64


@dataclass(frozen=True)
class PriorConfig:
    dof: int = 7
    hidden: int = 200
    layers: int = 5
    components: int = 2
    min_std: float = 0.0025  # radians: keeps the likelihood bounded on near-duplicate data
    mean_range: float = 1.1  # mixture means live within 1.1 x the joint half-range around its centre
    leaky_slope: float = 0.01
    condition: Literal["position", "pose"] = "position"  # what the prior is conditioned on
    # Each joint's net also sees the target in that joint's frame (before its own rotation), placed by
    # the joints drawn before it: the forward kinematics a plain net must learn from the raw angles.
    # A UR5's wrist_2 given the four joints before it has one solution; plain nets drew it with either
    # sign, 50/50 (its single-sample median tip error 7.5 cm; 0.3 cm with these features).
    frame_features: bool = False

    @property
    def condition_dim(self) -> int:
        return CONDITION_DIMS[self.condition]

    @property
    def feature_dim(self) -> int:
        """Inputs of each net beyond the condition and the joints: the target's position (and, for a pose
        prior, its rotation's first two columns) in the joint's frame."""
        return 0 if not self.frame_features else CONDITION_DIMS[self.condition]

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def log_normal_mass(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """log(Phi(b) - Phi(a)) for a < b, accurate in both tails (mirrors to the lower tail)."""
    flip = a > 0
    lo, hi = torch.where(flip, -b, a), torch.where(flip, -a, b)
    log_hi, log_lo = torch.special.log_ndtr(hi), torch.special.log_ndtr(lo)
    return log_hi + torch.log1p(-torch.exp(log_lo - log_hi).clamp(max=1 - 1e-7))


def native_bfloat16(device: torch.device) -> bool:
    if device.type == "cuda":
        return True
    cpu = torch.cpu
    return any(getattr(cpu, probe, lambda: False)() for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"))


class AutoregressiveGMM(nn.Module):
    """Joint configurations given tip positions or poses; batched over targets and samples."""

    def __init__(
        self,
        lower: torch.Tensor,
        upper: torch.Tensor,
        position_mean: torch.Tensor,
        position_std: torch.Tensor,
        config: PriorConfig = PriorConfig(),
        chain: tuple[torch.Tensor, torch.Tensor] | None = None,
    ):
        """`chain`: the arm's joint offsets and axes (`RobotModel.joint_offsets`), needed by frame
        features (a loaded checkpoint brings its own)."""
        super().__init__()
        d, h, k = config.dof, config.hidden, config.components
        if lower.shape != (d,) or upper.shape != (d,):
            raise InvalidInputError(f"limits must have shape ({d},)")
        if config.condition not in CONDITION_DIMS:
            raise InvalidInputError(f"condition must be one of {sorted(CONDITION_DIMS)}, got {config.condition!r}")
        self.config = config
        c = config.condition_dim
        in_dim = c + d - 1 + config.feature_dim
        self.register_buffer("lower", lower.float().clone())
        self.register_buffer("upper", upper.float().clone())
        self.register_buffer("position_mean", position_mean.float().clone())
        self.register_buffer("position_std", position_std.float().clone())
        if config.frame_features:
            offsets, axes = chain if chain is not None else (torch.eye(4).repeat(d, 1, 1), torch.zeros(d, 3))
            if offsets.shape != (d, 4, 4) or axes.shape != (d, 3):
                raise InvalidInputError(f"frame features need {d} joint offsets (4 x 4) and axes, got {tuple(offsets.shape)}, {tuple(axes.shape)}")
            self.register_buffer("joint_offset", offsets.float().clone())
            self.register_buffer("joint_axis", axes.float().clone())
        # Net i sees the condition, joints 1..i-1 and its own frame features only.
        mask = torch.zeros(d, in_dim, 1)
        for i in range(d):
            mask[i, : c + i] = 1
            mask[i, c + d - 1 :] = 1
        self.register_buffer("input_mask", mask)
        self.w_in = nn.Parameter(self._init(d, in_dim, h))
        self.b_in = nn.Parameter(torch.zeros(d, 1, h))
        # One parameter per hidden layer (each stacks the 7 joints' nets): a single stacked tensor
        # would make backward concatenate the layers' gradients, a quarter of an Adam step.
        self.w_hidden = nn.ParameterList(nn.Parameter(self._init(d, h, h)) for _ in range(config.layers - 1))
        self.b_hidden = nn.ParameterList(nn.Parameter(torch.zeros(d, 1, h)) for _ in range(config.layers - 1))
        self.w_out = nn.Parameter(self._init(d, h, 3 * k) * 0.1)
        self.b_out = nn.Parameter(torch.zeros(d, 1, 3 * k))
        if config.condition == "pose":
            # Start the mixtures wide (std ~0.7 x the half-range, softplus unsaturated). A pose fixes
            # all but one degree of freedom, so the conditionals are narrow; from the paper's narrow
            # start, training first flattens every joint to the uniform density and then stalls there
            # for hundreds of steps. The position prior keeps the paper's start (its retrain reproduces).
            with torch.no_grad():
                self.b_out[..., 2 * k :] = 2.0
        self.compute_dtype = torch.float32
        self.compiled = True  # sample a frozen float32 model on the CPU with the compiled pass (`kernel.py`)

    def set_compiled(self, compiled: bool) -> "AutoregressiveGMM":
        """Whether sampling may take the compiled pass (False: always the torch path, the reference)."""
        self.compiled = bool(compiled)
        return self

    def set_precision(self, precision: str) -> "AutoregressiveGMM":
        """'float32', 'bfloat16' for the hidden layers (mixture heads stay float32), or 'auto'.

        'auto' picks bfloat16 on CUDA and on CPUs with native bfloat16 matmuls (AVX512-BF16/AMX).
        On CPUs with AMX/AVX512-BF16 the hidden matmuls run ~2-3x faster in bfloat16, and sampling
        quality is unchanged within noise (see bench/reports/prior.md); training stays float32.
        """
        dtypes = {"float32": torch.float32, "bfloat16": torch.bfloat16}
        if precision == "auto":
            precision = "bfloat16" if native_bfloat16(self.lower.device) else "float32"
        if precision not in dtypes:
            raise InvalidInputError(f"precision must be one of {sorted(dtypes)}, got {precision!r}")
        self.compute_dtype = dtypes[precision]
        return self

    @staticmethod
    def _init(d: int, fan_in: int, fan_out: int) -> torch.Tensor:
        bound = 1 / math.sqrt(fan_in)
        return torch.empty(d, fan_in, fan_out).uniform_(-bound, bound)

    @property
    def dof(self) -> int:
        return self.config.dof

    @property
    def condition_dim(self) -> int:
        return self.config.condition_dim

    @property
    def half_range(self) -> torch.Tensor:
        return (self.upper - self.lower) / 2

    @property
    def centre(self) -> torch.Tensor:
        return (self.upper + self.lower) / 2

    # ---- input handling ----------------------------------------------------------------------
    def condition(self, position: torch.Tensor, rotation: torch.Tensor | None = None) -> torch.Tensor:
        """This prior's condition vectors for targets: positions (T, 3) and, for a pose prior,
        rotation matrices (T, 3, 3) → (T, condition_dim). A position prior ignores `rotation`."""
        position = torch.as_tensor(position, dtype=torch.float32, device=self.lower.device)
        if position.shape[-1:] != (3,):
            raise InvalidInputError(f"target positions must have shape (T, 3), got {tuple(position.shape)}")
        position = position.reshape(-1, 3)
        if self.config.condition == "position":
            return position
        if rotation is None:
            raise InvalidInputError("a pose prior needs the target orientation")
        rotation = torch.as_tensor(rotation, dtype=torch.float32, device=self.lower.device)
        if rotation.shape[-2:] != (3, 3) or rotation.reshape(-1, 3, 3).shape[0] != position.shape[0]:
            raise InvalidInputError(f"target rotations must have shape (T, 3, 3) for {position.shape[0]} positions, got {tuple(rotation.shape)}")
        return torch.cat([position, six_d(rotation.reshape(-1, 3, 3))], dim=1)

    def check_targets(self, target: torch.Tensor) -> torch.Tensor:
        """Condition vectors (T, condition_dim) or one (condition_dim,), validated, as a (T, c) batch."""
        target = torch.as_tensor(target, dtype=torch.float32, device=self.lower.device)
        c = self.condition_dim
        if target.ndim == 1:
            target = target.unsqueeze(0)
        if target.ndim != 2 or target.shape[1] != c:
            raise InvalidInputError(f"targets must have shape (T, {c}) for a {self.config.condition} prior, got {tuple(target.shape)}")
        if not torch.isfinite(target).all():
            raise InvalidInputError("targets contain NaN or inf")
        return target

    def _normalise_condition(self, target: torch.Tensor) -> torch.Tensor:
        pos = (target[:, :3] - self.position_mean) / self.position_std
        return torch.cat([pos, target[:, 3:]], dim=1) if target.shape[1] > 3 else pos

    def _normalise(self, target: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        joints = (q[:, : self.dof - 1] - self.centre[: self.dof - 1]) / self.half_range[: self.dof - 1]
        return torch.cat([self._normalise_condition(target), joints], dim=1)

    # ---- frame features ----------------------------------------------------------------------
    @property
    def feature_scale(self) -> float:
        return float(self.position_std.mean())

    def _first_frame(self, rows: int) -> torch.Tensor:
        """(rows, 4, 4) joint 1's frame in the base frame."""
        return self.joint_offset[0].expand(rows, 4, 4)

    def _next_frame(self, frame: torch.Tensor, i: int, qi: torch.Tensor) -> torch.Tensor:
        """Joint i+1's frame from joint i's and joint i's angles (rows,): Rodrigues about its axis, as the
        robot's own forward kinematics turns it."""
        turn = axis_rotations(rotation_generators(self.joint_axis[i]), qi.float())
        return frame @ turn @ self.joint_offset[i + 1]

    def _features(self, frame: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(rows, feature_dim): the target (raw condition vectors (rows, c)) in these frames."""
        rotation_t = frame[:, :3, :3].transpose(1, 2)
        position = (rotation_t @ (target[:, :3] - frame[:, :3, 3]).unsqueeze(-1)).squeeze(-1) / self.feature_scale
        if self.config.condition == "position":
            return position
        columns = rotation_t @ target[:, 3:].reshape(-1, 2, 3).transpose(1, 2)  # the rotation's first two columns
        return torch.cat([position, columns[:, :, 0], columns[:, :, 1]], dim=1)

    def _inputs(self, target: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Every net's input for configurations q (B, dof) of targets (B, c): (dof, B, in)."""
        x = self._normalise(target, q).unsqueeze(0).expand(self.dof, -1, -1)
        if not self.config.frame_features:
            return x
        with torch.no_grad():  # of the data alone: training's backward need not walk the frames
            frame, features = self._first_frame(len(q)), []
            for i in range(self.dof):
                features.append(self._features(frame, target))
                if i < self.dof - 1:
                    frame = self._next_frame(frame, i, q[:, i])
        return torch.cat([x, torch.stack(features)], dim=2)

    def _mixture(self, out: torch.Tensor, joint: slice) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Raw net outputs (J, B, 3K) → log-weights, means, stds (each (J, B, K)) in radians."""
        k = self.config.components
        half = self.half_range[joint].view(-1, 1, 1)
        log_w = torch.log_softmax(out[..., :k], dim=-1)
        mean = self.centre[joint].view(-1, 1, 1) + half * self.config.mean_range * torch.tanh(out[..., k : 2 * k])
        std = self.config.min_std + half * F.softplus(out[..., 2 * k :] - 2.0)
        return log_w, mean, std

    def _hidden(self, x: torch.Tensor, joint: slice) -> torch.Tensor:
        """Run the nets of `joint` on x (J, B, in) → raw mixture outputs (J, B, 3K), float32."""
        if self.compute_dtype is not torch.float32:
            with torch.autocast(device_type=x.device.type, dtype=self.compute_dtype):
                return self._layers(x, joint, self._weights()).float()
        return self._layers(x, joint, self._weights())

    def _weights(self, dtype: torch.dtype | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight, bias) per layer, input to output, optionally cast to `dtype`.

        A frozen model (no parameter requires grad: a loaded prior, a finished posterior) keeps its
        cast copy: casting and masking cost sampling a third of its time. A model being trained
        casts on every call; an optimiser changes its weights without notice (fused Adam does not
        even bump the tensors' versions)."""
        layers = [(self.w_in * self.input_mask, self.b_in), *zip(self.w_hidden, self.b_hidden), (self.w_out, self.b_out)]
        if any(p.requires_grad for p in self.parameters()):
            self.__dict__.pop("_cast", None)  # being trained: a copy made before is stale once it is frozen again
            return layers if dtype is None else [(w.to(dtype), b.to(dtype)) for w, b in layers]
        if dtype is None:
            return layers
        key = (dtype, *(p.data_ptr() for p in self.parameters()))
        cached = self.__dict__.get("_cast")
        if cached is None or cached[0] != key:
            self.__dict__["_cast"] = cached = (key, [(w.to(dtype), b.to(dtype)) for w, b in layers])
        return cached[1]

    def load_state_dict(self, *args, **kwargs):
        self.__dict__.pop("_cast", None)  # same storage, new values
        self.__dict__.pop("_kernel_arrays", None)
        return super().load_state_dict(*args, **kwargs)

    def __getstate__(self) -> dict:
        """Copies and pickles (to the solver process) leave the cast weights behind: they are remade."""
        state = dict(super().__getstate__())
        state.pop("_cast", None)
        state.pop("_kernel_arrays", None)
        return state

    def _layers(self, x: torch.Tensor, joint: slice, layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        # Without autograd the activations can overwrite their inputs.
        activation = F.leaky_relu if torch.is_grad_enabled() else F.leaky_relu_
        full = joint == slice(None)
        h = x
        for k, (w, b) in enumerate(layers):
            h = torch.baddbmm(b if full else b[joint], h, w if full else w[joint])
            if k < len(layers) - 1:
                h = activation(h, self.config.leaky_slope)
        return h

    # ---- density -----------------------------------------------------------------------------
    def log_prob(self, q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """log p(q | target) for q (B, dof) and target (B, c) or (c,) broadcast; returns (B,)."""
        q = torch.as_tensor(q, dtype=torch.float32, device=self.lower.device)
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise InvalidInputError(f"configurations must have shape (B, {self.dof}), got {tuple(q.shape)}")
        target = self.check_targets(target).expand(q.shape[0], self.condition_dim)
        out = self._hidden(self._inputs(target, q), slice(None))
        return self._joint_log_prob(out, q.T, slice(None)).sum(dim=0)

    def _joint_log_prob(self, out: torch.Tensor, qj: torch.Tensor, joint: slice) -> torch.Tensor:
        """Truncated-mixture log density of qj (J, B) under raw outputs (J, B, 3K)."""
        log_w, mean, std = self._mixture(out, joint)
        lo, hi = self.lower[joint].view(-1, 1, 1), self.upper[joint].view(-1, 1, 1)
        z = (qj.unsqueeze(-1) - mean) / std
        log_component = -0.5 * z * z - torch.log(std) - LOG_SQRT_2PI - log_normal_mass((lo - mean) / std, (hi - mean) / std)
        return torch.logsumexp(log_w + log_component, dim=-1)

    # ---- sampling ----------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, target: torch.Tensor, n: int, generator: torch.Generator | None = None, temperature: float = 1.0) -> torch.Tensor:
        """n samples per target: (T, c) → (T, n, dof); a single (c,) target gives (n, dof).

        `temperature` > 1 draws from a broadened model: each joint's mixture logits divided by it and
        its standard deviations multiplied by it. A request for many full-pose answers uses it: a
        sharp prior's draws refine onto the same few solutions (see `SolveOptions`)."""
        single = torch.as_tensor(target).ndim == 1
        target = self.check_targets(target)
        if n < 1:
            raise InvalidInputError(f"number of samples must be positive, got {n}")
        if not temperature > 0:
            raise InvalidInputError(f"temperature must be positive, got {temperature}")
        t, c, device, dtype = target.shape[0], self.condition_dim, self.lower.device, self.compute_dtype
        compiled = self._compiled_pass()
        whole_pass_compiled = compiled and (dtype is torch.float32 or t * n < FLOAT32_PASS_BELOW)
        x = torch.zeros(t * n, c + self.dof - 1 + self.config.feature_dim, device=device,
                        dtype=torch.float32 if whole_pass_compiled else dtype)
        x[:, :c] = self._normalise_condition(target).repeat_interleave(n, dim=0)
        rows_target = target.repeat_interleave(n, dim=0) if self.config.frame_features else None
        if whole_pass_compiled:
            uniforms = torch.stack([torch.rand(t * n, 2, generator=generator, dtype=torch.float64) for _ in range(self.dof)])
            q = torch.from_numpy(kernel.sample_rows(self._net_arrays(), x.numpy(), uniforms.numpy(),
                                                    None if rows_target is None else rows_target.numpy(), temperature)).view(t, n, self.dof)
            return q[0] if single else q
        layers = self._weights(dtype)  # cast once, not once per matmul as autocast would
        net = self._net_arrays() if compiled else None  # its cache key reads every parameter: once a pass, not a joint
        q = torch.empty(t * n, self.dof, device=device)
        activation, slope = F.leaky_relu_, self.config.leaky_slope
        walk = kernel.FrameWalk(net, rows_target.numpy()) if rows_target is not None and net is not None else None
        frame = self._first_frame(t * n) if rows_target is not None and walk is None else None
        features = torch.empty(t * n, self.config.feature_dim) if walk is not None else None
        for i in range(self.dof):
            if walk is not None:
                walk.write(features.numpy(), 0)
                x[:, c + self.dof - 1 :] = features
            elif frame is not None:
                x[:, c + self.dof - 1 :] = self._features(frame, rows_target)
            # One joint's net as plain 2-D matmuls: for the few hundred rows a request draws they take
            # a fifth less time than the batched form training uses.
            h = x
            for k, (w, b) in enumerate(layers):
                h = torch.addmm(b[i, 0], h, w[i])
                if k < len(layers) - 1:
                    h = activation(h, slope)
            if net is not None:  # bfloat16 matmuls here, the mixture's draw compiled (the same uniforms, in the same order)
                u = torch.rand(t * n, 2, generator=generator, dtype=torch.float64)
                q[:, i] = torch.from_numpy(kernel.draw_joint(net, h.float().numpy(), u.numpy(), i, temperature))
            else:
                q[:, i] = self._sample_joint(h.float().unsqueeze(0), i, generator, temperature)
            if i < self.dof - 1:
                x[:, c + i] = (q[:, i] - self.centre[i]) / self.half_range[i]
                if walk is not None:
                    walk.advance(i, q[:, i].numpy())
                elif frame is not None:
                    frame = self._next_frame(frame, i, q[:, i])
        q = q.view(t, n, self.dof)
        return q[0] if single else q

    @torch.no_grad()
    def complete(self, q: torch.Tensor, first: int, target: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """q (B, dof) with joints `first`.. drawn anew given joints ..first-1 and the target (B, c): one
        sample of each row's remaining conditionals, on the torch path. Which joint's conditional is
        wrong shows where a prior's single-sample error comes from (`bench prior`)."""
        target = self.check_targets(target).expand(len(q), self.condition_dim)
        q = torch.as_tensor(q, dtype=torch.float32, device=self.lower.device).clone()
        for i in range(first, self.dof):  # net i's input reads joints before i only: those already final
            q[:, i] = self._sample_joint(self._hidden(self._inputs(target, q)[i : i + 1], slice(i, i + 1)), i, generator)
        return q

    def _compiled_pass(self) -> bool:
        """The compiled pass serves sampling on the CPU of a frozen model (one being tuned changes its
        weights every step: its arrays would be stale): the whole pass in float32, the mixture's draws
        in bfloat16 (whose matmuls stay torch's)."""
        if any(p.requires_grad for p in self.parameters()):
            self.__dict__.pop("_kernel_arrays", None)  # an optimiser may change the weights in place without notice
            return False
        return self.compiled and self.lower.device.type == "cpu"

    def _net_arrays(self) -> kernel.NetArrays:
        key = tuple((p.data_ptr(), p._version) for p in self.parameters())
        cached = self.__dict__.get("_kernel_arrays")
        if cached is None or cached[0] != key:
            self.__dict__["_kernel_arrays"] = cached = (key, kernel.net_arrays(self))
        return cached[1]

    def _sample_joint(self, out: torch.Tensor, i: int, generator: torch.Generator | None, temperature: float = 1.0) -> torch.Tensor:
        """Draw joint i from its truncated mixture (at `temperature`, see `sample`), by inverse CDF of the chosen component."""
        log_w, mean, std = (v[0] for v in self._mixture(out, slice(i, i + 1)))
        if temperature != 1.0:
            log_w, std = torch.log_softmax(log_w / temperature, dim=-1), std * temperature
        u = torch.rand(mean.shape[0], 2, generator=generator, dtype=torch.float64, device=out.device)
        component = (u[:, :1] > log_w.exp().cumsum(-1)[:, :-1].double()).sum(-1, keepdim=True)
        mean = mean.gather(-1, component)[:, 0].double()
        std = std.gather(-1, component)[:, 0].double()
        lo, hi = float(self.lower[i]), float(self.upper[i])
        cdf_lo, cdf_hi = torch.special.ndtr((lo - mean) / std), torch.special.ndtr((hi - mean) / std)
        x = mean + std * torch.special.ndtri(cdf_lo + u[:, 1] * (cdf_hi - cdf_lo))
        # Far in a tail the CDF underflows; the truncated mass then sits at the nearest limit.
        x = torch.where(torch.isfinite(x), x, mean)
        return x.clamp(lo, hi).float()

    def copy(self) -> "AutoregressiveGMM":
        """An independent copy, so tuning never touches the prior's parameters."""
        clone = AutoregressiveGMM(self.lower, self.upper, self.position_mean, self.position_std, self.config)
        clone.load_state_dict(self.state_dict())
        clone.compute_dtype = self.compute_dtype
        clone.compiled = self.compiled
        return clone.to(self.lower.device)
