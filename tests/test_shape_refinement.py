"""The model-based shape refinement: the diver's bone lengths and the detected 2D fix the lifted shape's depth."""

import numpy as np
import pytest
from test_pose_solver import CAMERA, diver_skeleton, random_pose

from diverfollow.camera import project_to_pixels
from diverfollow.perception.pipeline import PerceptionPipeline
from diverfollow.perception.pose_solver import PoseSolver, solve_diver_pose
from diverfollow.perception.shape_refinement import RefinementConfig, refine_shape
from diverfollow.skeleton import LIMBS, NUM_BONES, NUM_JOINTS, PARENTS, SPINE, bone_lengths, limb_lengths


def flattened(joints: np.ndarray, factor: float) -> np.ndarray:
    """``joints`` (camera frame) with every joint's depth offset from the Spine shrunk by ``factor``."""
    out = joints.copy()
    out[:, 2] = joints[SPINE, 2] + factor * (joints[:, 2] - joints[SPINE, 2])
    return out


def scene(seed: int, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A diver's true joints (camera frame) and their exact pixels."""
    R, t = random_pose(np.random.default_rng(seed), range_m)
    joints = diver_skeleton() @ R.T
    joints = joints - joints[SPINE] + t
    return joints, project_to_pixels(joints, CAMERA)


def test_bone_lengths_are_the_skeletons_bones():
    joints = diver_skeleton()
    lengths = bone_lengths(joints)
    assert lengths.shape == (NUM_BONES,)
    for j in range(1, NUM_JOINTS):
        assert lengths[j - 1] == pytest.approx(np.linalg.norm(joints[j] - joints[PARENTS[j]]))
    assert bone_lengths(np.stack([joints, 2 * joints])).shape == (2, NUM_BONES)


def paper_and_refined(seed: int, range_m: float, factor: float, missing: list[int] | None = None):
    """Spine errors (m) of PnP on a shape flattened by ``factor``, and of the refinement started from it."""
    truth, pixels = scene(seed, range_m)
    if missing:
        pixels[missing] = np.nan
    lifted = flattened(truth, factor) - truth[0]  # the lifter's root-relative shape, flattened
    paper = solve_diver_pose(PoseSolver(CAMERA), lifted, pixels, limb_lengths(truth))
    assert paper.pnp.valid
    placed = paper.joints_body @ paper.pnp.rotation.T + paper.pnp.translation
    fitted = refine_shape(placed, pixels, bone_lengths(truth), lifted, CAMERA)
    assert fitted.valid and fitted.reason == ""
    assert fitted.bone_error_max_m < 0.01
    assert fitted.reprojection_rms_px < fitted.pixel_sigma_px  # the 2D and the flat prior compromise
    return (np.linalg.norm(paper.pnp.translation - truth[SPINE]),
            np.linalg.norm(fitted.joints_camera[SPINE] - truth[SPINE]))  # fmt: skip


@pytest.mark.parametrize("range_m", [3.0, 6.0, 11.0])
def test_refinement_undoes_most_of_a_flattened_shapes_depth_bias_at_every_range(range_m):
    """A shape flattened in depth puts PnP too far; fitted to the bones and the 2D, the diver comes nearer the truth.

    Mean over 8 random attitudes; the lifter's direction prior keeps part of the
    flattening: measured 0.30, 0.31 and 0.36 of PnP's error at 3, 6 and 11 m. The 2D's σ is
    a share of the diver's apparent size, so the 2D corrects as much far away as near; with
    a fixed 6 px it was 0.55 at 3 m and 0.75 at 6 m.
    """
    at_most = 0.45
    errors = np.array([paper_and_refined(seed, range_m, 0.7) for seed in range(8)])
    paper, fitted = errors.mean(axis=0)
    assert fitted < at_most * paper, (fitted, paper)


def test_refinement_leaves_missing_joints_to_the_bones_and_the_shape():
    errors = np.array([paper_and_refined(seed, 4.0, 0.7, missing=[3, 6, 12, 15]) for seed in range(8)])
    paper, fitted = errors.mean(axis=0)  # ankles and wrists not found: measured 0.33 of PnP's error
    assert fitted < 0.5 * paper, (fitted, paper)


def test_the_2d_sigma_is_a_share_of_the_divers_apparent_size():
    """The same attitude at 3 and 12 m: σ_px = 0.045 × the start's mean image limb length, in proportion to 1/range."""
    sigmas = []
    for range_m in (3.0, 12.0):
        truth, pixels = scene(7, range_m)
        fitted = refine_shape(truth, pixels, bone_lengths(truth), truth - truth[0], CAMERA)
        ends = np.array(LIMBS)
        limb_px = np.linalg.norm(pixels[ends[:, 0]] - pixels[ends[:, 1]], axis=1).mean()
        assert fitted.pixel_sigma_px == pytest.approx(RefinementConfig().pixel_sigma_limbs * limb_px, rel=1e-9)
        sigmas.append(fitted.pixel_sigma_px)
    assert sigmas[0] / sigmas[1] == pytest.approx(4.0, rel=0.05)  # the same shape, a quarter of the range
    floor = RefinementConfig(pixel_sigma_floor_px=50.0)
    truth, pixels = scene(7, 3.0)
    assert refine_shape(truth, pixels, bone_lengths(truth), truth - truth[0], CAMERA, floor).pixel_sigma_px == 50.0


def test_refinement_keeps_an_exact_shape_exact():
    truth, pixels = scene(11, 5.0)
    fitted = refine_shape(truth, pixels, bone_lengths(truth), truth - truth[0], CAMERA)
    assert fitted.valid
    np.testing.assert_allclose(fitted.joints_camera, truth, atol=1e-6)


def _bent(joints: np.ndarray, child: int, degrees: float) -> np.ndarray:
    """``joints`` with the bone into ``child`` (and joints below it) turned by ``degrees`` about the camera x axis."""
    out = joints.copy()
    a = np.radians(degrees)
    R = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    below = [child] + [j for j in range(NUM_JOINTS) if PARENTS[j] == child]
    pivot = joints[PARENTS[child]]
    out[below] = (joints[below] - pivot) @ R.T + pivot
    return out


def test_a_lifted_bone_far_off_does_not_move_the_whole_diver():
    """The exact 2D and an exact shape but for both shins 50° off (as the lifter gets a swimmer's shins now and then).

    The robust loss lets the two shins disagree; squared residuals (a robust scale so large
    that the loss is quadratic) move the whole skeleton to share the disagreement out.
    Measured at 5 m over these 6 attitudes: median 0.011 m, max 0.051 m robust; median 0.070 m,
    max 0.13 m squared.
    """
    moved: dict[float, list[float]] = {1.0: [], 1e6: []}
    for seed in range(6):
        truth, pixels = scene(seed, 5.0)
        lifted = _bent(_bent(truth, 3, 50.0), 6, 50.0) - truth[0]  # knee → ankle on both legs
        for scale, out in moved.items():
            config = RefinementConfig(robust_scale=scale)
            fitted = refine_shape(truth, pixels, bone_lengths(truth), lifted, CAMERA, config)
            assert fitted.valid
            out.append(float(np.linalg.norm(fitted.joints_camera[SPINE] - truth[SPINE])))
    assert RefinementConfig().robust_scale == 1.0
    robust, squared = np.median(moved[1.0]), np.median(moved[1e6])
    assert robust < 0.04 and max(moved[1.0]) < 0.12, moved
    assert robust < 0.5 * squared, moved


def test_a_zero_confidence_joint_counts_as_missing_and_a_doubtful_one_pulls_less():
    truth, pixels = scene(4, 4.0)
    lifted = flattened(truth, 0.7) - truth[0]
    start = lifted + truth[0]
    bad = pixels.copy()
    bad[12] += [80.0, -60.0]  # a wrist found far from where it is
    confidence = np.ones(16)
    confidence[12] = 0.0
    ignored = refine_shape(start, bad, bone_lengths(truth), lifted, CAMERA, confidence=confidence)
    missing = pixels.copy()
    missing[12] = np.nan
    np.testing.assert_allclose(ignored.joints_camera, refine_shape(start, missing, bone_lengths(truth), lifted,
                                                                   CAMERA).joints_camera, atol=1e-6)  # fmt: skip
    confidence[12] = 0.2
    doubtful = refine_shape(start, bad, bone_lengths(truth), lifted, CAMERA, confidence=confidence)
    trusted = refine_shape(start, bad, bone_lengths(truth), lifted, CAMERA)
    pull = [np.linalg.norm(f.joints_camera[12] - ignored.joints_camera[12]) for f in (doubtful, trusted)]
    assert 0.0 < pull[0] < pull[1]
    with pytest.raises(ValueError, match=r"confidence must lie in \[0, 1\]"):
        refine_shape(start, pixels, bone_lengths(truth), lifted, CAMERA, confidence=np.full(16, 1.5))
    with pytest.raises(ValueError, match="confidence must have shape"):
        refine_shape(start, pixels, bone_lengths(truth), lifted, CAMERA, confidence=np.ones(15))


@pytest.mark.parametrize("robust_scale", [1.0, 1e6])
def test_the_analytic_jacobian_is_the_residuals_derivative(robust_scale):
    """The compiled Jacobian against central differences of the compiled residuals, robust groups far out included.

    A flattened start with two missing joints, one lifted bone with no direction, doubtful
    confidences and a wrist 40 px off, so that joints and bones sit both in the Cauchy loss's
    quadratic core and far out on its tail.
    """
    from diverfollow.perception import shape_refinement as sr

    truth, pixels = scene(3, 4.0)
    pixels[[5, 13]] = np.nan
    pixels[12] += [40.0, -25.0]
    seen = np.flatnonzero(np.all(np.isfinite(pixels), axis=1)).astype(np.int64)
    lifted = flattened(truth, 0.7) - truth[0]
    bones = lifted[1:] - lifted[list(PARENTS[1:])]
    prior = bones / np.linalg.norm(bones, axis=1)[:, None]
    prior[8] = 0.0  # a bone the lifter gave no direction
    arguments = (seen, np.ascontiguousarray(pixels[seen]), np.sqrt(np.linspace(0.3, 1.0, len(seen))),
                 bone_lengths(truth), prior, np.array([CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy]),
                 np.array([6.0, 0.01, 0.15]), robust_scale**2)  # fmt: skip
    x = (flattened(truth, 0.8) + [0.05, -0.03, 0.2]).ravel()
    analytic = sr._robust_jacobian(x, *arguments)
    numeric = np.empty_like(analytic)
    for k in range(x.size):
        step = np.zeros_like(x)
        step[k] = 1e-6
        numeric[:, k] = (sr._robust_residuals(x + step, *arguments) - sr._robust_residuals(x - step, *arguments)) / 2e-6
    assert analytic.shape == (2 * len(seen) + 4 * NUM_BONES, 3 * NUM_JOINTS)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-5 * np.abs(numeric).max())


@pytest.mark.parametrize("seed", range(6))
def test_the_solver_reaches_minpacks_minimum_of_the_robust_loss(seed):
    """The compiled Levenberg–Marquardt against SciPy's MINPACK (``least_squares(method="lm")``) run to convergence on
    the same residuals: a flattened, misplaced start, noisy 2D, a joint missing and a wrist far off (the Cauchy
    loss's tail). Both must end at the same cost and the same joints; the pipeline's cap (30 evaluations) must get
    within 1 % of that cost."""
    from scipy.optimize import least_squares

    from diverfollow.perception import shape_refinement as sr

    rng = np.random.default_rng(seed)
    truth, pixels = scene(seed, 4.0 + seed)
    pixels += rng.normal(0.0, 1.0, pixels.shape)
    pixels[7] = np.nan
    pixels[15] += [30.0, 20.0]
    seen = np.flatnonzero(np.all(np.isfinite(pixels), axis=1)).astype(np.int64)
    lifted = flattened(truth, 0.8) - truth[0]
    bones = lifted[1:] - lifted[list(PARENTS[1:])]
    arguments = (seen, np.ascontiguousarray(pixels[seen]), np.ones(len(seen)), bone_lengths(truth),
                 bones / np.linalg.norm(bones, axis=1)[:, None], np.array([CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy]),
                 np.array([2.0, 0.01, 0.15]), 1.0)  # fmt: skip
    start = (flattened(truth, 0.8) + [0.05, -0.03, 0.15]).ravel()

    def cost(x: np.ndarray) -> float:
        return float(0.5 * np.sum(sr._robust_residuals(x, *arguments) ** 2))

    reference = least_squares(sr._robust_residuals, start, jac=sr._robust_jacobian, args=arguments, method="lm",
                              ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=5000).x  # fmt: skip
    converged = sr._levenberg_marquardt(start, *arguments, 1000)
    capped = sr._levenberg_marquardt(start, *arguments, RefinementConfig().max_evaluations)
    assert cost(converged) == pytest.approx(cost(reference), rel=1e-6)
    np.testing.assert_allclose(converged, reference, atol=1e-3)  # within a millimetre
    assert cost(capped) <= 1.01 * cost(reference) and cost(capped) < 0.5 * cost(start)


def test_refinement_flags_a_fit_that_misses_the_bones():
    truth, pixels = scene(5, 5.0)
    strict = RefinementConfig(max_evaluations=1, max_bone_error_m=1e-6)
    fitted = refine_shape(flattened(truth, 0.3) + [0.0, 0.0, 1.0], pixels, bone_lengths(truth), truth - truth[0],
                          CAMERA, strict)  # fmt: skip
    assert not fitted.valid and fitted.reason.startswith("bones")


def test_refinement_rejects_bad_input():
    truth, pixels = scene(2, 5.0)
    bones, lifted = bone_lengths(truth), truth - truth[0]
    with pytest.raises(ValueError, match="initial_camera must have shape"):
        refine_shape(truth[:10], pixels, bones, lifted, CAMERA)
    with pytest.raises(ValueError, match="initial_camera must be finite"):
        refine_shape(np.full((16, 3), np.nan), pixels, bones, lifted, CAMERA)
    with pytest.raises(ValueError, match="diver_bone_lengths_m must have shape"):
        refine_shape(truth, pixels, bones[:8], lifted, CAMERA)
    with pytest.raises(ValueError, match="diver_bone_lengths_m must be positive"):
        refine_shape(truth, pixels, -bones, lifted, CAMERA)
    few = np.full((16, 2), np.nan)
    few[:2] = pixels[:2]
    with pytest.raises(ValueError, match="at least 3 detected joints, got 2"):
        refine_shape(truth, few, bones, lifted, CAMERA)
    with pytest.raises(ValueError, match="pixel_sigma_limbs must be a positive number"):
        RefinementConfig(pixel_sigma_limbs=0.0)
    with pytest.raises(ValueError, match="pixel_sigma_floor_px must be a positive number"):
        RefinementConfig(pixel_sigma_floor_px=float("nan"))
    with pytest.raises(ValueError, match="max_evaluations must be an integer"):
        RefinementConfig(max_evaluations=2.5)  # type: ignore[arg-type]


class _Lifter:
    """A stand-in lifter that returns a fixed flattened shape and the detections as its refined 2D."""

    out_features = 5

    def __init__(self, shape: np.ndarray) -> None:
        self.shape = shape

    def reset(self) -> None:
        pass

    def push(self, keypoints_2d_normalised):
        from diverfollow.perception.streaming import StreamingOutput

        pose = np.concatenate([self.shape, np.asarray(keypoints_2d_normalised)], axis=1)
        return StreamingOutput(pose, False, 0, 0)


def test_pipeline_refines_only_when_asked_and_needs_the_bones():
    truth, pixels = scene(7, 3.0)
    lifted = flattened(truth, 0.7) - truth[0]
    with pytest.raises(ValueError, match="shape_refinement must be one of"):
        PerceptionPipeline(_Lifter(lifted), CAMERA, limb_lengths(truth), shape_refinement="magic")
    paper = PerceptionPipeline(_Lifter(lifted), CAMERA, limb_lengths(truth))
    refined = PerceptionPipeline(_Lifter(lifted), CAMERA, limb_lengths(truth), shape_refinement="bones",
                                 bone_lengths_m=bone_lengths(truth))  # fmt: skip
    paper_step, refined_step = paper.push(pixels, 0.1), refined.push(pixels, 0.1)
    paper_error = np.linalg.norm(paper_step.solution.pnp.translation - truth[SPINE])
    refined_error = np.linalg.norm(refined_step.solution.pnp.translation - truth[SPINE])
    assert refined_error < 0.5 * paper_error
    assert refined_step.solution.scale == pytest.approx(paper_step.solution.scale)  # the lifter's scale, judged as ever
    # The pose is the fitted joints' own torso frame: the body-frame joints put back by it are the fit's joints.
    pose = refined_step.solution.pnp
    placed = paper_step.solution.joints_body @ paper_step.solution.pnp.rotation.T + paper_step.solution.pnp.translation
    fitted = refine_shape(placed, pixels, bone_lengths(truth), lifted, CAMERA)
    np.testing.assert_allclose(refined_step.solution.joints_body @ pose.rotation.T + pose.translation,
                               fitted.joints_camera, atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(pose.translation, fitted.joints_camera[SPINE], atol=1e-9)
    np.testing.assert_allclose(pose.rotation.T @ pose.rotation, np.eye(3), atol=1e-12)
    assert pose.inliers.all() and pose.reprojection_rms_px == pytest.approx(fitted.reprojection_rms_px)
    # PnP's next seed and jump reference is its own solution of this frame, not the refined pose.
    seed, _ = refined._previous
    np.testing.assert_allclose(seed.translation, paper_step.solution.pnp.translation, atol=1e-12)
    assert np.linalg.norm(seed.translation - pose.translation) > 1e-3
    unmeasured = PerceptionPipeline(_Lifter(lifted), CAMERA, limb_lengths(truth), shape_refinement="bones")
    with pytest.raises(ValueError, match="needs the diver's bone lengths"):
        unmeasured.push(pixels, 0.1)
    unmeasured.reset(bone_lengths_m=bone_lengths(truth))
    assert np.linalg.norm(unmeasured.push(pixels, 0.1).solution.pnp.translation - truth[SPINE]) == pytest.approx(
        refined_error, abs=1e-9
    )
    with pytest.raises(ValueError, match="bone_lengths_m must be 15 positive lengths"):
        unmeasured.reset(bone_lengths_m=np.ones(8))
