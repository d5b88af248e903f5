"""The stage-1 policy object: normalise a cloud, encode it once, denoise N candidates in one pass.

``DiffusionPolicy.propose`` is what the step loop calls. It is seeded: the same seed,
cloud and weights give the same candidates, and every ``Candidates`` says which
weights (``model_id``) and which seed produced it, so a session can reproduce it.
"""

from __future__ import annotations

import logging
import secrets
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
import torch

from hardware.cloud import PointCloud
from hardware.primitives import Action, PrimitiveKind
from hardware.tasks import TaskSpec, get_task
from policy import checkpoint_io as ckpt
from policy.checkpoint_io import CheckpointError, digest, weights_bytes
from policy.config import DiffusionConfig, ModelConfig, read_config, to_dict
from policy.diffusion import Diffusion
from policy.network import Context, PolicyNet
from policy.normalize import Frame, Normalizer

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Candidates:
    """N candidate actions proposed for one state.

    points: float32 (n, 2, 3), metres, world frame, clipped to the task's workspace;
        ``points[i, j]`` takes the role ``primitive.roles[j]``.
    primitive: the task's primitive.
    task: task name.
    model_id: sha256 prefix of the weights that produced them (the checkpoint's ``model_id``).
    seed: the seed used (drawn from the OS when none was given), so the call can be repeated.
    steps / eta: DDIM settings used.
    """

    points: np.ndarray
    primitive: PrimitiveKind
    task: str
    model_id: str
    seed: int
    steps: int
    eta: float

    def __post_init__(self) -> None:
        pts = np.array(self.points, dtype=np.float32)
        if pts.ndim != 3 or pts.shape[1:] != (2, 3):
            raise ValueError(f"candidate points must have shape (n, 2, 3), got {pts.shape}")
        pts.setflags(write=False)
        object.__setattr__(self, "points", pts)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def action(self, i: int) -> Action:
        """Candidate ``i`` as a validated ``Action`` of the task."""
        return get_task(self.task).make_action(self.points[i])

    def actions(self) -> list[Action]:
        return [self.action(i) for i in range(len(self))]


@dataclass
class EncodedState:
    """A cloud after normalisation and encoding, reusable for many samples (and for reward scoring)."""

    ctx: Context
    frame: Frame
    centre: torch.Tensor | None
    xyz: torch.Tensor
    #: what a head derives from ``ctx`` once and reuses for every sample and score of this state, by the
    #: model_id that derived it (the heatmap head's per-point features)
    derived: dict[str, Any] = field(default_factory=dict, repr=False)


def network_input(normalizer: Normalizer, model: ModelConfig, points: np.ndarray | PointCloud, seed: int,
                  device: torch.device) -> tuple[torch.Tensor, Frame, torch.Tensor | None]:
    """A world cloud as a network sees it: (normalised, seeded subsample (1, P, 3), its frame, the centre
    feature (1, 2) where the model conditions on it, else None). Every stage-1 head encodes through it."""
    pts = points.require_points("policy input cloud").points if isinstance(points, PointCloud) else points
    xyz_np, frame = normalizer.prepare(np.asarray(pts, dtype=np.float32), np.random.default_rng(seed))
    xyz = torch.from_numpy(xyz_np)[None].to(device)
    centre = None
    if model.condition_on_centre:
        centre = torch.from_numpy(frame.centre_feature())[None].to(device)
    return xyz, frame, centre


def resolve_device(device: str | torch.device | None) -> torch.device:
    """'auto'/None -> CUDA when present, else CPU."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def build_net(cfg: ModelConfig, seed: int = 0) -> PolicyNet:
    """A freshly initialised network; the seed fixes the initial weights without touching global RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return PolicyNet(cfg)


class DiffusionPolicy:
    """A point-cloud-conditioned diffusion model over one task's primitive parameters."""

    def __init__(self, task: TaskSpec | str, model: ModelConfig | None = None,
                 diffusion: DiffusionConfig | None = None, *, net: PolicyNet | None = None,
                 device: str | torch.device | None = "auto", seed: int = 0):
        self.task = get_task(task) if isinstance(task, str) else task
        self.model_config = model or (net.cfg if net is not None else ModelConfig.for_task(self.task))
        self.diffusion_config = diffusion or DiffusionConfig()
        self.normalizer = Normalizer.for_task(self.task, self.model_config.n_points, self.model_config.canonical_yaw)
        self.diffusion = Diffusion(self.diffusion_config)
        self.device = resolve_device(device)
        self.net = (net or build_net(self.model_config, seed)).to(self.device)
        self.net.set_schedule(self.diffusion.alphas_cumprod(self.device))
        self.net.eval()
        self._model_id: str | None = None
        self.checkpoint_meta: dict | None = None

    # -- identity ---------------------------------------------------------------------------------
    @property
    def model_id(self) -> str:
        """sha256 (first 16 hex) of the weights; cached, call ``refresh_id`` after changing them."""
        if self._model_id is None:
            self._model_id = digest(weights_bytes(self.net))[:16]
        return self._model_id

    def refresh_id(self) -> None:
        self._model_id = None

    def to(self, device: str | torch.device) -> DiffusionPolicy:
        self.device = resolve_device(device)
        self.net.to(self.device)
        return self

    # -- inference --------------------------------------------------------------------------------
    def encode(self, points: np.ndarray | PointCloud, seed: int = 0) -> EncodedState:
        """Normalise a world cloud (seeded subsample/pad) and run the encoder once."""
        xyz, frame, centre = network_input(self.normalizer, self.model_config, points, seed, self.device)
        self.net.eval()
        with torch.no_grad():
            ctx = self.net.encode(xyz)
        return EncodedState(ctx=ctx, frame=frame, centre=centre, xyz=xyz)

    def sample(self, state: EncodedState, noise: torch.Tensor, *, steps: int | None = None,
               eta: float | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """Denoise ``noise`` (n, 2, 3) for one encoded state in one pass per step -> normalised (n, 2, 3)."""
        self.net.eval()
        noise = noise.to(self.device, torch.float32)[None]

        prev: dict[str, torch.Tensor | None] = {"x0": None}

        def denoise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            eps, x0 = self.net.denoiser.predict(state.ctx, x, t, state.centre, prev["x0"])
            if self.model_config.self_condition:  # the next step sees this step's clean-action estimate
                prev["x0"] = x0.clamp(-self.diffusion_config.clip_sample_range, self.diffusion_config.clip_sample_range)
            return eps

        return self.diffusion.sample(denoise, noise, steps=steps, eta=eta, generator=generator)[0]

    def propose(self, cloud: PointCloud | np.ndarray, n: int = 8, seed: int | None = None, *,
                steps: int | None = None, eta: float | None = None) -> Candidates:
        """``n`` candidate actions for the state seen in ``cloud`` (world frame), in one denoising pass."""
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        seed = secrets.randbits(63) if seed is None else int(seed)
        steps = self.diffusion_config.inference_steps if steps is None else int(steps)
        eta = self.diffusion_config.eta if eta is None else float(eta)
        state = self.encode(cloud, seed)
        gen = torch.Generator().manual_seed(seed)
        noise = torch.randn((n, 2, 3), generator=gen)
        norm = self.sample(state, noise, steps=steps, eta=eta, generator=gen)
        world = self.task.clip_to_workspace(state.frame.to_world(norm.cpu().numpy()))
        return Candidates(points=world, primitive=self.task.primitive, task=self.task.name,
                          model_id=self.model_id, seed=seed, steps=steps, eta=eta)

    # -- checkpoints ------------------------------------------------------------------------------
    def save(self, directory, training: dict | None = None) -> str:
        """Write ``policy.json`` + ``model.safetensors`` into ``directory``; returns the model_id
        (sha256 prefix of the weights file)."""
        blob = weights_bytes(self.net)
        weights = ckpt.weights_record(self.net, blob, ckpt.WEIGHTS_FILE)
        meta = {
            "format": ckpt.FORMAT,
            "format_version": ckpt.FORMAT_VERSION,
            **describe(self),
            "model_id": weights["sha256"][:16],
            "weights": weights,
            "training": training or {},
            "code_version": ckpt.code_version().to_json(),
            "saved_at": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        ckpt.write_checkpoint(directory, meta, blob)
        self._model_id = weights["sha256"][:16]
        return self._model_id

    @classmethod
    def load(cls, directory, task: TaskSpec | str | None = None, *, model: ModelConfig | None = None,
             device: str | torch.device | None = "auto") -> DiffusionPolicy:
        """Load a checkpoint folder (never unpickles). ``task``/``model``, when given, must match the
        checkpoint; one for another task or shape is refused naming the field."""
        where = f"checkpoint {directory}"
        meta = ckpt.read_meta(directory)
        want = get_task(task) if isinstance(task, str) else task
        ckpt.check_compatible(meta, want, model, where)
        legacy = meta["format_version"] == 1
        try:
            task_spec = get_task(meta["task"])
            mcfg, used_m = read_config(ModelConfig, meta["model"], "model", legacy)
            dcfg, used_d = read_config(DiffusionConfig, meta["diffusion"], "diffusion", legacy)
        except (ValueError, TypeError) as exc:
            raise CheckpointError(f"{where}: {exc}") from None
        used = {k: v for k, v in (("model", used_m), ("diffusion", used_d)) if v}
        if used:  # recorded, not silent: which fields this (format 1) file lacked and what was assumed
            meta = {**meta, "defaults_used": used}
            log.info("%s predates fields %s: their legacy values were used", where, used)
        if want is None:
            ckpt.check_compatible(meta, task_spec, None, where)
        tensors = ckpt.read_weights(directory, meta)
        net = build_net(mcfg)
        ckpt.load_state_checked(net, tensors, where)
        policy = cls(task_spec, mcfg, dcfg, net=net, device=device)
        policy._model_id = meta["weights"]["sha256"][:16]
        policy.checkpoint_meta = meta
        return policy


def describe(policy: DiffusionPolicy) -> dict[str, Any]:
    """The identity fields of a policy (everything a checkpoint is compared on)."""
    return {
        "task": policy.task.name,
        "primitive": policy.task.primitive.value,
        "model": to_dict(policy.model_config),
        "diffusion": to_dict(policy.diffusion_config),
        "normalization": to_dict(policy.normalizer),
    }
