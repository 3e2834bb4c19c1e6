"""Package ``__init__``s export their names lazily (``lazy_loader.attach``), and every console
script answers ``--help`` without the heavy libraries (torch, warp, MuJoCo, Lightning, SciPy,
trimesh, matplotlib): the project's rule "keep heavy imports out of package ``__init__``s and CLI
start-up"."""

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The public API as each package's __init__ exported it eagerly before it became lazy (commit
# 909e15a): {package: {submodule: names}}. A lazy __init__ must export exactly these names, each
# the very object its submodule defines.
PUBLIC = {
    "hoe_train.data": {
        "schema": ["FIELDS", "FLAGS", "SCHEMA_VERSION", "SampleError", "check_columns",
                   "check_sample", "check_samples", "empty_sample"],
        "shards": ["CanonicalDataset", "DatasetError", "ShardWriter", "validate_dataset"],
    },
    "hoe_train.data.convert": {
        "frame": ["DatasetRootError", "Frame", "FrameError", "ManoParams", "ObjectPose"],
        "registry": ["DatasetParser", "available", "get_parser", "register"],
    },
    "hoe_train.evaluation": {
        "plots": ["histogram_figure", "improved_share", "plot_histograms", "plot_refinement",
                  "plot_sim2real", "refinement_figure", "save_png", "sim2real_figure"],
        "sim2real": ["CATEGORIES", "GroupStats", "Measurement", "MeasurementError",
                     "Sim2RealResult", "analyse", "fill_costs", "read_measurements"],
    },
    "hoe_train.export": {
        "bundle": ["FORMAT", "TOLERANCE", "BundleError", "load_bundle", "read_config",
                   "write_bundle"],
    },
    "hoe_train.geometry": {
        "ellipsoid": ["ellipsoid_implicit", "ellipsoid_local", "ellipsoid_matrix",
                      "ellipsoid_volume", "surface_points"],
        "rotations": ["axis_angle_to_matrix", "axis_angle_to_quaternion", "euler_xyz_to_matrix",
                      "matrix_to_axis_angle", "matrix_to_euler_xyz", "matrix_to_quaternion",
                      "quaternion_to_axis_angle", "quaternion_to_matrix", "rotation_angle"],
        "sphere": ["N_SURFACE_SAMPLES", "sphere_directions"],
    },
    "hoe_train.hand": {
        "dof": ["clamp_vartheta", "hinges", "joint_limits", "theta_to_vartheta",
                "vartheta_to_theta"],
        "model": ["PHI_DIM", "EllipsoidState", "HandModel"],
        "template": ["HandTemplate", "default_template"],
        "tree": ["HandTree", "LinkSpec", "hand_tree"],
        "urdf": ["ChainPose", "HandChain", "hand_urdf"],
    },
    "hoe_train.inference": {
        "predict": ["IMAGE_SIZE", "Predictor", "prepare_images", "refine_results"],
    },
    "hoe_train.losses": {
        "penetration": ["PAIRS", "pair_weights", "penetration_loss",
                        "penetration_loss_reference"],
    },
    "hoe_train.mano": {
        "layer": ["FINGERTIP_VERTEX_IDS", "TIP_ORDER", "ManoLayer", "ManoOutput",
                  "axis_angle_to_matrix"],
        "loader": ["KNOWN_MD5", "ManoFileError", "ManoModel", "UnsafePickleError", "detect_side",
                   "file_md5", "load_mano"],
    },
    "hoe_train.metrics": {
        "contact": ["ContactGeometry", "contact_geometry", "intersection_volume",
                    "intersection_volume_voxels", "max_penetration", "scene_contact_geometry"],
        "hasson": ["HassonSimulation", "hasson_displacement", "hasson_simulation",
                   "require_pybullet"],
        "pose": ["ROOT_MIDDLE_MCP", "ROOT_WRIST", "MetricSummary", "align_reference_mesh",
                 "mask_iou", "mpjpe_mm", "mpvpe_mm", "state_masks", "summarise"],
        "simulation": ["HASSON_STEPS", "PAPER_STEPS", "SimulationDisplacement",
                       "simulation_displacement", "state_stability_cost"],
    },
    "hoe_train.models": {
        "joint_regressor": ["JointRegressor", "fit_joint_regressor", "load_joint_regressor",
                            "sample_hand_params", "save_joint_regressor", "surface_points"],
        "network": ["IMAGENET_MEAN", "IMAGENET_STD", "N_POINTS", "OUTPUT_KEYS", "HOENet",
                    "NetConfig", "load_encoder_weights", "normalise"],
    },
    "hoe_train.physics": {
        "backend": ["Backend", "CapacityError", "backend_names", "make_backend",
                    "register_backend"],
        "config": ["PhysicsConfig", "PhysicalBounds", "BOUNDS"],
        "link_meshes": ["with_link_meshes"],
        "rollout": ["RolloutResult", "ContactRecord", "contact_table", "contact_points"],
        "scene": ["ObjectBody", "Scene", "object_from_ellipsoid", "object_from_mesh",
                  "scene_from_state"],
        "backend_mujoco": ["MujocoBackend"],
        "backend_warp": ["WarpBackend"],
        "backend_pybullet": ["PybulletBackend"],
    },
    "hoe_train.refine": {
        "config": ["CostConfig", "RefineConfig", "SamplerConfig", "TERMS"],
        "cost": ["StabilityCost", "stability_cost"],
        "sampler": ["RefineResult", "refine"],
        "service": ["RefineReport", "refine_states"],
        "workers": ["SceneResult", "WorkerError"],
    },
    "hoe_train.render": {
        "raycast_render": ["RenderOutput", "backgrounds", "crop_to_box", "render", "shade",
                           "visible_masks"],
    },
}

# Top-level packages that neither a package import nor a CLI's --help may load.
HEAVY = ("torch", "torchvision", "warp", "mujoco", "mujoco_warp", "pybullet", "lightning",
         "pytorch_lightning", "pytorch_kinematics", "hydra", "scipy", "trimesh", "matplotlib",
         "skimage", "onnx", "onnxruntime", "pybullet")


def _loaded_heavy(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter, then print the HEAVY packages it loaded (last line)."""
    probe = (code + "\nimport sys as _s\n"
             f"print(sorted({{m.split('.')[0] for m in _s.modules}} & set({HEAVY!r})))\n")
    return subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)


def test_every_package_init_is_listed():
    # A new package with re-exports gets its row in PUBLIC (and so these checks).
    packages = {".".join(p.parent.relative_to(ROOT).parts)
                for p in (ROOT / "hoe_train").rglob("__init__.py")
                if "__all__" in p.read_text() or "attach(" in p.read_text()}
    assert packages == set(PUBLIC)


@pytest.mark.parametrize("package", sorted(PUBLIC))
def test_package_exports_the_same_names_from_the_same_submodules(package):
    pkg = importlib.import_module(package)
    expected = sorted(n for names in PUBLIC[package].values() for n in names)
    assert sorted(pkg.__all__) == expected
    assert set(expected) <= set(dir(pkg))
    for sub, names in PUBLIC[package].items():
        module = importlib.import_module(f"{package}.{sub}")
        for name in names:
            assert getattr(pkg, name) is getattr(module, name), f"{package}.{name}"
    star: dict = {}
    exec(f"from {package} import *", star)
    assert sorted(k for k in star if k != "__builtins__") == expected
    with pytest.raises(AttributeError, match="no_such_name"):
        pkg.no_such_name  # noqa: B018


def test_importing_every_package_loads_nothing_heavy():
    code = "".join(f"import {p}\n" for p in sorted(PUBLIC))
    run = _loaded_heavy(code)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "[]", run.stdout + run.stderr


def _console_scripts() -> dict[str, str]:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]["scripts"]


def test_the_console_scripts_are_the_expected_ones():
    # Guards the parametrisation below against an empty or misread [project.scripts].
    assert set(_console_scripts()) == {"hoe-synth", "hoe-refine", "hoe-export", "hoe-infer",
                                       "hoe-convert", "hoe-export-images"}


@pytest.mark.parametrize("script", sorted(_console_scripts()))
def test_console_script_help_loads_nothing_heavy(script):
    module, _, func = _console_scripts()[script].partition(":")
    code = (f"import sys\nsys.argv = [{script!r}, '--help']\n"
            f"from {module} import {func}, build_parser\n"
            "build_parser()\n"
            "try:\n"
            f"    {func}()\n"
            "except SystemExit as e:\n"
            "    print('EXIT', e.code)\n")
    run = _loaded_heavy(code)
    assert run.returncode == 0, run.stderr
    out = run.stdout.strip().splitlines()
    assert out[0].startswith(f"usage: {script} "), run.stdout
    assert out[-2] == "EXIT 0", run.stdout + run.stderr
    assert out[-1] == "[]", run.stdout + run.stderr


def test_cli_startup_bench_times_every_script():
    # bench/cli_startup.py's behaviour, not its numbers: a row per console script, finite times.
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "cli_startup.py"), "--repeats",
                          "1"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    rows = {line.split(" | ")[0].strip("| `"): line for line in run.stdout.splitlines()
            if line.startswith("| `")}
    assert set(rows) == {'python -c "import numpy"'} | {f"{s} --help" for s in _console_scripts()}
    for line in rows.values():
        seconds = float(line.split(" | ")[1].split()[0])
        assert 0 < seconds < 300, line
