"""Run files (mbca_jax.run.config_file, `--config FILE`): TOML or JSON of TrainConfig's fields,
flags over them, the same one-line errors as flags, and the configurations the package ships."""

import dataclasses
import json

import pytest

from mbca_jax.cli import parse_args
from mbca_jax.config import TrainConfig
from mbca_jax.run import config_file, runner


def _parse(capsys, *argv):
    """parse_args(argv): the config, or the exit status and its stderr lines."""
    try:
        return parse_args(list(argv))[0]
    except SystemExit as e:
        return e.code, capsys.readouterr().err.strip().splitlines()


def test_a_toml_file_flat_or_in_groups_with_flags_over_it(tmp_path, capsys):
    flat = tmp_path / "flat.toml"
    flat.write_text('env = "ant"\nnum_envs = 8\ngamma = 1\nactor_hidden = [16, 16]\n')
    grouped = tmp_path / "grouped.toml"
    grouped.write_text(
        '[environment]\nenv = "ant"\npartition = [["hip_1", "ankle_1"], ["hip_2", "ankle_2"], '
        '["hip_3", "ankle_3"], ["hip_4", "ankle_4"]]\n[run]\nnum_envs = 8\n'
        '[credit]\ncredit_share_beta = 0.5\ncredit_bootstrap = "none"\n'
    )
    cfg = _parse(capsys, "--config", str(flat))
    assert (cfg.env, cfg.num_envs, cfg.gamma, cfg.actor_hidden) == ("ant", 8, 1.0, (16, 16))
    assert isinstance(cfg.gamma, float)
    cfg = _parse(capsys, "--config", str(flat), "--num-envs", "16", "--env", "halfcheetah")
    assert (cfg.env, cfg.num_envs) == ("halfcheetah", 16)  # the flags win
    cfg = _parse(capsys, "--config", str(grouped))
    assert cfg.partition[0] == ("hip_1", "ankle_1") and cfg.credit_share_beta == 0.5
    as_json = tmp_path / "run.json"
    as_json.write_text(json.dumps(TrainConfig(env="ant", num_seeds=3).to_json()))
    assert _parse(capsys, "--config", str(as_json)) == TrainConfig(env="ant", num_seeds=3)


def test_renamed_fields_keep_their_old_spelling_for_one_release(tmp_path, capsys):
    """--seeds, --samples and --credit-on-gae (now --num-seeds, --num-samples,
    --credit-share-beta): as flags with one warning line each, in a run file with a
    FutureWarning, in a saved config.json silently; both spellings of one field exit 2."""
    new = TrainConfig(num_seeds=3, num_samples=2, credit_share_beta=0.5)
    assert _parse(capsys, "--seeds", "3", "--samples", "2", "--credit-on-gae", "0.5") == new
    warned = capsys.readouterr().err.strip().splitlines()
    assert len(warned) == 3 and "--seeds is now --num-seeds" in warned[0]
    assert "--credit-on-gae is now --credit-share-beta" in warned[2]
    code, err = _parse(capsys, "--seeds", "3", "--num-seeds", "4")
    assert code == 2 and len(err) == 1 and "--seeds and --num-seeds are one flag" in err[0]
    old_file = tmp_path / "old.toml"
    old_file.write_text("seeds = 3\n[credit]\nsamples = 2\ncredit_on_gae = 0.5\n")
    with pytest.warns(FutureWarning, match="is now"):
        assert _parse(capsys, "--config", str(old_file)) == new
    saved = {**new.to_json(), "seeds": 3, "samples": 2, "credit_on_gae": 0.5}
    for name in ("num_seeds", "num_samples", "credit_share_beta"):
        del saved[name]
    assert TrainConfig.from_json(saved) == new
    both = tmp_path / "both.toml"
    both.write_text("seeds = 3\nnum_seeds = 4\n")
    code, err = _parse(capsys, "--config", str(both))
    assert code == 2 and len(err) == 1 and "both seeds and num_seeds" in err[0]


@pytest.mark.parametrize(
    "text, needle",
    [
        ("num_envz = 8\n", "unknown fields ['num_envz']"),
        ("[run]\ngamma = 0.9\n", "[run] has no fields ['gamma']"),
        ('num_envs = "8"\n', "--num-envs"),
        ("gamma = true\n", "--gamma"),
        ("obs_norm = 1\n", "--obs-norm"),
        ("actor_hidden = [32, 1.5]\n", "--actor-hidden"),
        ("num_envs = 0\n", "--num-envs"),  # a typed but bad value: the flag's own check
        ("env = [\n", "not valid TOML"),
        ('credit = "models"\n', "--credit"),
    ],
)
def test_bad_files_exit_2_with_one_line(tmp_path, capsys, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    code, lines = _parse(capsys, "--config", str(path))
    assert code == 2 and len(lines) == 1 and needle in lines[0], lines
    assert str(path) in lines[0] or needle.startswith("--")


def test_a_missing_file_names_the_shipped_configs(capsys):
    code, lines = _parse(capsys, "--config", "no-such-config")
    assert code == 2 and len(lines) == 1
    assert "no-such-config" in lines[0] and "best-ant" in lines[0]


# One tiny chunk of every shipped configuration: its own robot, credit and physics, the
# smallest batch and networks (distinct programs: four).
TINY_SIZES = dict(
    num_seeds=1, num_envs=4, rollout_length=8, episode_length=10, iterations_per_chunk=1,
    total_steps=32, num_minibatches=2, ppo_epochs=1, critic_epochs=1, model_minibatch_size=16,
    actor_hidden=(8,), critic_hidden=(8,), dynamics_hidden=(16,), reward_hidden=(16,),
    q_hidden=(16,),
)  # fmt: skip


@pytest.mark.parametrize("name", sorted(config_file.shipped()))
def test_every_shipped_config_parses_and_trains_one_tiny_chunk(name, tmp_path, capsys):
    cfg = _parse(capsys, "--config", name)
    assert isinstance(cfg, TrainConfig), cfg
    assert cfg == TrainConfig(**config_file.load_fields(name)).validate()
    tiny = dataclasses.replace(cfg, **TINY_SIZES)
    result = runner.run(tiny, str(tmp_path / name), quiet=True)
    assert result["status"] == "completed"
    assert result["final"]["critic_loss"] is not None
