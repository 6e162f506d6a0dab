"""Learned perception in the MuJoCo loop: the depth providers, the latency model, the
training-data writer, and the command line's bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rcmctl.cli import EXIT_BAD_INPUT, main
from rcmctl.sim.learned import (
    DelayedTracking,
    MonoDepthConfig,
    PendingTarget,
    RenderedDepth,
    SimulatedMonoDepth,
    TrueDepth,
)

pytest.importorskip("cv2", reason="the perception extra")


def _depth_map(seed: int = 0) -> np.ndarray:
    """A smooth metric depth map (tissue 6-12 cm away, tilted, with a bump)."""
    h, w = 120, 160
    y, x = np.mgrid[0:h, 0:w]
    z = 0.06 + 0.06 * x / w + 0.01 * np.exp(-((x - 80) ** 2 + (y - 60) ** 2) / 400.0)
    return (z + 1e-4 * np.random.default_rng(seed).standard_normal((h, w))).astype(np.float32)


def test_mono_depth_is_invariant_to_its_unknown_scale_and_shift() -> None:
    from perception.depth import normalize_depth

    src = RenderedDepth()
    src.metric = _depth_map()
    clean = MonoDepthConfig(blur_sigma_at_320=0.0, noise=0.0)
    a = SimulatedMonoDepth(src, seed=1, config=clean)
    b = SimulatedMonoDepth(src, seed=2, config=clean)
    raw_a, raw_b = (m.relative_inverse_depth(src.metric) for m in (a, b))
    assert not np.allclose(raw_a, raw_b)  # different scale and shift ...
    frame = np.zeros((*src.metric.shape, 3), np.uint8)
    a.reset(), b.reset()
    expected = normalize_depth(1.0 / src.metric.astype(np.float64), inverse=True)
    np.testing.assert_allclose(a.predict(frame), expected, atol=1e-5)  # ... the same D~ (float32)
    np.testing.assert_allclose(b.predict(frame), expected, atol=1e-5)
    np.testing.assert_allclose(
        TrueDepth(src).predict(frame),
        normalize_depth(src.metric.astype(np.float64), inverse=False),
        atol=1e-12,
    )


def test_mono_depth_with_blur_and_noise_keeps_the_depth_order() -> None:
    src = RenderedDepth()
    src.metric = _depth_map()
    d = SimulatedMonoDepth(src, seed=3).predict(np.zeros((120, 160, 3), np.uint8))
    z = src.metric
    far, near = z > np.percentile(z, 80), z < np.percentile(z, 20)
    assert d[far].mean() > d[near].mean() + 0.5  # larger = farther, as the pipeline expects
    assert d.min() >= 0.0 and d.max() <= 1.0


def test_a_target_reaches_the_controller_only_after_its_perception_time() -> None:
    class Recorder:
        def __init__(self) -> None:
            self.tracked: list[tuple[int, object]] = []
            self.ticks = 0

        def track(self, target, q, lam):
            self.tracked.append((self.ticks, target))

        def step(self, q, lam):
            self.ticks += 1
            return None

    inner = Recorder()
    m = DelayedTracking(inner, dt=1e-3)
    m.track(PendingTarget("frame0", ready_at=0.0125), None, 0.0)  # 12.5 ms of perception
    for _ in range(12):
        m.step(None, 0.0)
    assert inner.tracked == []
    m.track(None, None, 0.0)  # a dropped frame: nothing to deliver
    m.step(None, 0.0)  # tick 12 (t = 12 ms): not yet
    m.step(None, 0.0)  # tick 13 (t = 13 ms >= 12.5 ms): delivered before the step
    assert inner.tracked == [(13, "frame0")]
    assert m.delivered == ["frame0"]


def test_sim_dataset_writes_the_surgatt_layout_deterministically(tmp_path: Path) -> None:
    from perception.data.surgatt import SurgAttDataset
    from rcmctl import Problem
    from rcmctl.errors import RenderUnavailable
    from rcmctl.sim.dataset import write_dataset

    problem = Problem.load("panda")
    try:
        write_dataset(tmp_path / "a", problem, videos=1, seed=1003, frames=12, size=(96, 72))
    except RenderUnavailable as exc:
        pytest.skip(f"no OpenGL context: {exc}")
    write_dataset(tmp_path / "b", problem, videos=1, seed=1003, frames=12, size=(96, 72))
    ds = SurgAttDataset(tmp_path / "a", "train")
    (video,) = ds.videos
    assert len(video) == 12
    labels_a = sorted((tmp_path / "a" / "labels").rglob("*.txt"))
    labels_b = sorted((tmp_path / "b" / "labels").rglob("*.txt"))
    assert [p.read_text() for p in labels_a] == [p.read_text() for p in labels_b]
    boxes = [list(map(float, p.read_text().split()[1:])) for p in labels_a if p.read_text()]
    assert boxes, "the working tip is in view in some frames"
    sizes = {round(b[2], 4) for b in boxes}
    assert len(sizes) > 1  # the box follows the projected footprint, never a constant


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (["--perception", "oracle", "--checkpoint", "x.pt"], "--checkpoint"),
        (["--perception", "surglat", "--checkpoint", "README.md"], "README.md"),
        (["--perception", "surglat", "--depth-weights", "no_such_dir"], "no_such_dir"),
        (["--perception", "surglat", "--depth", "mono", "--depth-weights", "."], "exclude"),
    ],
)
def test_track_refuses_perception_flags_that_make_no_sense(
    extra: list[str], fragment: str, tmp_path: Path, capsys
) -> None:
    argv = ["track", "--video", str(tmp_path / "v.mp4"), "--duration", "0.1", *extra]
    assert main(argv) == EXIT_BAD_INPUT
    assert fragment in capsys.readouterr().err
    assert not (tmp_path / "v.mp4").exists()


def _closed_loop(model, seconds: float = 2.0):
    """target_reaching on panda, hqp, the model on rendered frames (320 x 240, no depth,
    a fixed 20 ms perception latency for reproducibility)."""
    from perception.tracker import SurgLATTracker
    from rcmctl import Problem
    from rcmctl.sim.compare import make_method
    from rcmctl.sim.learned import LearnedPerception
    from rcmctl.sim.runner import run_episode
    from rcmctl.sim.scenarios import make_scenario
    from rcmctl.sim.scene import Scene

    problem = Problem.load("panda")
    scene = Scene(problem)
    dt = float(scene.model.opt.timestep)
    learned = LearnedPerception(
        scene,
        SurgLATTracker(model, color_order="bgr"),
        depth="none",
        render_size=(320, 240),
        latency_ms=20.0,
    )
    method = DelayedTracking(make_method("hqp", problem, dt), dt)
    scenario = make_scenario("target_reaching", scene.anatomy, seed=0, duration=seconds)
    log = run_episode(scene, scenario, method, learned, target_factory=learned.target_factory())
    learned.close()
    K = scene.intrinsics
    err = np.hypot(log.pixel_gt[:, 0] - K.cx, log.pixel_gt[:, 1] - K.cy)
    return log, learned, method, err


@pytest.fixture(scope="module")
def sim_model():
    from perception.checkpoint import SIM_CHECKPOINT, load_model
    from rcmctl.errors import RenderUnavailable
    from rcmctl.sim.render import LaparoscopeRenderer
    from rcmctl.sim.scene import Scene

    try:
        LaparoscopeRenderer(Scene.from_problem("panda"), 32, 24).close()
    except RenderUnavailable as exc:
        pytest.skip(f"no OpenGL context: {exc}")
    return load_model(SIM_CHECKPOINT)


def test_the_loop_recentres_on_what_the_shipped_model_sees_and_not_with_random_weights(
    sim_model,
) -> None:
    import copy

    import torch

    log, learned, method, err = _closed_loop(sim_model)
    # what track received is the pipeline's output of those frames, in order, scaled from
    # the 320 x 240 render to the problem camera (640 x 480), after the 20 ms latency
    received = method.delivered
    assert len(received) == len(learned.outputs) == log.frame_t.size
    for target, (x, y, _D, valid, _score) in zip(received, learned.outputs, strict=True):
        if target.valid:  # a valid target is the pipeline's valid output, scaled
            assert valid
            np.testing.assert_allclose(target.pixel, (2 * x, 2 * y), atol=1e-9)
        assert target.depth is None and target.depth_error is None  # depth "none"
    assert sum(t.valid for t in received) > 0.9 * len(received)
    assert err[0] > 80.0  # the target starts far off the image centre
    hold = err[log.frame_t >= 1.0]  # the second second: the hold
    assert np.median(hold) < 0.25 * err[0], (err[0], np.median(hold))

    random = copy.deepcopy(sim_model)
    torch.manual_seed(0)
    for m in random.modules():
        if hasattr(m, "reset_parameters"):
            m.reset_parameters()
    _, _, _, err_random = _closed_loop(random)
    hold_random = err_random[np.arange(err_random.size) >= err_random.size // 2]
    assert np.nanmedian(hold_random) > 0.5 * err_random[0], np.nanmedian(hold_random)


def test_compare_with_learned_depth_plots_distance_insertion_d_op_and_d_set(
    sim_model, tmp_path: Path
) -> None:
    from rcmctl import Problem
    from rcmctl.sim.compare import CompareSettings, run_compare

    settings = CompareSettings(
        scenarios=("depth_change",),
        methods=("pinv",),
        duration=0.4,
        perception="surglat",
        learned={"depth": "true", "render_size": (160, 120), "latency_ms": 20.0},
    )
    summary = run_compare(Problem.load("panda"), settings, tmp_path)
    assert "depth_depth_change.png" in summary["plots"]
    assert (tmp_path / "depth_depth_change.png").stat().st_size > 10_000
    row = summary["results"]["depth_change"]["pinv"]
    assert row["depth"] == "true" and row["frames_perceived"] + row["frames_dropped"] == 12


def test_mono_depth_perceives_a_real_change_of_distance(sim_model) -> None:
    """depth_change with the camera held still: the tissue (and the target on it) comes
    30 % nearer in 3 s. The temporal depth reference must see it in the simulated
    monocular depth's frames (per-frame normalised d_op barely moves: docs/benchmarks.md),
    and D reaches the controller only when the scenario regulates depth."""
    from perception.tracker import SurgLATTracker
    from rcmctl import Problem
    from rcmctl.kinematics.camera import project
    from rcmctl.sim.learned import LearnedPerception
    from rcmctl.sim.scenarios import make_scenario
    from rcmctl.sim.scene import Scene

    scene = Scene(Problem.load("panda"))
    learned = LearnedPerception(
        scene, SurgLATTracker(sim_model, color_order="bgr"), depth="mono", render_size=(320, 240)
    )
    scenario = make_scenario("depth_change", scene.anatomy, seed=0, duration=3.0)
    scene.reset()
    learned.reset()
    try:
        ratios = []
        for k, t in enumerate(np.arange(0.0, 2.0, 1.0 / 30.0)):
            world = scenario.world(t)
            scenario.apply(scene, world)
            scene.forward_kinematics()
            learned._busy_until = -np.inf  # every frame perceived: the open-loop signal
            obs = learned.observe(t, world.target, scene.camera_pose(), depth_regulation=k > 0)
            ratios.append(project(world.target, scene.camera_pose(), scene.intrinsics)[1])
            if k == 0:
                assert obs.depth_error is None  # not regulated: no D, as with the oracle
    finally:
        learned.close()
    true_ratio = ratios[-1] / ratios[0]
    _t, _d_op, d_set, rho, D = learned.depth_trace[-1]
    assert true_ratio < 0.8  # the tissue came > 20 % nearer
    assert rho == pytest.approx(true_ratio, abs=0.05)
    assert obs.valid and obs.depth_error == pytest.approx(D)
    assert D == pytest.approx(rho - (1.0 + d_set - 0.3))  # relative distance error, d_near 0.3
    assert obs.depth is None  # no metric depth reaches the controller with mono


@pytest.mark.slow
@pytest.mark.parametrize("method", ["pinv", "hqp"])
def test_mono_depth_holds_the_working_distance_in_depth_change(
    sim_model, method: str, tmp_path: Path
) -> None:
    """The issue's metric goal: the camera-to-target distance along the optical axis stays
    within 25 % of its start with --depth mono, and leaves that band with --depth none."""
    from rcmctl import Problem
    from rcmctl.sim.compare import CompareSettings, run_compare

    ratio = {}
    for depth in ("mono", "none"):
        settings = CompareSettings(
            scenarios=("depth_change",),
            methods=(method,),
            duration=6.0,  # one period: the tissue 30 % nearer at 3 s and back
            perception="surglat",
            learned={"depth": depth, "latency_ms": 30.0},
        )
        row = run_compare(Problem.load("panda"), settings, tmp_path / depth)["results"]
        r = row["depth_change"][method]
        ratio[depth] = (r["distance_ratio_min"], r["distance_ratio_max"])
        assert r["rcm_max_mm"] <= 0.5 and r["stopped_ticks"] == 0
    assert 0.75 <= ratio["mono"][0] and ratio["mono"][1] <= 1.25, ratio
    assert ratio["none"][0] < 0.75, ratio
