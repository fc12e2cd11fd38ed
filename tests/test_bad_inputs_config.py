"""Bad recipe configs: each is refused with one line naming the key, before any work, without a traceback.

The table below is the record of the bad inputs tried (override -> the message shown)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from gridrl.scenarios.dataset import DatasetConfig, DatasetConfigError
from gridrl.training.config import ConfigError, complete_config, validate_config
from tests.conftest import CONF, train_cfg

ROOT = Path(__file__).resolve().parents[1]

TRAIN_CONFIGS = [  # override, what the message must say
    ("buffer.size=64", r"buffer.size=64: smaller than optim.batch_size=128, so no batch could ever be sampled"),
    ("algo.gamma=1.5", r"algo.gamma=1.5: must be a finite number > 0 and <= 1"),
    ("algo.tau=0", r"algo.tau=0: must be a finite number > 0 and <= 1"),
    ("eval.every_frames=0.5", r"eval.every_frames=0.5: must be an integer >= 1"),
    ("collector.total_frames=0", r"collector.total_frames=0: must be an integer >= 1"),
    ("seed=abc", r"seed='abc': must be an integer >= 0"),
    ("seed=-1", r"seed=-1: must be an integer >= 0"),
    ("optim.lr=fast", r"optim.lr='fast': must be a finite number > 0"),
    ("optim.lr=-0.001", r"optim.lr=-0.001: must be a finite number > 0"),
    ("optim.lr_end=nan", r"optim.lr_end=nan: must be a finite number > 0 or null"),
    ("greedy=critics greedy.updates=0", r"greedy.updates=0: must be an integer >= 1"),
    ("greedy=critics greedy.lr=0", r"greedy.lr=0: must be a finite number > 0"),
    ("greedy=critics greedy.cost_weight=-1", r"greedy.cost_weight=-1: must be a finite number >= 0"),
    ("greedy.objective=exact", r"greedy.objective='exact': must be one of \['none', 'critics', 'dc', 'critics_dc'\]"),
    ("greedy=dc greedy.dc_margin=0", r"greedy.dc_margin=0: must be a finite number > 0"),
    ("greedy=dc greedy.dc_freq_margin=-0.5", r"greedy.dc_freq_margin=-0.5: must be a finite number > 0 or null"),
    ("greedy=dc greedy.dc_penalty=-1", r"greedy.dc_penalty=-1: must be a finite number >= 0"),
    ("exploration.name=shield", r"exploration.name='shield': must be one of \['none', 'dc'\]"),
    ("exploration.candidates=0", r"exploration.candidates=0: must be an integer >= 1"),
    ("exploration.margin=1.2", r"exploration.margin=1.2: must be a finite number > 0 and <= 1"),
    ("exploration.teach_loading=0.9", r"exploration.teach_loading=0.9: must be a finite number >= 1 or null"),
    (
        "exploration=dc env.max_steps=3",
        r"exploration.teach_loading=1.03: the rejected draws' transitions need one-step episodes \(env.max_steps=3\)",
    ),
    ("algo.lagrange_lr=x", r"algo.lagrange_lr='x': must be a finite number > 0 or null"),
    ("algo.cost_limit=-1", r"algo.cost_limit=-1: must be a finite number >= 0"),
    ("algo.policy_average_decay=1.0", r"algo.policy_average_decay=1.0: must be a finite number >= 0 and < 1"),
    ("env.freq_tolerance_hz=-0.02", r"env.freq_tolerance_hz=-0.02: must be a finite number > 0"),
    ("env.batch_size=2.5", r"env.batch_size=2.5: must be an integer >= 1"),
    ("env.reward.e2=0", r"env.reward.e2=0: must be a finite number > 0"),
    ("env.reward.variant=bogus", r"env.reward.variant='bogus': must be one of \['strict', 'paper'\]"),
    ("algo.lagrange_updater=adam", r"algo.lagrange_updater='adam': must be one of"),
    ("algo.hidden=[64,0]", r"algo.hidden=\[64, 0\]: must be a non-empty list of positive layer widths"),
    ("time_budget_s=-5", r"time_budget_s=-5: must be a finite number >= 0"),
    ("dataset.path=/nonexistent/dataset", r"dataset.path='/nonexistent/dataset': no such dataset"),
]


@pytest.mark.parametrize("override, message", TRAIN_CONFIGS, ids=[o for o, _ in TRAIN_CONFIGS])
def test_bad_train_config_is_refused_naming_the_key(tmp_path, override, message):
    with pytest.raises(ConfigError, match=message) as err:
        validate_config(train_cfg(tmp_path, *override.split()))
    assert "\n" not in str(err.value)


DATASET_CONFIGS = [
    ({"freq_tolerance_hz": -1.0}, r"freq_tolerance_hz=-1.0: must be a positive number of Hz"),
    ({"freq_tolerance_hz": "x"}, r"freq_tolerance_hz='x': must be a positive number of Hz"),
    ({"n_snapshots": 10, "test_size": 10}, r"test_size=10: must be below n_snapshots=10"),
    ({"chunk_size": 0}, r"chunk_size=0: must be an integer >= 1"),
    ({"seed": 1.5}, r"seed=1.5: must be an integer >= 0"),
    ({"oracle": "yes"}, r"oracle='yes': must be one of \[True, False\]"),
]


@pytest.mark.parametrize("fields, message", DATASET_CONFIGS, ids=[str(f) for f, _ in DATASET_CONFIGS])
def test_bad_dataset_config_is_refused_naming_the_key(fields, message):
    with pytest.raises(DatasetConfigError, match=message):
        DatasetConfig(**fields)


def _recipe(tmp_path, script, *overrides):
    return subprocess.run(
        [sys.executable, str(ROOT / "recipes" / script), *overrides, f"hydra.run.dir={tmp_path}/run"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )


@pytest.mark.parametrize(
    "script, override, message",
    [
        ("train.py", "algo.gamma=1.5", r"^error: config algo.gamma=1.5: must be a finite number > 0 and <= 1$"),
        ("train.py", "buffer.size=10", r"^error: config buffer.size=10: smaller than optim.batch_size=256"),
        (  # eq. 22 would pay an overflow more than a safe decision on ieee39's 43 MW of losses
            "train.py",
            "env.reward.e1=0.5",
            r"^error: config env.reward.e1=0.5: on ieee39 a safe decision would earn .* set env.reward.e1 > 0.65 ",
        ),
        ("make_dataset.py", "freq_tolerance_hz=-1", r"^error: dataset config freq_tolerance_hz=-1: must be a positive"),
        ("train.py", "algo=nope", r"Could not find 'algo/nope'"),  # Hydra's own refusal of unknown groups and keys
        ("train.py", "optim.learning_rate=0.1", r"Could not override 'optim.learning_rate'"),
    ],
)
def test_recipe_prints_one_line_and_does_no_work(tmp_path, script, override, message):
    run = _recipe(
        tmp_path,
        script,
        override,
        f"dataset.cache_dir={tmp_path}/cache" if script == "train.py" else f"out_dir={tmp_path}/data",
    )
    assert run.returncode != 0
    assert re.search(message, run.stderr.strip(), re.M), run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    assert not (tmp_path / "cache").exists() and not (tmp_path / "data").exists()
    assert not (tmp_path / "run" / "progress.csv").exists()


def test_every_default_config_passes_validation(tmp_path):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        for overrides in (
            [],
            ["algo=sac"],
            ["algo=ssac_paper", "optim=paper", "buffer=paper"],
            ["grid=ieee118"],
            ["grid=activsg2000"],
            ["exploration=none"],
            ["algo=sac", "exploration=dc"],
            ["greedy=critics"],
            ["grid=ieee118", "greedy=critics_dc"],
        ):
            cfg = compose("train", overrides=overrides + [f"dataset.cache_dir={tmp_path}"])
            complete_config(cfg)
            validate_config(cfg)
