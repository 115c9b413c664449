"""A run killed without warning (SIGKILL: no finally, no finalize) resumes with nothing lost
or duplicated, and decides exactly as the run that was never killed."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parents[1]

# Where the killed process dies: (what is patched, after how many calls it calls os._exit).
FAULTS = {
    "mid_episode": "expert",  # five steps into the third deployment episode
    "mid_finetune": "lerobot_conformal.dagger.loop.train_policy",  # the fine-tune after round 0
    "mid_commit": "lerobot_conformal.dagger.gates.Gate.save",  # policy saved, gate state not, episode 2
    "mid_finalize": "lerobot.datasets.lerobot_dataset.LeRobotDataset.finalize",  # the training data, round 0
}

DRIVER = textwrap.dedent(
    """
    import os, sys
    sys.path.insert(0, {tests!r})
    from conftest import make_small_config
    from lerobot_conformal.dagger import loop

    fault, out = sys.argv[1], sys.argv[2]
    cfg = make_small_config(out)
    die = lambda *a, **k: os._exit(137)

    if fault == "mid_episode":
        original = loop.run_episode
        def run_episode(run, index, round_index=0):
            if index == 2:
                act, calls = run.expert.act, [0]
                def act_then_die(obs):
                    calls[0] += 1
                    if calls[0] > 5:
                        die()
                    return act(obs)
                run.expert.act = act_then_die
            return original(run, index, round_index)
        loop.run_episode = run_episode
    elif fault == "mid_finetune":
        loop.train_policy = die
    elif fault == "mid_commit":
        from lerobot_conformal.dagger.gates import Gate
        original, calls = Gate.save, [0]
        def save(self, directory):
            calls[0] += 1
            if calls[0] == 3:  # start, episode 1, then episode 2's commit
                die()
            return original(self, directory)
        Gate.save = save
    elif fault == "mid_finalize":
        from pathlib import Path
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        original = LeRobotDataset.finalize
        def finalize(self):
            if (Path(out) / "state.json").exists():  # not the demo recording's, before the run starts
                die()
            return original(self)
        LeRobotDataset.finalize = finalize
    loop.run_dagger(cfg, progress=False)
    """
)


def kill_during(fault: str, out: Path) -> None:
    driver = DRIVER.format(tests=str(TESTS))
    done = subprocess.run(
        [sys.executable, "-c", driver, fault, str(out)], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 137, done.stderr[-3000:]


def episodes_of(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


@pytest.mark.parametrize(
    "fault", ["mid_episode", "mid_finetune", pytest.param("mid_commit", marks=pytest.mark.slow),
              pytest.param("mid_finalize", marks=pytest.mark.slow)],
)  # fmt: skip
def test_a_killed_run_resumes_with_nothing_lost_or_duplicated(fault, tmp_path, small_run, small_config):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_conformal.dagger.loop import run_dagger

    out = tmp_path / "run"
    kill_during(fault, out)
    report = run_dagger(small_config(out, resume=True), progress=False)
    assert report["complete"]
    reference_cfg, _ = small_run  # the same run, never killed
    resumed, reference = episodes_of(out), episodes_of(reference_cfg.output_dir)
    assert [e["episode"] for e in resumed] == list(range(reference_cfg.total_episodes))
    assert [e["sources"] for e in resumed] == [e["sources"] for e in reference]
    deploy = LeRobotDataset("local/conformal_dagger", root=out / "dataset")
    assert deploy.num_episodes == len(resumed) and len(deploy) == sum(e["steps"] for e in resumed)
    state = json.loads((out / "state.json").read_text())
    train = LeRobotDataset("local/conformal_dagger_train", root=out / "train_data")
    assert train.num_episodes == len(state["train_rounds"])
    reference_train = LeRobotDataset(
        "local/conformal_dagger_train", root=reference_cfg.output_dir / "train_data"
    )
    assert len(train) == len(reference_train)


def test_a_second_run_on_the_same_output_dir_is_refused_while_the_first_runs(tmp_path, small_config):
    from lerobot_conformal.dagger.loop import OutputLock, run_dagger

    cfg = small_config(tmp_path / "run", rounds=1, episodes_per_round=1, eval_episodes=0)
    with OutputLock(cfg.output_dir):  # as a first run holds it
        with pytest.raises(RuntimeError, match="another run"):
            run_dagger(cfg, progress=False)
    assert not (cfg.output_dir / "state.json").exists()  # refused before anything was written
    with OutputLock(cfg.output_dir):  # released: free again
        pass


def test_cli_errors_are_one_line_with_the_cause_and_exit_2(capsys, monkeypatch):
    from lerobot_conformal.scripts._cli import run_readably

    def push_failed():
        try:
            raise ConnectionError("no network")
        except ConnectionError as error:
            raise RuntimeError(
                "pushing x failed; the local dataset in y is complete and unchanged"
            ) from error

    monkeypatch.delenv("LEROBOT_CONFORMAL_DEBUG", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        run_readably(push_failed)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: pushing x failed; the local dataset in y is complete and unchanged")
    assert "Traceback" not in err


def test_a_failed_push_loses_nothing_and_resume_retries_it(tmp_path, small_config, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_conformal.dagger.config import DeploymentDataset
    from lerobot_conformal.dagger.loop import run_dagger

    pushed = []

    def offline(self, **kwargs):
        raise ConnectionError("no network")

    monkeypatch.setattr(LeRobotDataset, "push_to_hub", offline)
    short = dict(rounds=1, episodes_per_round=2, eval_episodes=0)
    cfg = small_config(tmp_path / "run", dataset=DeploymentDataset(push_to_hub=True), **short)
    with pytest.raises(RuntimeError, match="is complete and unchanged"):
        run_dagger(cfg, progress=False)
    assert LeRobotDataset("local/conformal_dagger", root=cfg.output_dir / "dataset").num_episodes == 2
    monkeypatch.setattr(
        LeRobotDataset, "push_to_hub", lambda self, **kwargs: pushed.append(self.num_episodes)
    )
    resumed = small_config(tmp_path / "run", dataset=cfg.dataset, resume=True, **short)
    assert run_dagger(resumed, progress=False)["complete"]
    assert pushed == [2]  # the retry pushed the same, complete dataset


def test_a_resume_with_other_settings_is_refused(tmp_path, small_config):
    from lerobot_conformal.dagger.loop import run_dagger

    short = dict(rounds=1, episodes_per_round=1, eval_episodes=0)
    run_dagger(small_config(tmp_path / "run", **short), progress=False)
    with pytest.raises(ValueError, match=r"other settings.*seed: 3 -> 4"):
        run_dagger(small_config(tmp_path / "run", resume=True, seed=4, **short), progress=False)
    assert run_dagger(small_config(tmp_path / "run", resume=True, **short), progress=False)["complete"]
