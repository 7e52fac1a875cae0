"""A Koch run folder records (and on resume compares) only the config sections the recipe reads; folders
written before that, holding the old ``--preset koch`` offline / iql values nothing read, resume."""

import dataclasses
import json

import pytest

import configs
from rewind_jax.checkpoint import CheckpointError, RunCheckpoints, config_to_json
from rewind_jax.recipes.koch import RECIPE
from rewind_jax.recipes.koch.config import NAMES, READS, run_config, unread_on_resume
from rewind_jax.rl.iql import IQLConfig
from rewind_jax.rl.labels import LabelConfig
from rewind_jax.rl.offline import OfflineConfig


def test_run_config_holds_exactly_the_sections_the_recipe_reads():
    cfg = configs.lookup("koch").config()
    rc = run_config(cfg)
    assert set(rc) == set(READS) | set(NAMES)
    assert RECIPE.reads == READS
    assert not {"data", "iql", "offline", "sac", "online", "env"} & set(rc)
    assert rc["koch_offline"] == config_to_json(cfg)["koch_offline"]  # what is kept is kept whole


def _old_folder(tmp_path, cfg):
    """A run folder as the Koch phases wrote it before: the whole shared config, with the values the old
    koch preset set in the MetaWorld sections (offline.steps 20000, bonus 125, iql.num_critics 5)."""
    old = dataclasses.replace(cfg, offline=OfflineConfig(steps=20_000, label=LabelConfig(success_bonus=125.0)),
                              iql=IQLConfig(num_critics=5))
    tmp_path.mkdir()
    (tmp_path / "config.json").write_text(json.dumps(config_to_json(old)))
    return str(tmp_path)


def test_old_folder_with_dead_sections_resumes_and_a_read_field_still_binds(tmp_path):
    cfg = configs.lookup("koch").config()
    folder = _old_folder(tmp_path / "a", cfg)
    with pytest.raises(CheckpointError, match=r"offline: \{'steps': 20000"):  # compared whole, as before
        RunCheckpoints(folder, run_config(cfg)).close()
    RunCheckpoints(folder, run_config(cfg), ignore_on_resume=unread_on_resume(cfg)).close()
    assert json.loads((tmp_path / "a" / "config.json").read_text()) == run_config(cfg)  # rewritten slim

    folder = _old_folder(tmp_path / "b", cfg)
    changed = dataclasses.replace(cfg, koch_offline=dataclasses.replace(cfg.koch_offline, steps=7))
    with pytest.raises(CheckpointError, match=r"koch_offline\.steps: 20000 != 7"):
        RunCheckpoints(folder, run_config(changed), ignore_on_resume=unread_on_resume(changed)).close()


def test_unread_prefixes_do_not_hide_the_recipes_own_sections():
    cfg = configs.lookup("koch").config()
    prefixes = unread_on_resume(cfg)
    assert "offline." in prefixes and "offline:" in prefixes and "iql." in prefixes
    for name in READS + NAMES:  # e.g. 'offline.' must not swallow 'koch_offline.' or 'offline_ckpt'
        assert not any(f"{name}.x: 1 != 2".startswith(p) or f"{name}: 1 != 2".startswith(p) for p in prefixes), name


@pytest.mark.parametrize("flag,value", [("--koch-offline.label.action-chunk", "10"),
                                        ("--koch-offline.label.chunk-return", "release"),
                                        ("--koch-offline.label.reward-frame", "current")])
def test_metaworld_chunk_fields_are_refused_not_ignored(flag, value, capsys):
    """The Koch recipe chunks with --chunked.chunk-len; the MetaWorld labelling's chunk fields would do
    nothing there, so the command line refuses them with the field's name (tyro prints the message)."""
    import sys

    from rewind_jax.recipes.koch.config import KochOfflineConfig
    from tests.paths import ROOT
    sys.path.insert(0, ROOT)
    import train  # the repo-root script

    with pytest.raises(SystemExit) as e:
        train.parse(["--phase", "offline", "--preset", "koch", flag, value])
    assert e.value.code == 2
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert "KochOfflineConfig.label." in err and ("--chunked.chunk-len" in err or "reward_frame" in err), err
    with pytest.raises(ValueError, match=r"label\.chunk_return: found 'release'.*--chunked\.chunk-len"):
        KochOfflineConfig(label=LabelConfig(chunk_return="release"))
    assert KochOfflineConfig().label.action_chunk == 1  # the defaults pass
