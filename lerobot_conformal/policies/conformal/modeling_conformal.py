"""ConformalPolicy: any LeRobot policy, acting exactly as before, plus IQT intervals.

The wrapper never changes what the base policy does: `select_action` and
`predict_action_chunk` return the base's own tensors. It listens to the base's
`predict_action_chunk` (which the base's own `select_action` calls when its queue runs dry),
so it sees every chunk with no extra forward pass, converts it to real units with the same
lerobot unnormalizer the postprocessor uses, and records it for delayed feedback.

Intervals live in real units (expert actions come from the robot or the simulator in real
units). The action statistics used for that are buffers of this module, saved with the
weights; lerobot's make_policy passes the dataset's stats on fine-tuning and they replace
the saved ones, as lerobot-train does for the processors.

The IQT state is also kept in buffers (`iqt_state.*`), so it is saved in model.safetensors
and survives save/load, lerobot-train checkpoints and the Hub.
"""

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import TransitionKey, UnnormalizerProcessorStep, create_transition
from lerobot.utils.constants import ACTION, OBS_IMAGES
from torch import Tensor, nn

from lerobot_conformal.intervals import ChunkInterval, ChunkIntervals
from lerobot_conformal.policies.conformal.configuration_conformal import (
    BASE_EXTRAS,
    ConformalConfig,
    ConformalSettings,
)

logger = logging.getLogger(__name__)

ACTION_STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99", "q10", "q90")


@dataclass
class _EpisodeState:
    """Per-episode bookkeeping, in a plain object: nn.Module's __setattr__ costs microseconds
    per assignment, and these change every control step."""

    step: int = 0  # index of the next control step
    last_step: int | None = None  # the step select_action last returned an action for
    observed_step: int | None = None
    chunk: np.ndarray | None = None  # (B, rows, D) real units: the current chunk
    chunk_step: int = 0  # the step its row 0 is for
    recording_step: int | None = None  # set while a base call may predict a chunk
    sigma: np.ndarray | None = None  # (rows, D) spread of the current chunk (normalised scores)
    cache: dict = field(default_factory=dict)


def action_stats_of(postprocessor) -> dict[str, dict[str, np.ndarray]] | None:
    """The action statistics of a postprocessor's unnormalizer step, as {"action": {...}}."""
    for step in getattr(postprocessor, "steps", []):
        if isinstance(step, UnnormalizerProcessorStep) and step.stats and ACTION in step.stats:
            return {
                ACTION: {
                    k: np.asarray(v.cpu() if isinstance(v, Tensor) else v)
                    for k, v in step.stats[ACTION].items()
                }
            }
    return None


def base_policy_class(policy_type: str) -> type[PreTrainedPolicy]:
    """lerobot's policy class for a base type; a missing extra is named in the error."""
    try:
        return get_policy_class(policy_type)
    except ImportError as error:
        extra = BASE_EXTRAS.get(policy_type)
        hint = f"; install it with `pip install 'lerobot[{extra}]'`" if extra else ""
        raise ImportError(f"the base policy type {policy_type!r} cannot be loaded{hint}: {error}") from error


def _buffer_name(key: str) -> str:
    return key.replace(".", "__")


class ConformalPolicy(PreTrainedPolicy):
    """A base policy (`self.base`) with IQT prediction intervals around its action chunks."""

    config_class = ConformalConfig
    name = "conformal"

    def __init__(self, config: ConformalConfig, dataset_stats: dict | None = None, **kwargs: Any) -> None:
        super().__init__(config)
        self.config = config
        config.check_base_settings()  # settings may have changed since the config was built
        base_config = config.base
        base_cls = base_policy_class(config.base_type)
        base_kwargs = {k: v for k, v in kwargs.items() if k in ("dataset_meta",)}
        self.base = base_cls(base_config, dataset_stats=dataset_stats, **base_kwargs)

        action_feature = config.output_features[ACTION]
        self.action_dim = int(action_feature.shape[0])
        settings = config.conformal
        self.intervals = ChunkIntervals(
            self.action_dim,
            config.tracked_horizon,
            settings.score_groups or None,
            alpha=settings.alpha,
            lr=settings.lr,
            window=settings.window,
            schedule=settings.schedule,
            p_min=settings.p_min,
        )
        if settings.q0:
            self.intervals.set_q0(signed=settings.q0, norm=settings.q0)
        # IQT state as buffers: saved in model.safetensors with the weights.
        self.iqt_state = nn.Module()
        for key, value in self.intervals.state_dict().items():
            self.iqt_state.register_buffer(_buffer_name(key), torch.from_numpy(np.array(value)))
        # Action statistics for real units (NaN until set; IDENTITY normalization needs none).
        self.action_stats = nn.Module()
        for key in ACTION_STAT_KEYS:
            self.action_stats.register_buffer(
                key, torch.full((self.action_dim,), float("nan"), dtype=torch.float64)
            )
        if dataset_stats is not None:
            self.set_action_stats(dataset_stats)
        self._check_spread()
        self._unnormalizer: UnnormalizerProcessorStep | None = None
        self._run = _EpisodeState()
        self._reset_episode_state()
        self.chunks_predicted = 0  # the base's forward passes while deploying (a cost figure)

    # ------------------------------------------------------------ lerobot API
    def get_optim_params(self) -> Any:
        return self.base.get_optim_params()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        return self.base.forward(batch)

    def reset(self) -> None:
        """A new episode: the base's queues and our prediction history are cleared; the
        trackers keep their state."""
        self.base.reset()
        self._reset_episode_state()

    def replan(self) -> None:
        """Drop the base's queued actions (and observation history) so its next action is
        planned from the current state, e.g. when the expert hands control back. Unlike
        reset(), the step count and the recorded chunks awaiting labels are kept."""
        self.base.reset()

    def _reset_episode_state(self) -> None:
        self.intervals.clear_history()
        run = self._run
        run.step, run.last_step, run.observed_step = 0, None, None
        run.chunk, run.chunk_step, run.recording_step, run.sigma = None, 0, None, None
        run.cache = {}

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Exactly the base's action. Afterwards `last_interval` / `last_uncertainty` describe
        the current chunk from this step on."""
        run = self._run
        step = run.step
        run.recording_step = step
        try:
            action = self._call_base(self.base.select_action, batch, **kwargs)
        finally:
            run.recording_step = None
        run.last_step = step
        run.step = step + 1
        run.cache = {}
        return action

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Exactly the base's chunk. Its interval is then `last_interval` (from row 0)."""
        run = self._run
        run.recording_step = run.step
        try:
            chunk = self._call_base(None, batch, **kwargs)
        finally:
            run.recording_step = None
        run.last_step = run.step
        run.cache = {}
        return chunk

    def _call_base(self, method, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """Call a base method (None: its predict_action_chunk) with its predict_action_chunk
        listened to, so every chunk it predicts is seen with no extra forward pass."""
        base_dict = self.base.__dict__
        if "predict_action_chunk" in base_dict:  # already listening (a nested call)
            return (method or base_dict["predict_action_chunk"])(batch, **kwargs)
        original = self.base.predict_action_chunk

        def listener(*args: Any, **kw: Any) -> Tensor:
            chunk = original(*args, **kw)
            self._on_chunk(chunk, args[0] if args else kw.get("batch"))
            return chunk

        # An instance attribute shadows the method for this call only (set in __dict__
        # directly: nn.Module's __setattr__ is slow and would not be needed).
        base_dict["predict_action_chunk"] = listener
        try:
            return (method or listener)(batch, **kwargs)
        finally:
            del base_dict["predict_action_chunk"]

    def _on_chunk(self, chunk: Tensor, batch: dict[str, Tensor] | None = None) -> None:
        run = self._run
        if run.recording_step is None:
            return
        real = self.to_real_units(chunk)  # (B, rows, D)
        rows = min(real.shape[1], self.intervals.horizon)
        if not np.isfinite(real[:, :rows]).all():
            raise ValueError("the base policy predicted non-finite actions; check its checkpoint and inputs")
        self.chunks_predicted += 1
        run.chunk = real[:, :rows]
        run.chunk_step = run.recording_step
        run.sigma = self._spread(run.chunk, batch) if self.config.conformal.spread != "none" else None
        self.intervals.record(run.chunk_step, run.chunk[0], sigma=run.sigma)

    # -------------------------------------------------------- normalised scores
    def _check_spread(self) -> None:
        spread, base = self.config.conformal.spread, self.config.base
        if spread == "samples" and self.config.base_type != "diffusion":
            raise ValueError(
                "conformal.spread=samples needs a Diffusion base (a stochastic policy to sample)"
            )
        if spread == "overlap" and not getattr(base, "n_action_steps", 1) < self.config.chunk_length:
            raise ValueError("conformal.spread=overlap needs overlapping chunks: n_action_steps < chunk_size")

    def _spread(self, chunk: np.ndarray, batch: dict[str, Tensor] | None = None) -> np.ndarray:
        """sigma (rows, D) for the chunk just predicted (batch element 0), floored."""
        if chunk.shape[0] != 1:
            raise ValueError("normalised scores (conformal.spread) take one environment at a time")
        settings = self.config.conformal
        if settings.spread == "samples":
            sigma = self._sample_spread(chunk.shape[1], batch)
        else:
            sigma = self._overlap_spread(chunk[0])
        return np.maximum(sigma, settings.spread_floor)

    @torch.no_grad()
    def _sample_spread(self, rows: int, batch: dict[str, Tensor] | None = None) -> np.ndarray:
        """Std of N seeded Diffusion samples from the same observation history, one batched
        call of the base's sampler (N extra denoising passes, batched)."""
        n = self.config.conformal.spread_samples
        history = self._observation_history(batch)
        tiled = {k: v.repeat_interleave(n, dim=0) for k, v in history.items()}
        base = self.config.base
        generator = torch.Generator().manual_seed(int(self._run.recording_step or 0))
        noise = torch.randn((n, base.horizon, self.action_dim), generator=generator).to(
            next(iter(tiled.values())).device
        )
        # The sampler's denoising steps draw from torch's global RNG: restore it afterwards,
        # so the base's own next samples (and so its actions) are exactly as without us.
        rng_state = torch.get_rng_state()
        try:
            samples = self.base.diffusion.generate_actions(tiled, noise=noise)
        finally:
            torch.set_rng_state(rng_state)
        return self.to_real_units(samples)[:, :rows].std(axis=0)

    def _observation_history(self, batch: dict[str, Tensor] | None) -> dict[str, Tensor]:
        """The observation history the Diffusion base just sampled from: its queues when
        select_action filled them, else (predict_action_chunk on a batch of stacked
        observations, lerobot's offline mode) the batch itself, read as Diffusion reads it."""
        queues = self.base._queues
        if any(len(q) > 0 for q in queues.values()):
            return {k: torch.stack(list(q), dim=1) for k, q in queues.items() if k != ACTION and len(q) > 0}
        if batch is None:
            raise ValueError("conformal.spread=samples: no observation history (empty queues and no batch)")
        history = {k: v for k, v in batch.items() if k != ACTION and isinstance(v, Tensor)}
        image_keys = list(self.config.base.image_features)
        if image_keys:
            for key in image_keys:
                if history[key].ndim == 4:
                    history[key] = history[key].unsqueeze(1)
            history[OBS_IMAGES] = torch.stack([history[key] for key in image_keys], dim=-4)
        return history

    def _overlap_spread(self, chunk: np.ndarray) -> np.ndarray:
        """Std, per future step, of this chunk's prediction and those that earlier chunks
        still covering that step made for it (a single prediction: 0, then the floor)."""
        earlier = self.intervals.earlier_predictions(self._run.recording_step, chunk.shape[0])
        predictions = [[row, *rows] for row, rows in zip(chunk, earlier)]
        return np.stack([np.std(np.stack(p), axis=0) for p in predictions])

    # --------------------------------------------------------------- units
    def set_action_stats(self, dataset_stats: dict[str, dict[str, Any]]) -> None:
        """Take the action statistics (the dataset's `stats["action"]`) used to turn the
        model's normalised actions into real units: the ones the postprocessor uses."""
        stats = dataset_stats.get(ACTION) if dataset_stats else None
        if stats is None:
            return
        for key in ACTION_STAT_KEYS:
            if key in stats:
                value = torch.as_tensor(np.asarray(stats[key], dtype=np.float64)).reshape(-1)
                if value.shape != (self.action_dim,):
                    raise ValueError(
                        f"action stat {key!r} has shape {tuple(value.shape)}, expected ({self.action_dim},)"
                    )
                getattr(self.action_stats, key).copy_(value)
        self._unnormalizer = None

    def _action_unnormalizer(self) -> UnnormalizerProcessorStep:
        if self._unnormalizer is None:
            stats = {
                key: getattr(self.action_stats, key).cpu().numpy()
                for key in ACTION_STAT_KEYS
                if torch.isfinite(getattr(self.action_stats, key)).all()
            }
            mode = self.config.normalization_mapping.get(
                FeatureType.ACTION.value
            ) or self.config.normalization_mapping.get(FeatureType.ACTION)
            if mode is not None and str(getattr(mode, "value", mode)) != "IDENTITY" and not stats:
                raise ValueError(
                    "the conformal policy has no action statistics to express intervals in real units: "
                    "wrap it with lerobot-conformal-wrap, or call set_action_stats(dataset.meta.stats)"
                )
            self._unnormalizer = UnnormalizerProcessorStep(
                features={ACTION: self.config.output_features[ACTION]},
                norm_map=self.config.normalization_mapping,
                stats={ACTION: stats} if stats else {},
                dtype=torch.float64,
            )
        return self._unnormalizer

    def to_real_units(self, actions: Tensor) -> np.ndarray:
        """Normalised model actions (..., D) -> real units, as float64 numpy (B, rows, D)."""
        actions = actions.detach().to("cpu", torch.float64)
        if actions.ndim == 2:
            actions = actions[:, None]
        transition = create_transition(action=actions)
        return self._action_unnormalizer()(transition)[TransitionKey.ACTION].numpy()

    # ----------------------------------------------------------- intervals
    @property
    def _offset(self) -> int:
        if self._run.last_step is None or self._run.chunk is None:
            raise ValueError("no prediction yet: call select_action or predict_action_chunk first")
        return self._run.last_step - self._run.chunk_step

    def last_chunk_interval(self, batch_index: int = 0) -> ChunkInterval:
        """The last step's interval as a ChunkInterval (its chunk from that step on); `last_interval`
        is the same as (lo, hi) arrays over the batch."""
        key = ("interval", batch_index)
        if key not in self._run.cache:
            offset = self._offset
            rows = self._run.chunk[batch_index, offset:]
            if rows.shape[0] == 0:
                raise ValueError(
                    "the current chunk has no tracked row for this step (beyond conformal.horizon)"
                )
            sigma = self._run.sigma[offset:] if self._run.sigma is not None else None
            self._run.cache[key] = self.intervals.interval(rows, sigma=sigma, offset=offset)
        return self._run.cache[key]

    @property
    def last_interval(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (B, rows, D) in real units: the current chunk from the last step on."""
        intervals = (
            [self.last_chunk_interval(b) for b in range(self._run.chunk.shape[0])]
            if self._run.chunk is not None
            else []
        )
        if not intervals:
            raise ValueError("no prediction yet: call select_action or predict_action_chunk first")
        return np.stack([i.lo for i in intervals]), np.stack([i.hi for i in intervals])

    @property
    def last_uncertainty(self) -> np.ndarray:
        """u_t per batch element (B,): widths of the configured groups over the first
        `conformal.uncertainty.horizon_steps` rows from the last step on."""
        if "uncertainty" not in self._run.cache:
            spec = self.config.conformal.uncertainty
            if self._run.sigma is not None:  # widths scale with sigma: read them off the interval
                offset = self._offset
                stop = offset + spec.horizon_steps
                interval = self.intervals.interval(
                    self._run.chunk[0, offset:stop], sigma=self._run.sigma[offset:stop], offset=offset
                )
                self._run.cache["uncertainty"] = np.array([self.intervals.uncertainty(interval, spec)])
                return self._run.cache["uncertainty"]
            # Without normalised scores the width does not depend on the prediction, so one
            # value from the quantiles serves every batch element.
            value = self.intervals.uncertainty_at(self._offset, spec)
            self._run.cache["uncertainty"] = np.full(self._run.chunk.shape[0], value)
        return self._run.cache["uncertainty"]

    @property
    def last_prediction(self) -> np.ndarray:
        """The current chunk's prediction for the last step, real units (B, D)."""
        return self._run.chunk[:, self._offset]

    # ------------------------------------------------------------- feedback
    def observe(self, expert_action: np.ndarray | Tensor | None, p: float) -> dict[str, Any]:
        """Feedback for the step just executed: the expert's action in real units (or None
        when the step was not labelled) and the probability p, fixed before the coin flip,
        that it would be labelled. Updates every tracker the label verifies, including the
        later horizons of chunks predicted at earlier steps.

        Returns {"covered": whether the label lay in that step's interval (None without a
        label), "group_covered": the same per score group, "horizons": the horizons updated}.
        Nothing changes when it raises.
        """
        if self._run.last_step is None or self._run.chunk is None:
            raise ValueError("observe() before any prediction: call select_action first")
        if self._run.chunk.shape[0] != 1:
            raise ValueError(
                f"observe() takes one environment at a time; the last batch had {self._run.chunk.shape[0]}"
            )
        if self._run.observed_step == self._run.last_step:
            raise ValueError(f"step {self._run.last_step} was already observed")
        label = None
        if expert_action is not None:
            if isinstance(expert_action, Tensor):
                expert_action = expert_action.detach().cpu().numpy()
            label = np.asarray(expert_action, dtype=np.float64)
            if label.shape == (1, self.action_dim):
                label = label[0]
        covered = group_covered = None
        if label is not None and label.shape == (self.action_dim,) and np.isfinite(label).all():
            # Whether the label lay in the interval shown for this step, per score group and
            # in all (clamped at the prediction when a quantile is below 0), before it moves.
            group_covered = self.intervals.group_contains(self.last_chunk_interval(), 0, label)
            covered = bool(group_covered.all())
        result = self.intervals.observe(self._run.last_step, label, p)  # validates, then updates
        self._run.observed_step = self._run.last_step
        self._run.cache = {}
        return {"covered": covered, "group_covered": group_covered, "horizons": result["horizons"]}

    # ----------------------------------------------------------- persistence
    def _sync_buffers_from_trackers(self) -> None:
        for key, value in self.intervals.state_dict().items():
            getattr(self.iqt_state, _buffer_name(key)).copy_(torch.from_numpy(np.array(value)))

    def _sync_trackers_from_buffers(self) -> None:
        state = {
            key: getattr(self.iqt_state, _buffer_name(key)).cpu().numpy()
            for key in self.intervals.state_dict()
        }
        self.intervals.load_state_dict(state)
        self._unnormalizer = None

    def _save_pretrained(self, save_directory, state_dict: dict[str, Tensor] | None = None) -> None:
        if state_dict is not None:  # a pre-gathered state dict (FSDP): add the current IQT state
            own = self.state_dict()  # syncs the buffers from the trackers
            state_dict = {**state_dict, **{k: v for k, v in own.items() if k.startswith("iqt_state.")}}
        # Otherwise lerobot saves self.state_dict(), which syncs them itself.
        super()._save_pretrained(save_directory, state_dict=state_dict)

    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        self._sync_buffers_from_trackers()
        return super().state_dict(*args, **kwargs)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        result = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self._sync_trackers_from_buffers()
        return result

    @classmethod
    def from_pretrained(
        cls, pretrained_name_or_path, *, config: ConformalConfig | None = None, **kwargs: Any
    ):
        policy = super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
        policy._sync_trackers_from_buffers()
        if kwargs.get("dataset_stats") is not None:
            # As lerobot-train does for the processors: the training dataset's stats win.
            policy.set_action_stats(kwargs["dataset_stats"])
        return policy

    @classmethod
    def from_base_checkpoint(
        cls, base_path, settings: ConformalSettings | None = None, device: str | None = None
    ):
        """Wrap a saved ACT/Diffusion/... checkpoint. Returns (policy, preprocessor,
        postprocessor): the base's processors, whose action statistics the policy also uses
        to express intervals in real units."""
        base_config = PreTrainedConfig.from_pretrained(base_path)
        if base_config.type == "conformal":
            raise ValueError(f"{base_path} is already a conformal policy")
        if device is not None:
            base_config.device = device
        base = base_policy_class(base_config.type).from_pretrained(base_path, config=base_config)
        preprocessor, postprocessor = make_pre_post_processors(base_config, pretrained_path=str(base_path))
        stats = action_stats_of(postprocessor)
        config = ConformalConfig.from_base(
            base_config, base_path=str(base_path), conformal=settings or ConformalSettings()
        )
        return cls.wrap(base, config, dataset_stats=stats), preprocessor, postprocessor

    @classmethod
    def wrap(
        cls, base: PreTrainedPolicy, config: ConformalConfig, dataset_stats: dict | None = None
    ) -> "ConformalPolicy":
        """Wrap an already-built (e.g. trained) base policy instance, keeping its weights."""
        policy = cls(config, dataset_stats=dataset_stats)
        policy.base.load_state_dict(base.state_dict())
        policy.to(base.config.device or "cpu")
        return policy
