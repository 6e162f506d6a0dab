"""Scenarios: deterministic from the seed, targets on the tissue, the advertised motions."""

from __future__ import annotations

import numpy as np
import pytest

from rcmctl.errors import SimError
from rcmctl.sim.scenarios import (
    SCENARIOS,
    Bleeding,
    DepthChange,
    TargetReaching,
    TissueManipulation,
    make_scenario,
)
from rcmctl.sim.scene import Scene


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene.from_problem("panda")


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_same_seed_same_world_and_targets_on_the_tissue(scene: Scene, name: str) -> None:
    a = make_scenario(name, scene.anatomy, seed=4, duration=6.0)
    b = make_scenario(name, scene.anatomy, seed=4, duration=6.0)
    an = scene.anatomy
    for t in np.linspace(0.0, 6.0, 25):
        wa, wb = a.world(t), b.world(t)
        np.testing.assert_array_equal(wa.target, wb.target)
        np.testing.assert_array_equal(wa.instrument_tips, wb.instrument_tips)
        np.testing.assert_array_equal(wa.bleeding, wb.bleeding)
        # the target is the target instrument's tip, on the (possibly moved) tissue surface
        np.testing.assert_array_equal(wa.target, wa.instrument_tips[wa.target_instrument])
        assert wa.target[2] == pytest.approx(an.tissue_z + wa.tissue_offset[2], abs=1e-12)
        rel = wa.target - an.view_center - wa.tissue_offset
        assert np.hypot(np.dot(rel, an.image_x), np.dot(rel, an.image_y)) < 0.04
    a.apply(scene, a.world(1.0))  # the scene accepts every state
    scene.reset()


def test_random_scenarios_change_with_the_seed(scene: Scene) -> None:
    for name in ("target_reaching", "tissue_manipulation", "bleeding"):
        a = make_scenario(name, scene.anatomy, seed=1, duration=6.0)
        b = make_scenario(name, scene.anatomy, seed=2, duration=6.0)
        assert not np.allclose(a.world(5.0).target, b.world(5.0).target)


def test_target_reaching_jumps_at_the_step_times(scene: Scene) -> None:
    sc = make_scenario("target_reaching", scene.anatomy, seed=0, duration=10.0)
    assert isinstance(sc, TargetReaching)
    for t_step in sc.step_times()[1:4]:
        before = sc.world(t_step - 1e-3).target
        after = sc.world(t_step + sc.move).target
        assert np.linalg.norm(after - before) >= sc.min_jump - 1e-9
        # and holds still in between
        np.testing.assert_allclose(sc.world(t_step + 1.0).target, after, atol=1e-12)


def test_tissue_manipulation_jitters_and_occludes(scene: Scene) -> None:
    sc = make_scenario("tissue_manipulation", scene.anatomy, seed=0, duration=10.0)
    assert isinstance(sc, TissueManipulation)
    t = np.arange(0.0, 2.0, 1e-2)
    p = np.array([sc.world(x).target for x in t])
    accel = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1) / 1e-4
    assert accel.max() > 0.5  # [m/s^2] jitter (2.5-6 Hz, 1 mm)
    assert sc.occluded_intervals()
    t0, t1 = sc.occluded_intervals()[0]
    w = sc.world(0.5 * (t0 + t1))
    sc.apply(scene, w)
    scene.forward_kinematics()
    target_body = int(scene.instrument_bodies[w.target_instrument])
    assert not scene.line_of_sight(w.target, ignore_body=target_body)
    scene.reset()


def test_bleeding_spreads_and_degrades_perception_on_the_target(scene: Scene) -> None:
    sc = make_scenario("bleeding", scene.anatomy, seed=0, duration=10.0)
    assert isinstance(sc, Bleeding)
    radii = np.array([sc.world(t).bleeding[:, 2] for t in np.linspace(0, 10, 21)])
    assert np.all(np.diff(radii, axis=0) >= -1e-15)  # discs only grow
    assert radii[0].max() == 0.0 and radii[-1].min() > 0.0
    scales = {sc.world(t).perception_scale for t in np.linspace(0, 10, 101)}
    assert scales <= {1.0, 3.0}


def test_depth_change_moves_the_target_along_the_view_axis(scene: Scene) -> None:
    sc = make_scenario("depth_change", scene.anatomy, seed=0, duration=6.0)
    assert isinstance(sc, DepthChange)
    axis = scene.anatomy.view_axis
    d = sc.world(3.0).target - sc.world(0.0).target
    assert np.dot(d, -axis) == pytest.approx(sc.amplitude, rel=1e-9)
    np.testing.assert_allclose(d - np.dot(d, axis) * axis, 0.0, atol=1e-12)
    assert sc.world(1.0).depth_regulation


def test_bad_scenario_arguments(scene: Scene) -> None:
    with pytest.raises(SimError, match="unknown scenario 'nope'.*target_reaching"):
        make_scenario("nope", scene.anatomy)
    with pytest.raises(SimError, match="duration.*-1"):
        make_scenario("bleeding", scene.anatomy, duration=-1.0)
    with pytest.raises(SimError, match="seed.*1.5"):
        make_scenario("bleeding", scene.anatomy, seed=1.5)  # type: ignore[arg-type]
