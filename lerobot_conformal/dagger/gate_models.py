"""The extra models of the baseline gates, trained between rounds on what the gate has seen.

- `MLPHead`: a small torch MLP with a sigmoid output: SafeDAgger's safety classifier
  (P(safe | observation)) and ThriftyDAgger's Q(observation, action) of success.
- `EnsembleMembers`: K - 1 extra copies of the base policy (lerobot ACT/Diffusion policies,
  trained with lerobot's trainer like the base, each on its own seed and bootstrap resample of
  the demo episodes); with the deployed policy they make EnsembleDAgger's K-member ensemble.
- `dataset_frames`: observation features, expert actions and a policy's first predicted
  action for every frame of a LeRobotDataset (held-out demos), in real units.

Observation features are the preprocessed (normalised) state vectors of the policy input
(observation.state and observation.environment_state, concatenated): the classifiers and
Q-networks are state-only even when the policy also sees images.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import logging
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from lerobot_conformal.calibration import dataset_batches
from lerobot_conformal.dagger.gates import STATE_KEYS, state_features

logger = logging.getLogger(__name__)


class StateLog:
    """Raw (unnormalised) state observations of deployment steps, kept so that features and
    the ensemble's actions can be recomputed with the current preprocessor and members: the
    fine-tune between rounds changes both."""

    def __init__(self) -> None:
        self.rows: dict[str, list[np.ndarray]] = {}

    def __len__(self) -> int:
        return len(next(iter(self.rows.values()), []))

    def append(self, observation: dict) -> None:
        for key in STATE_KEYS:
            if key in observation:
                value = observation[key]
                value = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
                self.rows.setdefault(key, []).append(value.reshape(-1).astype(np.float32))

    def batch(self, index=slice(None)) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.stack(v)[index]) for k, v in self.rows.items()}

    def arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}{k}": np.stack(v) for k, v in self.rows.items() if v}

    def load(self, arrays: dict[str, np.ndarray], prefix: str) -> None:
        self.rows = {k[len(prefix) :]: list(v) for k, v in arrays.items() if k.startswith(prefix)}


def features_of(preprocessor, observations: dict[str, torch.Tensor], batch_size: int = 256) -> np.ndarray:
    """Normalised state features of raw observations (N, ...) through a policy's preprocessor."""
    n = len(next(iter(observations.values())))
    out = [
        state_features(preprocessor({k: v[i : i + batch_size] for k, v in observations.items()}))
        for i in range(0, n, batch_size)
    ]
    return np.concatenate(out) if out else np.zeros((0, 0), dtype=np.float32)


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Train a gate's models from `seed` without moving torch's global RNG: every gate of a
    paired benchmark then reaches deployment in the same RNG state (Diffusion samples)."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        yield


@contextlib.contextmanager
def directory_lock(directory: Path) -> Iterator[None]:
    """Runs sharing a cache entry (a benchmark's workers) build it once: the second waits."""
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / ".lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


class MLPHead(nn.Module):
    """Input -> 2 x hidden ReLU -> one sigmoid output."""

    def __init__(self, in_dim: int, hidden: int = 128) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(x)).squeeze(-1)

    def predict(self, x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self(torch.as_tensor(np.atleast_2d(x), dtype=torch.float32)).numpy().astype(np.float64)


def train_classifier(model: MLPHead, x: np.ndarray, y: np.ndarray, steps: int, seed: int, batch_size: int = 256,
                     lr: float = 1e-3) -> float:  # fmt: skip
    """Binary cross-entropy on (x, y in {0, 1}); returns the last batch's loss."""
    if len(x) == 0:
        return float("nan")
    generator = torch.Generator().manual_seed(seed)
    x_t, y_t = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    loss = torch.tensor(float("nan"))
    for _ in range(steps):
        index = torch.randint(0, len(x_t), (min(batch_size, len(x_t)),), generator=generator)
        loss = nn.functional.binary_cross_entropy(model(x_t[index]), y_t[index])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return float(loss.detach())


@dataclass
class Transitions:
    """(s, a, r, s', a', done) for Q-learning: a' is the action the robot would take at s'
    (the ensemble mean on deployment steps, the expert's next action in demos)."""

    features: np.ndarray  # (N, F)
    actions: np.ndarray  # (N, D)
    rewards: np.ndarray  # (N,)
    next_features: np.ndarray
    next_actions: np.ndarray
    done: np.ndarray  # (N,) bool


def train_q_networks(q_nets: list[MLPHead], data: Transitions, steps: int, seed: int, gamma: float = 0.9999,
                     polyak: float = 0.995, batch_size: int = 256, lr: float = 1e-3) -> float:  # fmt: skip
    """Clipped double-Q TD learning of P(success) (sigmoid outputs, reward 1 on a successful
    final step), with Polyak-averaged target networks; returns the last batch's loss."""
    if len(data.features) == 0:
        return float("nan")
    generator = torch.Generator().manual_seed(seed)
    targets = [copy.deepcopy(q).requires_grad_(False) for q in q_nets]
    params = [p for q in q_nets for p in q.parameters()]
    optimizer = torch.optim.Adam(params, lr=lr)
    s = torch.as_tensor(np.concatenate([data.features, data.actions], axis=1), dtype=torch.float32)
    s2 = torch.as_tensor(np.concatenate([data.next_features, data.next_actions], axis=1), dtype=torch.float32)
    r = torch.as_tensor(data.rewards, dtype=torch.float32)
    d = torch.as_tensor(data.done, dtype=torch.float32)
    loss = torch.tensor(float("nan"))
    for _ in range(steps):
        index = torch.randint(0, len(s), (min(batch_size, len(s)),), generator=generator)
        with torch.no_grad():
            next_q = torch.min(torch.stack([t(s2[index]) for t in targets]), dim=0).values
            y = r[index] + gamma * (1 - d[index]) * next_q
        loss = sum(nn.functional.mse_loss(q(s[index]), y) for q in q_nets)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            for q, t in zip(q_nets, targets):
                for p, p_t in zip(q.parameters(), t.parameters()):
                    p_t.mul_(polyak).add_((1 - polyak) * p)
    return float(loss.detach())


def save_heads(heads: dict[str, MLPHead], directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for name, head in heads.items():
        tmp = directory / f"{name}.pt.tmp"
        torch.save({"in_dim": head.in_dim, "state_dict": head.state_dict()}, tmp)
        tmp.replace(directory / f"{name}.pt")


def load_head(path: Path) -> MLPHead:
    saved = torch.load(path, map_location="cpu", weights_only=True)
    head = MLPHead(int(saved["in_dim"]))
    head.load_state_dict(saved["state_dict"])
    return head


def base_predictions(
    policy, preprocessor, observations: dict[str, torch.Tensor], batch_size: int = 256
) -> np.ndarray:
    """(N, D): a ConformalPolicy's base, first predicted action per raw observation (real units)."""
    n = len(next(iter(observations.values())))
    rows = []
    with torch.no_grad():
        for i in range(0, n, batch_size):
            policy.base.reset()  # offline mode: predict from the batch, not from queues
            chunk = policy.base.predict_action_chunk(
                preprocessor({k: v[i : i + batch_size] for k, v in observations.items()})
            )
            rows.append(policy.to_real_units(chunk)[:, 0])
    policy.base.reset()
    return np.concatenate(rows)


def dataset_frames(policy, preprocessor, repo_id: str, root: str | Path, episodes: list[int],
                   batch_size: int = 64) -> dict[str, np.ndarray]:  # fmt: skip
    """Every frame of `episodes`: features (N, F), the expert's action (N, D), the policy's
    first predicted action (N, D; a ConformalPolicy's base, real units) and the episode
    index (N,)."""
    features, actions, predictions, episode = [], [], [], []
    for observation, target, _, index in dataset_batches(
        policy.config.base, repo_id, root, episodes, batch_size
    ):
        batch = preprocessor(observation)
        features.append(state_features(batch))
        actions.append(target[:, 0])
        episode.append(index)
        with torch.no_grad():
            policy.base.reset()
            chunk = policy.base.predict_action_chunk(batch)
        predictions.append(policy.to_real_units(chunk)[:, 0])
    policy.base.reset()
    return {
        "features": np.concatenate(features), "actions": np.concatenate(actions).astype(np.float64),
        "episode": np.concatenate(episode), "predictions": np.concatenate(predictions),
    }  # fmt: skip


class EnsembleMembers:
    """K - 1 lerobot policies beside the deployed one; `act(observation)` gives each member's
    action for the step (real units), each keeping its own action queue in step with the
    deployed policy's, so a member runs a forward pass exactly when the deployed policy does.
    `forward_passes` counts the passes made while deploying (offline predictions do not count)."""

    def __init__(self, directories: list[Path], device: str = "cpu") -> None:
        from lerobot.configs import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.policies, self.pre, self.post = [], [], []
        self.forward_passes = 0
        for directory in directories:
            config = PreTrainedConfig.from_pretrained(directory)
            policy = get_policy_class(config.type).from_pretrained(directory)
            policy.to(device).eval()
            pre, post = make_pre_post_processors(policy.config, pretrained_path=str(directory))
            self.policies.append(policy)
            self.pre.append(pre)
            self.post.append(post)

    def reset(self) -> None:
        for policy in self.policies:
            policy.reset()

    def act(self, observation: dict) -> np.ndarray:
        """(K - 1, D): each member's action from the raw (unprocessed) policy observation."""
        actions = []
        with torch.no_grad():
            for policy, pre, post in zip(self.policies, self.pre, self.post):
                predict = policy.predict_action_chunk

                def counted(*args, predict=predict, **kwargs):
                    self.forward_passes += 1
                    return predict(*args, **kwargs)

                policy.__dict__["predict_action_chunk"] = counted  # seen by select_action, this call only
                try:
                    action = post(policy.select_action(pre(dict(observation))))
                finally:
                    del policy.__dict__["predict_action_chunk"]
                actions.append(action[0].cpu().numpy().astype(np.float64))
        return np.stack(actions)

    def predict(self, observations: dict[str, torch.Tensor], batch_size: int = 256) -> np.ndarray:
        """(K - 1, N, D): every member's first predicted action per raw observation (offline)."""
        n = len(next(iter(observations.values())))
        out = []
        with torch.no_grad():
            for policy, pre, post in zip(self.policies, self.pre, self.post):
                rows = []
                for i in range(0, n, batch_size):
                    policy.reset()
                    chunk = policy.predict_action_chunk(
                        pre({k: v[i : i + batch_size] for k, v in observations.items()})
                    )
                    rows.append(post(chunk[:, 0]).cpu().numpy().astype(np.float64))
                policy.reset()
                out.append(np.concatenate(rows))
        return np.stack(out)

    def predict_frames(
        self, repo_id: str, root: str | Path, episodes: list[int], base_config, batch_size: int = 64
    ) -> np.ndarray:
        """(K - 1, N, D): every member's first predicted action on every frame (real units)."""
        parts = [
            self.predict(observation, batch_size)
            for observation, _, _, _ in dataset_batches(base_config, repo_id, root, episodes, batch_size)
        ]
        return np.concatenate(parts, axis=1)


def copy_checkpoint(source: Path, destination: Path) -> Path:
    """Copy a checkpoint directory atomically (a half-copied one is never left in place)."""
    tmp = destination.with_name(destination.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(source, tmp)
    shutil.rmtree(destination, ignore_errors=True)
    tmp.rename(destination)
    return destination
