"""The batch tests' plan: two tiny synthetic sequences (64x48, 6 frames) x two option sets,
with the SLAM tests' small configuration (tests/helpers/slam_config.py) made smaller still,
and one local-backend run of it that the other tests compare against."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.slam_config import TEST_OVERRIDES

# TEST_OVERRIDES, then fewer iterations (a batch test runs the engine many times) and a keyframe
# every 2 frames, so a run has checkpoints at frames 0, 2 and 4 to be killed between
FAST = [*TEST_OVERRIDES, "tracking.iters=15", "mapping.iterations=5", "mapping.first_iterations=20",
        "features.iterations=3", "keyframes.max_interval=2"]
SEQUENCES = ("room", "office")


def plan_text(name: str = "tiny", sequences=SEQUENCES, priors=("gt", "none"), frames=("0:6",), extra: str = "",
              exports=("trajectory-tum",)) -> str:
    q = lambda xs: "[" + ", ".join(f'"{x}"' for x in xs) + "]"  # noqa: E731
    seqs = "".join(f'[[sequences]]\nspec = "synthetic/{s}"\noptions = {{ width = 64, height = 48, num_frames = 6 }}\n'
                   for s in sequences)
    return (f'name = "{name}"\n[resources]\nthreads = 1\n{seqs}[grid]\npreset = "cpu"\npriors = {q(priors)}\n'
            f"frames = {q(frames)}\nset = {q(FAST)}\n[export]\nformats = {q(exports)}\n{extra}")


@pytest.fixture(scope="session")
def write_plan():
    def write(folder: Path, **kw) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        p = folder / f"{kw.get('name', 'tiny')}.toml"
        p.write_text(plan_text(**kw))
        return p

    return write


@pytest.fixture(scope="session")
def local_batch(tmp_path_factory, write_plan):
    """The plan run once on the local backend (2 workers): (summary, workspace root, data root)."""
    from gsffkit.batch import read_plan, run_batch
    from gsffkit.workspace import Workspace

    root = tmp_path_factory.mktemp("batch-local")
    plan = read_plan(write_plan(root))
    data = root / "data"
    data.mkdir()
    summary = run_batch(plan, workspace=Workspace(root / "ws"), data_root=data, backend="local")
    return summary, root / "ws", data
