"""lerobot-conformal-demos: record scripted-expert demos of a world into a LeRobotDataset.

    lerobot-conformal-demos --world=conformal_reach --strategy=left --episodes=50 \\
        --dataset.repo_id=me/reach_left --dataset.root=data/reach_left [--images=true] \\
        [--dataset.push_to_hub=true]

Each demo is one episode (observation.state, observation.environment_state, optional camera
video, action, task). Failed expert episodes are dropped unless --keep_failures=true; the
seeds of the kept ones are consecutive from --seed, skipping failures.
The work is done by lerobot_conformal.demos.record_demos.
"""

import logging

import draccus

from lerobot_conformal.demos import DemosConfig, record_demos
from lerobot_conformal.scripts._cli import run_readably


def main() -> None:
    run_readably(run)


@draccus.wrap()
def run(cfg: DemosConfig) -> None:
    logging.basicConfig(level=logging.INFO)
    import datasets

    datasets.disable_progress_bars()  # one "Map" bar per saved episode would drown ours
    result = record_demos(cfg)
    print(
        f"recorded {result['episodes']} demos ({result['successes']}/{result['attempts']} expert successes) "
        f"in {result['seconds']:.1f} s to {result['root']}"
    )


if __name__ == "__main__":
    main()
