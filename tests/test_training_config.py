"""train.py's settings: the schema covers every key of every preset, a bad value is named
(key, value, what was expected) before any heavy import and leaves no run folder, --help lists
every setting with its default, and a resume's configuration is the run's own plus the keys
given with it."""

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "lightning", "warp", "mujoco", "torchvision", "scipy", "trimesh")


def _compose(overrides=()):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize("overrides", [[], ["stage=s2"], ["trainer=ddp"],
                                       ["stage=s2", "trainer=ddp"]])
def test_schema_covers_every_key_of_every_preset(overrides):
    from hoe_train.config_schema import check, leaves
    from hoe_train.training.schema import SCHEMA, problems

    cfg = _compose(overrides)
    assert check(cfg, SCHEMA) == []  # no key without a rule, no rule without a key
    assert set(leaves(cfg)) == set(SCHEMA)
    assert problems(cfg) == []


def _train_py(tmp_path, *args):
    """train.py in a fresh interpreter; prints the heavy modules loaded as its last line."""
    code = ("import runpy, sys\n"
            f"sys.argv = [{str(ROOT / 'train.py')!r}, *{list(args)!r}]\n"
            "try:\n"
            f"    runpy.run_path({str(ROOT / 'train.py')!r}, run_name='__main__')\n"
            "    rc = 0\n"
            "except SystemExit as e:\n"
            "    rc = e.code\n"
            f"print('RC', rc, sorted({{m.split('.')[0] for m in sys.modules}} & {set(HEAVY)!r}))\n")
    env = dict(os.environ, HOE_ROOT=str(tmp_path))
    return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args, message", [
    (["data.batch_size=-1"], "data.batch_size=-1: expected an integer >= 1"),
    (["data.batch_size=abc"], "data.batch_size=abc: expected an integer >= 1"),
    (["trainer.precision=fp8"], "trainer.precision=fp8: expected one of auto, 32-true"),
    (["data.augment.p_geometric=1.5"], "data.augment.p_geometric=1.5: expected a number in [0, 1]"),
    (["trainer.max_time=10min"], "trainer.max_time=10min: expected null or a duration DD:HH:MM:SS"),
    (["resume=nowhere.ckpt"], "resume=nowhere.ckpt: expected null or latest or the path of"),
    (["resume=latest"], "resume=latest: no stage-1 run with a checkpoints/last.ckpt under"),
    (["stage=2"], "stage.init_from=latest: no finished stage-1 run"),
    (["data.hand_only=0.6", "data.object_only=0.6"],
     "data.hand_only=0.6, data.object_only=0.6: expected a sum <= 1"),
    (["callbacks.checkpoint.monitor=val/phi"], "callbacks.checkpoint.monitor=val/phi: expected "
                                               "one of val/beta"),
    (["+data.batchsize=4"], "data.batchsize=4: not a setting"),
])
def test_a_bad_value_is_named_before_any_work(tmp_path, args, message):
    run = _train_py(tmp_path, *args)
    out = run.stdout.strip().splitlines()
    assert out[-1] == "RC 2 []", run.stdout + run.stderr  # nothing heavy was imported
    assert f"train.py: {message}" in run.stderr, run.stderr
    assert "Traceback" not in run.stderr
    assert not (tmp_path / "outputs").exists() or not any((tmp_path / "outputs").rglob("*"))


def test_help_lists_every_setting_with_its_default(tmp_path):
    from hoe_train.training.schema import SCHEMA

    run = _train_py(tmp_path, "trainer=ddp", "--help")
    assert run.stdout.strip().splitlines()[-1] == "RC 0 []", run.stdout + run.stderr
    text = run.stdout
    assert text.startswith("usage: train.py ")
    for key in SCHEMA:
        assert f"\n  {key}=" in text, key
    assert "\n  trainer.devices=-1\n" in text and "\n  data.batch_size=32\n" in text
    assert "stage=1|2" in text and "stage: s1, s2" not in text
    # only train.py's groups (eval.py's refine and ablations share conf/), and plain text
    assert "refine" not in text and "ablations" not in text
    assert "`" not in text and ":class:" not in text and "**" not in text
    assert ".venv/bin/python train.py" in text


def test_augment_rules_agree_with_augment_config():
    from hoe_train.data.augment import AugmentConfig
    from hoe_train.training.schema import SCHEMA

    edges = {"rotation": [-0.01, 0.0, math.pi, 3.2], "scale": [0.99, 1.0, 5.0],
             "shift": [-1.0, 0.0, 40.0], "brightness": [-0.1, 0.0, 0.99, 1.0],
             "contrast": [-0.1, 0.0, 0.99, 1.0], "saturation": [-0.1, 0.0, 0.99, 1.0],
             "p_geometric": [-0.1, 0.0, 1.0, 1.1]}
    for key, values in edges.items():
        for v in values:
            try:
                AugmentConfig(**{key: v})
                accepted = True
            except ValueError:
                accepted = False
            assert SCHEMA[f"data.augment.{key}"].check.test(v) == accepted, (key, v)


def _saved_run(tmp_path, overrides=()):
    cfg = _compose([f"paths.root_dir={tmp_path}", *overrides])
    run = tmp_path / "outputs" / "train" / cfg.stage.name / "2020-01-01_00-00-00"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(b"x")
    (run / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    return run


def test_resume_keeps_the_runs_config_and_applies_the_given_keys(tmp_path):
    from hoe_train.config_schema import ConfigError
    from hoe_train.training.folders import run_folder
    from hoe_train.training.run import _resumed_config

    run = _saved_run(tmp_path, ["data.batch_size=8", "trainer.max_epochs=3"])
    out = str(tmp_path / "outputs")
    assert run_folder(out, "train", "s1", "latest") == str(run)
    ckpt = run / "checkpoints" / "last.ckpt"
    assert run_folder(out, "train", "s1", str(ckpt)) == str(run)
    fresh = Path(run_folder(out, "train", "s1", None))
    assert fresh.parent == run.parent and fresh != run
    # today's defaults (batch 32, 2 epochs) do not replace the run's own; given keys do
    now = _compose([f"paths.root_dir={tmp_path}", "resume=latest", "trainer.max_epochs=5"])
    cfg, changed = _resumed_config(now, run, ckpt, ["resume=latest", "trainer.max_epochs=5"])
    assert cfg.data.batch_size == 8 and cfg.trainer.max_epochs == 5
    assert changed == {"trainer.max_epochs": {"was": 3, "now": 5}}
    assert cfg.resume == str(ckpt)
    # the checkpoint fixes the network and the stage; a group would reset the run's keys
    bad = _compose([f"paths.root_dir={tmp_path}", "resume=latest", "model.head_hidden=64"])
    with pytest.raises(ConfigError, match=r"model.head_hidden=64: cannot change on resume"):
        _resumed_config(bad, run, ckpt, ["resume=latest", "model.head_hidden=64"])
    ddp = _compose([f"paths.root_dir={tmp_path}", "resume=latest", "trainer=ddp"])
    with pytest.raises(ConfigError, match=r"trainer=ddp: a config group cannot change"):
        _resumed_config(ddp, run, ckpt, ["resume=latest", "trainer=ddp"])


def test_a_failed_start_is_removed_and_a_run_with_a_checkpoint_kept(tmp_path):
    from hoe_train.training.folders import NoRunError, latest_run, remove_failed_start, write_status

    empty = tmp_path / "train" / "s1" / "a"
    (empty / ".hydra").mkdir(parents=True)
    (empty / "train.log").write_text("")
    assert remove_failed_start(empty) and not (tmp_path / "train").exists()
    run = _saved_run(tmp_path)
    assert not remove_failed_start(run) and run.is_dir()
    # init_from=latest takes a finished run only; a run from before status files counts as one
    out = tmp_path / "outputs"
    assert latest_run(out, "s1", "k=latest", finished=True)[0].folder == run
    write_status(run, "interrupted", global_step=3)
    with pytest.raises(NoRunError, match="no finished stage-1 run"):
        latest_run(out, "s1", "k=latest", finished=True)
    assert latest_run(out, "s1", "k=latest")[0].checkpoint == run / "checkpoints" / "last.ckpt"
    assert yaml.safe_load((run / "status.yaml").read_text())["global_step"] == 3


def _run_with_status(out, stage, name, state, saved, mtime):
    """A run folder whose status.yaml says ``state`` and that it saved at ``saved`` (ISO
    time; None: no ``saved`` key), its last.ckpt modified at ``mtime`` (seconds)."""
    from hoe_train.training.folders import write_status

    run = out / "train" / stage / name
    (run / "checkpoints").mkdir(parents=True)
    ckpt = run / "checkpoints" / "last.ckpt"
    ckpt.write_bytes(b"x")
    (run / "config.yaml").write_text("{}\n")
    write_status(run, state, global_step=7, **({"saved": saved, "saved_step": 7} if saved else {}))
    os.utime(ckpt, (mtime, mtime))
    return run


def test_latest_is_the_run_that_saved_last_and_passes_over_no_unfinished_one_silently(tmp_path):
    """"latest" orders runs by status.yaml's ``saved`` (not the folder name, not the file's
    modification time, which a copy resets), takes finished runs only where asked, names the
    later unfinished runs it passes over, and says what it looked for when there is none."""
    from hoe_train.training.folders import NoRunError, latest_run, passed_over, record_save, runs

    out = tmp_path / "outputs"
    a = _run_with_status(out, "s2", "2020-01-03", "finished", "2020-01-01T10:00:00.000", 100)
    b = _run_with_status(out, "s2", "2020-01-01", "interrupted", "2020-01-01T11:00:00.000", 50)
    c = _run_with_status(out, "s2", "2020-01-02", "finished", "2020-01-01T09:00:00.000", 900)
    d = _run_with_status(out, "s2", "2020-01-00", "finished", None, 1)  # before `saved`
    assert [r.folder for r in runs(out, "s2")] == [b, a, c, d]
    run, skipped = latest_run(out, "s2", "checkpoint=latest", finished=True)
    assert run.folder == a and [r.folder for r in skipped] == [b]
    note = passed_over("checkpoint=latest", run, skipped)
    assert note == (f"checkpoint=latest: {a} (finished at step 7), the last finished run; "
                    f"passed over the later unfinished {b} (interrupted at step 7)")
    assert passed_over("checkpoint=latest", *latest_run(out, "s2", "x", finished=False)) is None
    assert latest_run(out, "s2", "resume=latest")[0].folder == b  # resume takes any state
    # a save is recorded in status.yaml, and kept by the next state written
    record_save(c, 12)
    assert latest_run(out, "s2", "x", finished=True)[0].folder == c
    from hoe_train.training.folders import read_status, write_status

    write_status(c, "interrupted", global_step=12)
    assert read_status(c)["saved_step"] == 12 and read_status(c)["state"] == "interrupted"
    # an unreadable status.yaml is not taken for a finished run
    (a / "status.yaml").write_text("state: [unclosed\n")
    assert latest_run(out, "s2", "x", finished=True)[0].folder == d
    for run in (b, c, d):
        write_status(run, "failed", global_step=1)
    with pytest.raises(NoRunError) as info:
        latest_run(out, "s2", "checkpoint=latest", finished=True, wanted="trained with X")
    text = str(info.value)
    assert text.startswith(f"checkpoint=latest: no finished stage-2 run trained with X with a "
                           f"checkpoints/last.ckpt under {out / 'train' / 's2'}; not finished: ")
    assert "(unreadable status.yaml at step" not in text and "unreadable status.yaml" in text
    assert text.endswith("give checkpoint=PATH") and "resume=" in text
    with pytest.raises(NoRunError, match=r"no finished stage-1 run with a checkpoints/last.ckpt "
                                         r"under .*; train one with `python train.py stage=1` "
                                         r"or give stage.init_from=PATH"):
        latest_run(out, "s1", "stage.init_from=latest", finished=True)


def test_the_joint_regressor_report_is_a_held_out_figure():
    from hoe_train.training.run import regressor_report

    text = regressor_report({"n_val": 2048, "val_mpjpe_m": 1.6e-8, "val_max_error_m": 1.8e-7})
    assert text == ("joint regressor: error on 2,048 held-out poses (not used in the fit) "
                    "mean 1.6e-05 mm, max 0.00018 mm")


def test_lightning_lines_are_logged_once_without_start_up_noise():
    """Under Hydra the root logger has the console and train.log handlers; ``import lightning``
    adds a console handler of its own, so every line was printed twice."""
    import io
    import logging

    import lightning  # noqa: F401  (adds its handler)
    from lightning.pytorch.utilities.rank_zero import rank_zero_info

    from hoe_train.training.run import _quiet_lightning

    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        _quiet_lightning()
        assert logging.getLogger("lightning").handlers == []
        rank_zero_info("GPU available: False, used: False")
        rank_zero_info("TPU available: False, using: 0 TPU cores")
        rank_zero_info("💡 Tip: For seamless cloud logging ...")
    finally:
        root.removeHandler(handler)
    assert stream.getvalue() == "GPU available: False, used: False\n"
