"""ntp_lite: humanoid locomotion as next token prediction, as a runnable kit.

Public names are imported lazily (``import ntp_lite`` stays cheap; MuJoCo, Pinocchio and torch load when used).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS: dict[str, str] = {
    "preset_name": "ntp_lite.config",
    "for_preset": "ntp_lite.config",
    "tiny_mode": "ntp_lite.config",
    "ConfigError": "ntp_lite.config",
    "RobotConfig": "ntp_lite.robot",
    "build_spec": "ntp_lite.robot",
    "build_model": "ntp_lite.robot",
    "export_xml": "ntp_lite.robot",
    "EnvConfig": "ntp_lite.sim",
    "DigitEnv": "ntp_lite.sim",
    "TeacherConfig": "ntp_lite.teacher",
    "Teacher": "ntp_lite.teacher",
    "RolloutConfig": "ntp_lite.rollouts",
    "rollout": "ntp_lite.rollouts",
    "run_episode": "ntp_lite.rollouts",
    "EvalConfig": "ntp_lite.evaluate.scenarios",
    "TeacherPolicy": "ntp_lite.teacher",
    "Policy": "ntp_lite.evaluate.policies",
}
_EXPORTS.update({name: "ntp_lite.dataset" for name in (
    "OBS_DIM", "ACTION_DIM", "FPS", "OBS_FIELDS", "OBS_NAMES", "ACTION_NAMES", "JOINT_NAMES", "TASKS", "Episode",
    "DatasetError", "TrajectoryDataset", "GenerateResult", "generate", "finalize", "write_dataset", "open_dataset",
    "combined_stats")})
_EXPORTS.update({name: "ntp_lite.pinocchio_io" for name in (
    "load_pinocchio", "mujoco_to_pinocchio_q", "pinocchio_to_mujoco_q", "mujoco_to_pinocchio_v")})
_EXPORTS.update({"joint_table": "ntp_lite.robot", "stand": "ntp_lite.sim"})
_EXPORTS.update({name: "ntp_lite.motion" for name in (
    "MotionClip", "MotionError", "GaitConfig", "VideoNoiseConfig", "synthesize_gait", "load_deepmimic", "load_bvh",
    "load_amass", "load_phalp", "emulate_video")})
_EXPORTS.update({name: "ntp_lite.retarget" for name in (
    "Retargeter", "RetargetConfig", "RetargetRunConfig", "RetargetError", "scale_targets", "render_trajectory",
    "time_scale_clip")})
_EXPORTS.update({"ModelConfig": "ntp_lite.model", "NTPTransformer": "ntp_lite.model",
                 "EpisodeWindows": "ntp_lite.tokens", "Normalizer": "ntp_lite.tokens",
                 "StudentPolicy": "ntp_lite.policy", "load_checkpoint": "ntp_lite.policy",
                 "TrainConfig": "ntp_lite.train",
                 "SelectConfig": "ntp_lite.selection", "select": "ntp_lite.selection"})

__all__ = sorted(_EXPORTS) + ["__version__"]


# ``ntp_lite.suite.load(...)``, ``ntp_lite.train.train(...)`` without importing them at ``import ntp_lite``. No
# function is exported under a submodule's name: ``ntp_lite.train`` is always the module, whatever was imported first
_SUBMODULES = ("suite", "train", "evaluate")


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"ntp_lite.{name}")
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ntp_lite' has no attribute {name!r}")


def __dir__():
    return __all__


def _register_envs() -> None:
    try:
        import gymnasium
    except ImportError:  # gymnasium is a dependency; stay importable without it
        return
    if "ntp_lite/Digit-v0" not in gymnasium.registry:
        gymnasium.register(id="ntp_lite/Digit-v0", entry_point="ntp_lite.sim:DigitEnv")


_register_envs()

