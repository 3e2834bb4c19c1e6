"""``hoe-refine`` over several worker processes (``refine/workers.py``), on the CPU with MuJoCo C:
per-scene results do not depend on the sharding or the batching, the merge keeps input order,
a failing worker fails the run without an output file, and bad flags are named."""

import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from fixture_scenes import grasp_states

from hoe_train.physics.config import PhysicsConfig
from hoe_train.refine import io as refine_io
from hoe_train.refine.cli import main
from hoe_train.refine.config import RefineConfig, SamplerConfig, parse_devices, parse_workers
from hoe_train.refine.io import load_scenes
from hoe_train.refine.sampler import refine
from hoe_train.refine.workers import (
    SceneResult,
    WorkerError,
    WorkerSpec,
    make_jobs,
    merge,
    plan_workers,
    refine_job,
    run_workers,
    split,
)

TINY = ["--iterations", "2", "--samples", "8", "--steps", "10"]
SAMPLER = SamplerConfig(iterations=2, samples=8, steps=10)
CONFIG = RefineConfig(iterations=2, samples=8, steps=10, backend="mujoco")
N_SCENES = 5


@pytest.fixture(scope="module")
def states(tmp_path_factory):
    """Five scenes: four mesh grasps of C1 and one ellipsoid object (two kinds of model)."""
    return grasp_states(tmp_path_factory.mktemp("shard") / "states.json", 4, 5,
                        ellipsoid_at=2, ellipsoid_from=1)


@pytest.fixture(scope="module")
def scenes(states):
    sc, _ = load_scenes(states)
    assert len(sc) == N_SCENES
    return sc


def _same(a, b):
    """Exact equality of two RefineResults (and contacts, when both have them)."""
    np.testing.assert_array_equal(a.vartheta, b.vartheta)
    np.testing.assert_array_equal(a.translation, b.translation)
    assert a.cost == b.cost and a.initial_cost == b.initial_cost
    np.testing.assert_array_equal(a.history, b.history)
    assert a.terms == b.terms and a.failed == b.failed and a.resets == b.resets


# -- pure functions ---------------------------------------------------------------------------

def test_split_covers_every_index_once():
    for n in (1, 4, 5, 17):
        for k in (1, 2, 3, 8):
            for strategy in ("contiguous", "round_robin"):
                shards = split(n, k, strategy)
                assert len(shards) == min(n, k) and all(shards)
                assert sorted(i for s in shards for i in s) == list(range(n))
                sizes = [len(s) for s in shards]
                assert max(sizes) - min(sizes) <= 1
    assert split(5, 2) == [[0, 1, 2], [3, 4]]
    assert split(5, 2, "round_robin") == [[0, 2, 4], [1, 3]]
    for bad in [(0, 2), (3, 0)]:
        with pytest.raises(ValueError):
            split(*bad)
    with pytest.raises(ValueError, match="strategy"):
        split(3, 2, "random")


def test_merge_keeps_input_order_whatever_the_completion_order():
    rng = random.Random(0)
    n = 11
    for strategy in ("contiguous", "round_robin"):
        shards = split(n, 4, strategy)
        parts = [[(i, f"scene{i}") for i in shard] for shard in shards]
        for _ in range(10):
            done = [rng.sample(p, len(p)) for p in rng.sample(parts, len(parts))]
            assert [item for _, item in merge(n, done)] == [f"scene{i}" for i in range(n)]
    with pytest.raises(ValueError, match="index 3 returned twice"):
        merge(4, [[(0, "a"), (3, "b")], [(1, "c"), (2, "d"), (3, "e")]])
    with pytest.raises(ValueError, match=r"no result for scene indices \[2\]"):
        merge(4, [[(0, "a"), (1, "b"), (3, "c")]])
    with pytest.raises(ValueError, match="outside"):
        merge(2, [[(0, "a"), (2, "b")]])


def test_parse_and_plan_flags(monkeypatch):
    assert parse_workers("3") == 3 and parse_workers("auto") == "auto"
    for bad in ("0", "-1", "two"):
        with pytest.raises(ValueError, match="workers must be"):
            parse_workers(bad)
    assert parse_devices("cuda:0,cuda:2") == (0, 2) and parse_devices("all") == "all"
    assert parse_devices([1, "cuda:3"]) == (1, 3)
    for bad in ("gpu0", "cuda:0,cuda:0", "cuda:"):
        with pytest.raises(ValueError, match="devices must"):
            parse_devices(bad)

    # MuJoCo C: the cores shared out; auto is one process on all of them.
    assert plan_workers("mujoco", workers="auto", cores=8) == [
        WorkerSpec("mujoco", None, None, None, "cpu")]
    specs = plan_workers("mujoco", workers=4, cores=8)
    assert len(specs) == 4 and {s.threads for s in specs} == {2}
    assert len(plan_workers("mujoco", workers=4, n_scenes=3, cores=8)) == 3
    assert plan_workers("mujoco", workers=2, threads=5, cores=8)[0].threads == 5
    with pytest.raises(ValueError, match="devices: the 'mujoco' backend runs on CPU threads"):
        plan_workers("mujoco", devices=[0])

    # PyBullet, one CPU thread per process: auto is one process per core.
    assert plan_workers("pybullet", cores=4) == [WorkerSpec("pybullet", None, None, None, "cpu")]
    assert plan_workers("pybullet", workers="auto", cores=3) == [
        WorkerSpec("pybullet", None, None, None, "cpu")] * 3
    assert len(plan_workers("pybullet", workers="auto", cores=4, n_scenes=2)) == 2
    assert len(plan_workers("pybullet", workers=5, cores=2, device="cpu")) == 5
    with pytest.raises(ValueError, match="threads: the 'pybullet' backend runs on one CPU thread "
                                         "per process"):
        plan_workers("pybullet", threads=2)
    with pytest.raises(ValueError, match="devices: the 'pybullet' backend runs on one CPU "
                                         "thread"):
        plan_workers("pybullet", devices=[0])
    with pytest.raises(ValueError, match="device='cuda': the 'pybullet' backend runs on the "
                                         "CPU"):
        plan_workers("pybullet", device="cuda")

    # mujoco-warp on (pretend) GPUs: one pinned process per card.
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    specs = plan_workers("warp", workers="auto", cuda_count=4)
    assert [s.cuda_visible for s in specs] == ["0", "1", "2", "3"]
    assert {s.device for s in specs} == {"cuda:0"}  # each child sees its card as cuda:0
    assert [s.label for s in specs] == ["cuda:0", "cuda:1", "cuda:2", "cuda:3"]
    specs = plan_workers("warp", devices="all", cuda_count=2)
    assert [s.cuda_visible for s in specs] == ["0", "1"]
    specs = plan_workers("warp", devices=[1, 3], workers=4, cuda_count=4)
    assert [s.label for s in specs] == ["cuda:1", "cuda:3", "cuda:1", "cuda:3"]
    # One worker runs in-process on the card it names, nothing pinned.
    assert plan_workers("warp", devices=[2], cuda_count=4) == [
        WorkerSpec("warp", "cuda:2", None, None, "cuda:2")]
    assert plan_workers("warp", workers="auto", cuda_count=4, n_scenes=1)[0].device == "cuda:0"
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,5,6,7")  # the parent's own selection
    assert [s.cuda_visible for s in plan_workers("warp", devices=[0, 3], cuda_count=4)] == [
        "4", "7"]
    with pytest.raises(ValueError, match=r"devices: cuda:5 is not visible \(4 CUDA"):
        plan_workers("warp", devices=[0, 5], cuda_count=4)
    with pytest.raises(ValueError, match="devices: no CUDA device is visible"):
        plan_workers("warp", devices="all", cuda_count=0)
    with pytest.raises(ValueError, match="cannot go with device 'cpu'"):
        plan_workers("warp", device="cpu", devices=[0], cuda_count=2)
    with pytest.raises(ValueError, match="device must be cpu, cuda or cuda:N"):
        plan_workers("warp", device="gpu", workers=2, cuda_count=2)
    # mujoco-warp without a GPU: CPU processes.
    assert [s.device for s in plan_workers("warp", workers=2, cuda_count=0)] == ["cpu", "cpu"]
    assert [s.device for s in plan_workers("warp", workers="auto", cuda_count=0)] == ["cpu"]


# -- per-scene random streams ---------------------------------------------------------------

def test_results_do_not_depend_on_the_batch(scenes):
    """A scene's result is the same alone, in any batch, at any position (its stream is keyed
    by its input index, not its place in the batch)."""
    from hoe_train.physics.backend_mujoco import MujocoBackend

    backend = MujocoBackend(threads=2)
    together = refine(scenes, backend, SAMPLER)
    for i, s in enumerate(scenes):
        (alone,) = refine([s], MujocoBackend(threads=1), SAMPLER, scene_ids=[i])
        _same(alone, together[i])
    order = [4, 1, 3]
    mixed = refine([scenes[i] for i in order], backend, SAMPLER, scene_ids=order)
    for i, res in zip(order, mixed, strict=True):
        _same(res, together[i])
    # Another key is another stream; the seed still decides everything. The samples differ
    # (their costs per iteration), whether or not one of them beats the estimate.
    (other,) = refine([scenes[0]], backend, SAMPLER, scene_ids=[7])
    assert not np.array_equal(other.history, together[0].history)
    with pytest.raises(ValueError, match="scene_ids"):
        refine(scenes[:2], backend, SAMPLER, scene_ids=[1, 1])


def test_batch_scenes_1_and_5_give_identical_results(scenes):
    specs = [WorkerSpec("mujoco", None, 2, None, "cpu")]
    runs = [refine_job(make_jobs(scenes, specs, dataclasses.replace(CONFIG, batch_scenes=batch),
                                 PhysicsConfig())[0]) for batch in (1, 2, 5)]
    for run in runs[1:]:
        assert [r.index for r in run] == list(range(N_SCENES))
        for a, b in zip(runs[0], run, strict=True):
            _same(a.result, b.result)
            assert json.dumps(a.contacts, default=np.ndarray.tolist) == json.dumps(
                b.contacts, default=np.ndarray.tolist)


@pytest.mark.slow
def test_cli_one_and_two_workers_write_identical_results(states, tmp_path):
    outs = {}
    for name, extra in [("w1", ["--workers", "1"]), ("w2", ["--workers", "2"]),
                        ("w2b1", ["--workers", "2", "--batch-scenes", "1"])]:
        outs[name] = tmp_path / f"{name}.json"
        assert main([str(states), "--out", str(outs[name]), *TINY, *extra]) == 0
    res = {k: json.loads(p.read_text()) for k, p in outs.items()}
    assert [w["scenes"] for w in res["w2"]["workers"]] == [3, 2]
    assert [w["threads"] for w in res["w2"]["workers"]] == [max(1, os.cpu_count() // 2)] * 2
    ref = res["w1"]["scenes"]
    assert [s["name"] for s in ref] == ["grasp0", "grasp1", "ellipsoid", "grasp2", "grasp3"]
    for other in ("w2", "w2b1"):
        for a, b in zip(ref, res[other]["scenes"], strict=True):
            for key in ("name", "vartheta", "translation", "theta", "cost", "terms",
                        "initial_cost", "history", "failed_rollouts", "resets",
                        "object_position", "contacts"):
                assert a[key] == b[key], (other, a["name"], key)


# -- failures ---------------------------------------------------------------------------------

def _die(job, events):
    """A worker that dies without a word (a crash, an OOM kill)."""
    os._exit(3)


def _report_env(job, events):
    """A worker that reports the CUDA_VISIBLE_DEVICES it was started with."""
    events.put(("progress", job.worker))
    events.put(("done", job.worker, [SceneResult(i, os.environ.get("CUDA_VISIBLE_DEVICES"),
                                                 None) for i in job.indices], 0.0))


@pytest.mark.slow
def test_workers_start_pinned_to_their_device(scenes, monkeypatch):
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "parent")
    specs = [WorkerSpec("warp", "cuda:0", None, v, f"cuda:{k}") for k, v in enumerate("73")]
    jobs = make_jobs(scenes, specs, dataclasses.replace(CONFIG, batch_scenes=2), PhysicsConfig())
    ticks = []
    parts = run_workers(jobs, progress=ticks.append, target=_report_env)
    merged = merge(N_SCENES, [p for p, _ in parts])
    assert [r.result for r in merged] == ["7", "7", "7", "3", "3"]
    assert sorted(ticks) == [0, 1]
    assert os.environ["CUDA_VISIBLE_DEVICES"] == "parent"  # the parent's own is untouched


@pytest.fixture(scope="module")
def scene_45(states):
    """The last fixture scene built for 45 DoF: a scene the 20-DoF sampler refuses."""
    sc, _ = load_scenes(states, dof=45)
    assert sc[4].dof == 45
    return sc[4]


@pytest.mark.slow
def test_a_worker_that_raises_fails_the_run(scenes, scene_45):
    """Scene 4 of the other DoF form: the sampler raises inside worker 1."""
    bad = [*scenes[:4], scene_45]
    specs = plan_workers("mujoco", workers=2, cores=2)
    jobs = make_jobs(bad, specs, CONFIG, PhysicsConfig())
    with pytest.raises(WorkerError, match=r"worker 1 \(cpu 1 threads, scenes 3-4\) failed: "
                                         r"ValueError: refine: scene 'grasp3' has dof 45") as e:
        run_workers(jobs)
    assert "Traceback" in e.value.remote_traceback and "sampler.py" in e.value.remote_traceback
    # Both workers die; whichever the parent sees dead first is reported (a race by design).
    with pytest.raises(WorkerError, match=r"worker [01] .* died with exit code 3"):
        run_workers(jobs, target=_die)


def test_cli_worker_error_exits_nonzero_without_output(states, scene_45, tmp_path, monkeypatch,
                                                       capsys):
    real = refine_io.load_scenes

    def with_a_bad_scene(*args, **kw):
        sc, skipped = real(*args, **kw)
        sc[4] = scene_45
        return sc, skipped

    monkeypatch.setattr(refine_io, "load_scenes", with_a_bad_scene)
    out = tmp_path / "never.json"
    assert main([str(states), "--out", str(out), *TINY, "--workers", "2"]) == 2
    err = capsys.readouterr().err
    assert ("1 scenes have another DoF form than refine.dof=20, e.g. scene 'grasp3' (index 4)"
            in err and "Traceback" not in err)
    assert not out.exists() and not list(tmp_path.iterdir())


@pytest.mark.parametrize("flags, message", [
    (["--workers", "0"], "argument --workers: workers must be a positive integer or 'auto', "
                         "got '0'"),
    (["--workers", "many"], "argument --workers: workers must be a positive integer"),
    (["--devices", "gpu0"], "argument --devices: devices must be 'all' or a comma-separated "
                            "list such as 'cuda:0,cuda:1', got 'gpu0'"),
])
def test_cli_bad_flag_values_are_named(states, tmp_path, capsys, flags, message):
    out = tmp_path / "never.json"
    with pytest.raises(SystemExit) as e:
        main([str(states), "--out", str(out), *flags])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("flags, message", [
    (["--backend", "mujoco", "--devices", "cuda:0"],
     "devices: the 'mujoco' backend runs on CPU threads"),
    (["--backend", "warp", "--device", "cpu", "--devices", "all"],
     "devices selects GPUs: it cannot go with device 'cpu'"),
])
def test_cli_devices_misuse_is_named(states, tmp_path, capsys, flags, message):
    out = tmp_path / "never.json"
    assert main([str(states), "--out", str(out), *flags]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU message")
def test_cli_devices_without_a_gpu(states, tmp_path, capsys):
    out = tmp_path / "never.json"
    assert main([str(states), "--out", str(out), "--backend", "warp", "--devices", "all"]) == 2
    assert "--devices: no CUDA device is visible" in capsys.readouterr().err


@pytest.mark.slow
def test_ctrl_c_leaves_no_output(states, tmp_path):
    """SIGINT to the whole process group (as a terminal's Ctrl-C): nothing is written and the
    workers go too."""
    out = tmp_path / "never.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "hoe_train.refine.cli", str(states), "--out", str(out),
           "--iterations", "5000", "--samples", "8", "--steps", "10", "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                            start_new_session=True)
    time.sleep(12)  # past the workers' start-up
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err.decode()
    assert "interrupted; nothing written" in err.decode()
    assert not out.exists() and not list(tmp_path.glob(".*.tmp"))
    for _ in range(100):  # the group empties: no worker left behind
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("a process of hoe-refine's group outlived it")


def test_contact_steps_come_with_the_contacts(scenes):
    """``refine_states(contact_steps=True)`` returns each refined state's records of every
    step, whose last step is the reported contacts; without ``contacts`` it is refused before
    anything is simulated."""
    from hoe_train.physics.rollout import ContactRecord
    from hoe_train.refine.service import refine_states

    cfg = RefineConfig(iterations=1, samples=4, steps=10, backend="mujoco", threads=1)
    with pytest.raises(ValueError, match="contact_steps needs refine.contacts=true"):
        refine_states(scenes[:1], dataclasses.replace(cfg, contacts=False), contact_steps=True)
    (item,) = refine_states(scenes[:1], cfg, contact_steps=True).results
    assert isinstance(item.records, ContactRecord) and (item.records.world == 0).all()
    last = item.records.take(item.records.step == cfg.steps - 1)
    assert len(last.world) == len(item.contacts) == item.result.contacts
    for i, c in enumerate(item.contacts):
        np.testing.assert_array_equal(c["force"], last.force[i])
    (plain,) = refine_states(scenes[:1], cfg).results
    assert plain.records is None and len(plain.contacts) == len(item.contacts)
