"""What a run has done so far (output_dir/state.json): what --resume=true continues from."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path


@dataclass
class RunState:
    config_world: str
    gate: str  # the gate's NAME (a resumed run must use the same)
    live: str  # the checkpoint deployed next: live/<stamp> during a round, the round's after its fine-tune
    gate_state: str | None = None  # the gate's saved state that goes with it (gate/state/<stamp>)
    next_episode: int = 0
    finetuned_rounds: list[int] = field(default_factory=list)
    checkpoints: dict[str, str] = field(default_factory=dict)  # round -> its fine-tuned checkpoint
    # The fresh base's demos: [repo_id, root, training episodes] and the held-out episodes.
    demos: list | None = None
    heldout_demos: list[int] | None = None
    # train_rounds[i]: the round training episode i was labelled in (demos: -1).
    train_rounds: list[int] = field(default_factory=list)
    heldout: dict[str, list[int]] = field(
        default_factory=dict
    )  # round -> training episodes held out of its fine-tune
    recalibrated: dict[str, bool | None] = field(default_factory=dict)  # round -> trackers re-warm-started?
    autonomous: dict[str, dict] = field(default_factory=dict)  # round -> gate-off evaluation of its policy

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        with open(tmp, "w") as f:
            f.write(json.dumps(asdict(self), indent=2))
            f.flush()
            os.fsync(f.fileno())  # the commit point of a run: on disk before it counts
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> RunState:
        raw = json.loads(path.read_text())
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in known})

    def record_train_episode(self, index: int, round_index: int) -> None:
        """Training episode `index` was labelled in `round_index`, by the dataset's own episode
        index: episodes saved before a crash and not yet in state.json count for the round
        that saves the next one."""
        self.train_rounds.extend([round_index] * (index + 1 - len(self.train_rounds)))
        self.train_rounds[index] = round_index
