"""The PPA objectives: values from first principles, gradients against central differences."""

from __future__ import annotations

import numpy as np
import pytest

from ppacap.planning.models import ActorPose, Patches, cuboid_patches
from ppacap.planning.ppa import Objective, StopReason, local_vp_step, ppa_value_and_gradient, ppa_values

LOOK_AT = np.array([0.0, 0.0, 0.9])


def _random_patches(rng: np.random.Generator, count: int) -> Patches:
    normals = rng.normal(size=(count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    centres = LOOK_AT + rng.normal(scale=0.4, size=(count, 3))
    return Patches(centres, normals, rng.uniform(0.01, 0.5, count))


def _random_drone(rng: np.random.Generator) -> np.ndarray:
    direction = rng.normal(size=3)
    direction[2] = abs(direction[2])
    return LOOK_AT + rng.uniform(2.0, 10.0) * direction / np.linalg.norm(direction)


def _reference(drone: np.ndarray, patches: Patches, objective: Objective, focal_px: float) -> float:
    """The objective written out from its definition, one patch at a time."""
    total = 0.0
    axis = (LOOK_AT - drone) / np.linalg.norm(LOOK_AT - drone)
    for centre, normal, area in zip(patches.centres_m, patches.normals, patches.areas_m2):
        to_camera = drone - centre
        d = np.linalg.norm(to_camera)
        if objective is Objective.PIXEL_DENSITY:
            cos_b = max(float(to_camera @ normal) / d, 0.0)
            total += area * focal_px**2 * cos_b / d**2
        else:
            cos_alpha = float(axis @ normal)
            term = abs(cos_alpha) if objective is Objective.ABS_COS else max(-cos_alpha, 0.0)
            total += area * term / d
    return total / patches.areas_m2.sum()


@pytest.mark.parametrize("objective", list(Objective))
def test_values_match_the_definitions(objective):
    rng = np.random.default_rng(1)
    for _ in range(20):
        patches = _random_patches(rng, 7)
        drone = _random_drone(rng)
        value, _ = ppa_value_and_gradient(drone, patches, look_at_m=LOOK_AT, objective=objective, focal_px=600.0)
        assert value == pytest.approx(_reference(drone, patches, objective, 600.0), rel=1e-12)


@pytest.mark.parametrize("objective", list(Objective))
def test_gradients_agree_with_central_differences(objective):
    rng = np.random.default_rng(2)
    checked = 0
    while checked < 200:
        patches = _random_patches(rng, int(rng.integers(1, 40)))
        drone = _random_drone(rng)
        axis = (LOOK_AT - drone) / np.linalg.norm(LOOK_AT - drone)
        kinks = (
            np.abs(patches.normals @ axis)
            if objective is not Objective.PIXEL_DENSITY
            else np.abs(np.einsum("ij,ij->i", drone - patches.centres_m, patches.normals))
        )
        if kinks.min() < 1e-3:  # central differences straddling max(0, .) or |.| are not a derivative
            continue
        _value, gradient = ppa_value_and_gradient(drone, patches, look_at_m=LOOK_AT, objective=objective, focal_px=500.0)
        h = 1e-5
        numeric = np.array(
            [
                (
                    ppa_value_and_gradient(drone + h * e, patches, look_at_m=LOOK_AT, objective=objective, focal_px=500.0)[0]
                    - ppa_value_and_gradient(drone - h * e, patches, look_at_m=LOOK_AT, objective=objective, focal_px=500.0)[0]
                )
                / (2 * h)
                for e in np.eye(3)
            ]
        )
        if np.linalg.norm(gradient) == 0:
            assert np.linalg.norm(numeric) < 1e-12
        else:
            assert np.linalg.norm(gradient - numeric) / np.linalg.norm(gradient) < 1e-6
        checked += 1


def test_pixel_density_is_the_projected_pixel_area_of_a_small_patch():
    """f^2 cos(b) / d^2: project a 1 cm square through a pinhole and count its image area."""
    focal = 600.0
    rng = np.random.default_rng(3)
    for _ in range(10):
        distance = rng.uniform(2.0, 8.0)
        tilt = rng.uniform(0.0, 1.2)
        normal = np.array([0.0, np.sin(tilt), -np.cos(tilt)])  # camera at the origin looking along +z
        centre = np.array([0.0, 0.0, distance])
        u = np.cross(normal, [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(normal, u)
        side = 0.01
        corners = centre + side / 2 * np.array([u + w, u - w, -u - w, -u + w])
        image = focal * corners[:, :2] / corners[:, 2:]
        x, y = image[:, 0], image[:, 1]
        pixels = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
        patch = Patches(centre[None], normal[None], np.array([side * side]))
        density = ppa_values(np.zeros((1, 3)), patch, look_at_m=centre, objective=Objective.PIXEL_DENSITY, focal_px=focal)[0]
        assert density * side * side == pytest.approx(pixels, rel=1e-3)


def test_the_papers_fixed_axis_jacobian_is_not_the_look_at_gradient():
    """Eq. 5, -(n_d . n_j) v / d^3, holds n_d fixed; with the camera aimed at the actor it is off."""
    rng = np.random.default_rng(4)
    patches = _random_patches(rng, 10)
    drone = np.array([5.0, 2.0, 2.5])
    axis = (LOOK_AT - drone) / np.linalg.norm(LOOK_AT - drone)
    v = drone - patches.centres_m
    d = np.linalg.norm(v, axis=1)
    a = patches.normals @ axis
    eq5 = -((patches.areas_m2 * np.abs(a))[:, None] * v / d[:, None] ** 3).sum(0) / patches.areas_m2.sum()
    _, exact = ppa_value_and_gradient(drone, patches, look_at_m=LOOK_AT, objective=Objective.ABS_COS)
    assert np.linalg.norm(eq5 - exact) / np.linalg.norm(exact) > 0.05


def test_degenerate_inputs_give_zero_not_nan():
    empty = Patches.empty()
    value, gradient = ppa_value_and_gradient(np.ones(3), empty, look_at_m=LOOK_AT, objective=Objective.FRONT_COS)
    assert value == 0.0 and np.all(gradient == 0)
    patch = Patches(np.array([[1.0, 1.0, 1.0]]), np.array([[0.0, 0.0, 1.0]]), np.array([1.0]))
    for objective in Objective:
        value, gradient = ppa_value_and_gradient(np.ones(3), patch, look_at_m=LOOK_AT, objective=objective)
        assert np.isfinite(value) and np.all(np.isfinite(gradient))
    value, gradient = ppa_value_and_gradient(LOOK_AT, patch, look_at_m=LOOK_AT, objective=Objective.ABS_COS)
    assert value == 0.0 and np.all(gradient == 0)


def test_local_vp_step_improves_and_respects_the_budget():
    pose = ActorPose(0.0, 0.0, 0.3, height_m=1.7)
    patches = cuboid_patches(pose)
    rng = np.random.default_rng(5)
    for _ in range(50):
        drone = pose.ground_m + rng.uniform(8.0, 12.0) * np.array([np.cos(a := rng.uniform(-3, 3)), np.sin(a), 0.3])
        for objective in Objective:
            step = local_vp_step(
                drone, patches, look_at_m=pose.look_at_m, anchor_m=pose.ground_m, safe_radius_m=8.0,
                min_altitude_m=1.0, max_step_m=1.0, min_sub_step_m=0.02, objective=objective, focal_px=600.0,
            )  # fmt: skip
            assert step.value_after >= step.value_before
            assert np.linalg.norm(step.position_m - drone) <= 1.0 + 1e-12
            assert np.linalg.norm(step.position_m - pose.ground_m) >= 8.0 * (1 - 1e-12)
            assert step.position_m[2] >= 1.0 - 1e-12
            assert step.reason in StopReason


def test_cuboid_faces_follow_the_heading():
    pose = ActorPose(2.0, -1.0, np.pi / 2, height_m=1.6)
    patches = cuboid_patches(pose)
    np.testing.assert_allclose(patches.normals[0], [0.0, 1.0, 0.0], atol=1e-12)  # front faces +y
    np.testing.assert_allclose(patches.normals[4], [0.0, 0.0, 1.0])
    assert patches.centres_m[4][2] == pytest.approx(1.6)
    assert len(patches) == 5 and np.all(patches.centres_m[:4, 2] == pytest.approx(0.8))
