"""Shared fixtures: bundled robots with a scope attached, and a synthetic URDF with every
joint type rcmctl supports (aligned/unaligned revolute and prismatic, continuous, fixed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rcmctl import Laparoscope, RcmKinematics, load_robot

BUNDLED_NAMES = ["panda", "xarm7", "ur5", "kinova"]

MIXED_URDF = """<?xml version="1.0"?>
<robot name="mixed">
  <link name="base"/>
  <link name="l1"/><link name="l2"/><link name="l3"/><link name="l4"/>
  <link name="l5"/><link name="l6"/><link name="l7"/><link name="l8"/><link name="flange"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" effort="10" velocity="2.0"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.05 0 0.2" rpy="0.1 0.2 0.3"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="2.0"/></joint>
  <joint name="j3" type="prismatic"><parent link="l2"/><child link="l3"/>
    <origin xyz="0 0.1 0.25" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.1" upper="0.2" effort="10" velocity="0.5"/></joint>
  <joint name="j4" type="continuous"><parent link="l3"/><child link="l4"/>
    <origin xyz="0 0 0.2" rpy="0 0.3 0"/><axis xyz="0 1 0"/>
    <limit effort="10" velocity="2.5"/></joint>
  <joint name="fixed1" type="fixed"><parent link="l4"/><child link="l5"/>
    <origin xyz="0.02 0.03 0.15" rpy="0.4 0 0.2"/></joint>
  <joint name="j5" type="prismatic"><parent link="l5"/><child link="l6"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/><axis xyz="0.70710678 0.70710678 0"/>
    <limit lower="-0.05" upper="0.05" effort="10" velocity="0.5"/></joint>
  <joint name="j6" type="revolute"><parent link="l6"/><child link="l7"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-2.0" upper="2.0" effort="10" velocity="3.0"/></joint>
  <joint name="j7" type="continuous"><parent link="l7"/><child link="l8"/>
    <origin xyz="0 0.02 0.08" rpy="0 0 0"/><axis xyz="0.3 0.4 0.8660254"/>
    <limit effort="10" velocity="3.0"/></joint>
  <joint name="flange_joint" type="fixed"><parent link="l8"/><child link="flange"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/></joint>
</robot>
"""


@pytest.fixture(scope="session")
def mixed_urdf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("urdf") / "mixed.urdf"
    path.write_text(MIXED_URDF)
    return path


def make_kinematics(
    name: str, mixed_urdf: Path | None = None, angle_deg: float = 0.0
) -> RcmKinematics:
    if name == "mixed":
        robot = load_robot(mixed_urdf)
        scope = Laparoscope.from_xyz_rpy(
            "flange", 0.3, angle_deg, (0.01, -0.02, 0.03), (0.1, -0.2, 0.3)
        )
    else:
        robot = load_robot(name)
        scope = Laparoscope.from_xyz_rpy(
            robot.default_mount_frame, 0.35, angle_deg, (0.0, 0.01, 0.02)
        )
    return RcmKinematics(robot, scope)


@pytest.fixture(scope="session", params=[*BUNDLED_NAMES, "mixed"])
def kin(request: pytest.FixtureRequest, mixed_urdf: Path) -> RcmKinematics:
    """RcmKinematics of every bundled robot and of the mixed-joint URDF (30 deg scope there)."""
    angle = 30.0 if request.param in ("mixed", "kinova") else 0.0
    return make_kinematics(request.param, mixed_urdf, angle)


def random_configurations(kin: RcmKinematics, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [kin.robot.random_configuration(rng) for _ in range(n)]


@pytest.fixture(scope="session")
def tiny_depth_anything(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random Depth Anything saved to a temp dir, loaded offline by the tests."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    bb = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=56,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    cfg = DepthAnythingConfig(
        backbone_config=bb,
        fusion_hidden_size=16,
        neck_hidden_sizes=[8, 16, 32, 32],
        reassemble_hidden_size=32,
        head_hidden_size=8,
        patch_size=14,
    )
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("depth_anything")
    DepthAnythingForDepthEstimation(cfg).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def panda_start():
    """The bundled panda problem, its kinematics, q0 and the lambda at q0: the start of a
    controller test's closed loop."""
    from rcmctl import Problem

    problem = Problem.load("panda")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    lam0 = kin.lambda_at(q0, problem.p_trocar).lam
    return problem, kin, q0, lam0


def command_is_finite(cmd) -> bool:
    """Every number of a controller `Command` (q_next, qdot, lam_next, lam_dot) is finite."""
    return bool(
        np.all(np.isfinite(cmd.q_next))
        and np.all(np.isfinite(cmd.qdot))
        and np.isfinite(cmd.lam_next)
        and np.isfinite(cmd.lam_dot)
    )
