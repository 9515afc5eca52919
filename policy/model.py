"""The Diffusion Policy module: normalisation, observation encoders, U-Net, objective, sampling."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mpreg.policy import regularizers as R
from mpreg.policy.config import LossWeights, PolicyConfig, RegularizerConfig
from mpreg.policy.data import A_TRANS, ACTION_DIM, MinMax, StateLayout
from mpreg.policy.diffusion import NoiseSchedule
from mpreg.policy.nets import MLP, ConditionalUnet1D, ImageEncoder


@dataclass
class Batch:
    """A training batch in raw units (images uint8)."""

    obs: Tensor  # (B, To, S) float32 raw state
    action: Tensor  # (B, H, 11) float32 raw actions
    p0: Tensor  # (B, 3) current ee position (metres)
    image: Tensor | None = None  # (B, To, H, W, 3) uint8
    # True when obs/action/p0 are already in the policy's task frame (training converts the
    # windows once; the per-window transform is the same bit for bit, tested)
    in_task_frame: bool = False


@dataclass
class LossInputs:
    """One training step's inputs on the device, random draws included (`loss_inputs`)."""

    obs: Tensor  # (B, To, S) raw state, task frame
    action: Tensor  # (B, H, 11) raw actions, task frame
    p0: Tensor  # (B, 3)
    images: Tensor | None  # (B, To, 3, ch, cw) float, cropped
    t: Tensor  # (B,) diffusion timesteps
    noise: Tensor  # (B, H, 11)
    rot: Tensor | None = None  # (B, 3, 3) SE(3) rotation of L_eqv (when active)
    trans: Tensor | None = None  # (B, 3) its translation


class DiffusionPolicy(nn.Module):
    def __init__(
        self,
        cfg: PolicyConfig,
        reg: RegularizerConfig,
        layout: StateLayout,
        state_norm: MinMax,
        action_norm: MinMax,
    ) -> None:
        super().__init__()
        self.cfg, self.reg, self.layout = cfg, reg, layout
        s_dim = len(layout.names)
        points = [ix for kind, ix in layout.groups if kind == "point"]
        pairs = [(a, b) for i, a in enumerate(points) for b in points[i + 1 :]]
        self.register_buffer(
            "pair_a", torch.tensor([a for a, _ in pairs], dtype=torch.long), persistent=False
        )
        self.register_buffer(
            "pair_b", torch.tensor([b for _, b in pairs], dtype=torch.long), persistent=False
        )
        self.register_buffer(
            "rel_scales",
            torch.tensor(list(cfg.relative_scales_m), dtype=torch.float32),
            persistent=False,
        )
        s_dim += len(pairs) * 3 * len(cfg.relative_scales_m)
        self.contact_names: list[str] | None = None
        if cfg.contact_scales:  # sim/contact.py: approach force, pin depth, pin lateral
            from mpreg.sim.contact import contact_indices

            contact_indices(layout.names)  # refuses a state without the entries, in one line
            self.contact_names = list(layout.names)
            s_dim += len(cfg.contact_scales)
        self.register_buffer(
            "contact_scales",
            torch.tensor(list(cfg.contact_scales), dtype=torch.float32),
            persistent=False,
        )
        self.register_buffer("s_centre", torch.tensor(state_norm.centre, dtype=torch.float32))
        self.register_buffer("s_half", torch.tensor(state_norm.half_range, dtype=torch.float32))
        self.register_buffer("a_centre", torch.tensor(action_norm.centre, dtype=torch.float32))
        self.register_buffer("a_half", torch.tensor(action_norm.half_range, dtype=torch.float32))
        self.state_enc = MLP(s_dim, cfg.state_hidden, cfg.state_feature_dim)
        per_step = cfg.state_feature_dim
        self.image_enc: ImageEncoder | None = None
        if cfg.obs_mode == "image":
            self.image_enc = ImageEncoder(
                cfg.image_feature_dim,
                cfg.spatial_softmax_keypoints,
                cfg.resnet_base_width,
                cfg.image_trunk,
                cfg.image_channels,
            )
            per_step += cfg.image_feature_dim
        self.unet = ConditionalUnet1D(
            ACTION_DIM,
            per_step * cfg.obs_horizon,
            cfg.down_dims,
            cfg.kernel_size,
            cfg.n_groups,
            cfg.diffusion_step_embed_dim,
        )
        self.schedule = NoiseSchedule(cfg.num_train_timesteps)
        self.frame_ix: list[int] | None = None
        if cfg.task_frame:
            from mpreg.policy.frames import frame_indices

            self.frame_ix = frame_indices(layout, cfg.task_frame)

    # ------------------------------------------------------------------ normalisation
    def norm_state(self, x: Tensor) -> Tensor:
        return (x - self.s_centre) / self.s_half

    def denorm_state(self, x: Tensor) -> Tensor:
        return x * self.s_half + self.s_centre

    def norm_action(self, x: Tensor) -> Tensor:
        return (x - self.a_centre) / self.a_half

    def denorm_action(self, x: Tensor) -> Tensor:
        return x * self.a_half + self.a_centre

    # ------------------------------------------------------------------ encoders
    def prepare_images(
        self, image: Tensor, train: bool, generator: torch.Generator | None = None
    ) -> Tensor:
        """uint8 (B, To, H, W, 3) -> float (B, To, 3, ch, cw) in [0, 1].

        Random crop (one offset per sample, shared over the observation history) in
        training; centre crop at evaluation.
        """
        b, to, h, w, _ = image.shape
        ch, cw = self.cfg.image_crop
        ch, cw = min(ch, h), min(cw, w)
        x = image.permute(0, 1, 4, 2, 3).float() / 255.0
        if not train:
            y0, x0 = (h - ch) // 2, (w - cw) // 2
            return x[..., y0 : y0 + ch, x0 : x0 + cw]
        ys = torch.randint(0, h - ch + 1, (b,), generator=generator).tolist()
        xs = torch.randint(0, w - cw + 1, (b,), generator=generator).tolist()
        return torch.stack(
            [
                x[i, :, :, y : y + ch, xx : xx + cw]
                for i, (y, xx) in enumerate(zip(ys, xs, strict=True))
            ]
        )

    def state_features(self, obs: Tensor) -> Tensor:
        """Raw state (B, To, S) -> the state encoder's input.

        The min–max normalised state, followed (when ``relative_scales_m`` is set) by the
        pairwise differences of the state's named points squashed as tanh(d / scale) at each
        scale. Min–max ranges span whole trajectories (tens of cm), so a millimetre offset
        between the plug and a bore is ~0.01 in normalised units; the squashed differences
        resolve it near zero while staying bounded far away. Computed from the raw state,
        they follow the SE(3) consistency transform automatically. With ``contact_scales``
        the three contact quantities of `mpreg.sim.contact` follow, squashed as
        tanh(value / scale) (invariant to the task frame and to the consistency transform).
        """
        x = self.norm_state(obs)
        parts = [x]
        if self.pair_a.numel() and self.rel_scales.numel():
            d = obs[..., self.pair_b] - obs[..., self.pair_a]  # (B, To, P, 3)
            rel = torch.tanh(d.unsqueeze(-1) / self.rel_scales)  # (B, To, P, 3, K)
            parts.append(rel.flatten(start_dim=2))
        if self.contact_names is not None:  # contact features (sim/contact.py), squashed
            from mpreg.sim.contact import contact_features

            c = torch.stack(contact_features(obs, self.contact_names), dim=-1)
            parts.append(torch.tanh(c / self.contact_scales))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def encode(self, obs: Tensor, images: Tensor | None = None) -> Tensor:
        """Global condition: per observation step [state MLP feature, image feature], flattened.

        ``obs`` is the raw state (B, To, S).
        """
        b, to, _ = obs.shape
        feats = [self.state_enc(self.state_features(obs))]
        if self.image_enc is not None:
            if images is None:
                raise ValueError("this policy needs image observations")
            img = images.reshape(b * to, *images.shape[2:])
            feats.append(self.image_enc(img).reshape(b, to, -1))
        return torch.cat(feats, dim=-1).reshape(b, -1)

    def forward(self, x: Tensor, t: Tensor, cond: Tensor) -> Tensor:
        return self.unet(x, t, cond)

    # ------------------------------------------------------------------ objective
    def compute_loss(
        self, batch: Batch, weights: LossWeights, generator: torch.Generator | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """L = L_diff + Σ λ·L_term over the active terms; returns (loss, per-term floats).

        Terms with weight 0 are not computed, so a setting enables exactly its terms. Every
        auxiliary term acts on the x̂₀ estimate weighted by ᾱ_t (see regularizers.py).
        """
        active = weights.active()
        x = self.loss_inputs(batch, active, generator)
        total, terms = self.loss_terms(x, active, {n: getattr(weights, n) for n in active})
        return total, {k: float(v.detach()) for k, v in terms.items()}

    def loss_inputs(
        self, batch: Batch, active: tuple[str, ...], generator: torch.Generator | None = None
    ) -> LossInputs:
        """One step's batch on the device in the task frame, with every random draw of the
        step taken from ``generator`` in a fixed order (crops, timesteps, noise, SE(3)), so
        the loss itself (`loss_terms`) is deterministic and can be batched over ensemble
        members by ``torch.func.vmap`` while each member keeps its own random stream."""
        reg = self.reg
        dev = self.s_centre.device
        obs = batch.obs.to(dev)
        act = batch.action.to(dev)
        p0 = batch.p0.to(dev)
        if self.frame_ix is not None and not batch.in_task_frame:
            from mpreg.policy.frames import to_task

            obs, act, p0, _ = to_task(obs, self.layout.groups, self.frame_ix, act, p0)
        bsz = act.shape[0]
        images = None
        if self.image_enc is not None and batch.image is not None:
            images = self.prepare_images(batch.image, True, generator).to(dev)
        t = torch.randint(0, self.schedule.num_steps, (bsz,), generator=generator).to(dev)
        noise = torch.randn(act.shape, generator=generator).to(dev)
        rot = trans = None
        if "eqv" in active:
            rot, trans = R.random_se3(
                bsz,
                math.radians(reg.eqv_max_angle_deg),
                reg.eqv_max_translation_m,
                generator,
                axis=reg.eqv_axis,
            )
            rot, trans = rot.to(dev), trans.to(dev)
        return LossInputs(obs, act, p0, images, t, noise, rot, trans)

    def loss_terms(
        self, x: LossInputs, active: tuple[str, ...], scale: dict[str, float | Tensor]
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """(total loss, per-term tensors) of one step's drawn inputs; no randomness and no
        Python branch on tensor values (``scale``: each active term's weight)."""
        reg = self.reg
        obs, act, p0, images, t, noise = x.obs, x.action, x.p0, x.images, x.t, x.noise
        x0 = self.norm_action(act)
        x_t = self.schedule.add_noise(x0, noise, t)
        cond = self.encode(obs, images)
        eps_hat = self.unet(x_t, t, cond)
        l_diff = (eps_hat - noise).pow(2).mean()
        total = l_diff
        terms: dict[str, Tensor] = {"diff": l_diff}
        if active:
            ab = self.schedule.alpha_bar(t)
            w = R.noise_level_weight(ab)
            x0_hat = R.x0_from_eps(x_t, eps_hat, ab)
            if "bc" in active:
                terms["bc"] = (w * (x0_hat - x0).pow(2).mean(dim=(1, 2))).mean()
            if "jerk" in active or "curvature" in active:
                unit = reg.length_unit_m
                incr = self.denorm_action(x0_hat)[..., A_TRANS] / unit
                pos = R.positions_from_increments(p0 / unit, incr)
                if "jerk" in active:
                    terms["jerk"] = (w * R.jerk_loss(pos)).mean()
                if "curvature" in active:
                    lc = R.curvature_loss(
                        pos,
                        reg.curvature_floor,
                        reg.curvature_mask,
                        reg.speed_mask_frac,
                        reg.speed_mask_abs,
                    )
                    terms["curvature"] = (w * lc).mean()
            if "generic" in active:
                c = R.generic_matching_scale(self.a_half[A_TRANS] / reg.length_unit_m, ACTION_DIM)
                terms["generic"] = (w * c * R.generic_smoothness(x0_hat)).mean()
            if "eqv" in active:
                terms["eqv"] = self._eqv_loss(
                    obs, act, p0, images, t, noise, x0_hat, w, x.rot, x.trans
                )
            for name in active:
                total = total + scale[name] * terms[name]
        return total, terms

    def _eqv_loss(
        self,
        obs: Tensor,
        act: Tensor,
        p0: Tensor,
        images: Tensor | None,
        t: Tensor,
        noise: Tensor,
        x0_hat: Tensor,
        w: Tensor,
        Rm: Tensor,
        tr: Tensor,
    ) -> Tensor:
        """L_eqv: ‖x̂₀(g·input) − g·x̂₀(input)‖², g = (Rm, tr) a bounded random SE(3) transform.

        g rotates about the current end-effector position (angle ≤ eqv_max_angle_deg, about
        the vertical axis by default: gravity and the task's upright sockets break tilt
        symmetry, so tilted copies would be out of distribution; ``eqv_axis="any"`` samples
        uniform axes) and translates by ‖t‖ ≤ eqv_max_translation_m (drawn in
        `loss_inputs`). It acts on the raw pose
        observations (state groups of the layout) and on the actions (`transform_actions`);
        images cannot be transformed and are passed unchanged. The transformed input is the
        transformed clean chunk noised with the *same* ε and t. The target g·x̂₀(input) is
        detached, so the term teaches the prediction on transformed inputs to agree with
        the in-distribution prediction and never drags the latter.
        """
        reg = self.reg
        obs_g = R.transform_state(obs, self.layout.groups, Rm, p0, tr)
        act_g = R.transform_actions(act, Rm, reg.increment_frame)
        x_t_g = self.schedule.add_noise(self.norm_action(act_g), noise, t)
        eps_g = self.unet(x_t_g, t, self.encode(obs_g, images))
        ab = self.schedule.alpha_bar(t)
        x0_hat_g = R.x0_from_eps(x_t_g, eps_g, ab)
        with torch.no_grad():
            target = self.norm_action(
                R.transform_actions(self.denorm_action(x0_hat), Rm, reg.increment_frame)
            )
        return (w * R.consistency_loss(x0_hat_g, target)).mean()

    # ------------------------------------------------------------------ sampling
    @torch.inference_mode()
    def sample(
        self,
        obs: Tensor,
        image: Tensor | None = None,
        generator: torch.Generator | None = None,
        steps: int | None = None,
    ) -> Tensor:
        """Raw action chunks (B, H, 11) for raw observations (B, To, S) by DDIM."""
        dev = self.s_centre.device
        images = None
        if self.image_enc is not None:
            if image is None:
                raise ValueError("this policy needs image observations")
            images = self.prepare_images(image, False).to(dev)
        obs = obs.to(dev)
        frame_r = None
        if self.frame_ix is not None:
            from mpreg.policy.frames import to_task

            obs, _, _, frame_r = to_task(obs, self.layout.groups, self.frame_ix)
        cond = self.encode(obs, images)
        shape = (obs.shape[0], self.cfg.pred_horizon, ACTION_DIM)
        x = self.schedule.ddim_sample(
            lambda x, t: self.unet(x, t, cond),
            shape,
            steps or self.cfg.num_inference_steps,
            generator,
            dev,
            clipped_eps=self.cfg.ddim_clipped_eps,
        )
        out = self.denorm_action(x)
        if frame_r is not None:
            from mpreg.policy.frames import actions_to_base

            out = actions_to_base(out, frame_r)
        return out
