"""Pixels-Per-Area (PPA): the objective, its exact gradient, and the Local_VP optimizer step.

Patches j have centres c_j and unit outward normals n_j (world frame, metres). The camera sits
at p and, by the look-at simplification of the paper's appendix, always aims at the actor's
look-at point l, so its optical axis is n_d = (l - p) / |l - p| and the objective is a function
of p alone. With v_j = p - c_j (patch to camera) and d_j = |v_j|, the objectives are the mean
over the patches, weighted by their areas, of:

- ``abs-cos``:        |a_j| / d_j,            a_j = n_d . n_j   (the paper's released code)
- ``front-cos``:      max(0, -a_j) / d_j      (a back-facing patch gives no pixels)
- ``pixel-density``:  f^2 max(0, v_j . n_j) / d_j^3 = f^2 cos(b_j) / d_j^2, b_j the angle between
  n_j and the ray from the patch to the camera: the exact pixels per unit area of a small patch
  near the optical axis (f: focal length in pixels).

Gradients (derived in docs/planning.md, checked against central differences in the tests).
With dn_d/dp = -(I - n_d n_d^T) / r, r = |l - p|, and g(a) the cos term above:

    d/dp [g(a_j) / d_j] = -g'(a_j) (n_j - a_j n_d) / (r d_j)  -  g(a_j) v_j / d_j^3
    d/dp [(v_j . n_j) / d_j^3] = (n_j d_j^2 - 3 (v_j . n_j) v_j) / d_j^5

The paper's eq. 5, -(n_d . n_j) v_j / d_j^3, is the second term alone: the partial derivative
with n_d held fixed, which is not the derivative of the look-at objective. The released code's
other Jacobian, (n_j d_j^2 - 2 (v_j . n_j) v_j) / d_j^4, is the gradient of (v_j . n_j) / d_j^2,
a per-patch-ray cosine over distance that none of these objectives is.

The kernels are compiled with numba: the cuboid has 5 patches, so a numpy evaluation costs
tens of microseconds of call overhead alone, and one planning step takes several evaluations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum, IntEnum

import numba
import numpy as np

from ppacap.planning.models import Patches


class Objective(str, Enum):
    """Which per-patch PPA term the planner maximizes (module docstring)."""

    ABS_COS = "abs-cos"
    FRONT_COS = "front-cos"
    PIXEL_DENSITY = "pixel-density"

    @property
    def code(self) -> int:
        return _OBJECTIVE_CODES[self]


_OBJECTIVE_CODES = {Objective.ABS_COS: 0, Objective.FRONT_COS: 1, Objective.PIXEL_DENSITY: 2}


class StopReason(IntEnum):
    """Why the optimizer's sub-steps ended."""

    BUDGET = 0
    """The step budget T is used."""
    CONVERGED = 1
    """No sub-step of at least the minimum length improves the objective."""
    STATIONARY = 2
    """The projected gradient vanishes (a constrained or unconstrained maximum)."""
    MAX_EVALUATIONS = 3
    """The evaluation limit was reached."""


ACTIVE_SAFETY = 1
ACTIVE_ALTITUDE = 2
"""Bits of ``StepResult.active``: the constraint bounded a sub-step's direction or end point."""


@numba.njit(cache=True, fastmath=False)
def _value_grad(p, centres, normals, weights, look_at, kind, scale):  # pragma: no cover - compiled
    n = centres.shape[0]
    ux, uy, uz = look_at[0] - p[0], look_at[1] - p[1], look_at[2] - p[2]
    r = math.sqrt(ux * ux + uy * uy + uz * uz)
    grad = np.zeros(3)
    if n == 0 or (kind < 2 and r == 0.0):
        return 0.0, grad
    ndx, ndy, ndz = (ux / r, uy / r, uz / r) if r > 0.0 else (0.0, 0.0, 0.0)
    value = 0.0
    total = 0.0
    mx = my = mz = 0.0
    gx = gy = gz = 0.0
    for j in range(n):
        vx, vy, vz = p[0] - centres[j, 0], p[1] - centres[j, 1], p[2] - centres[j, 2]
        d2 = vx * vx + vy * vy + vz * vz
        weight = weights[j]
        total += weight
        if d2 == 0.0:
            continue
        w_over_d = weight / math.sqrt(d2)
        nx, ny, nz = normals[j, 0], normals[j, 1], normals[j, 2]
        if kind < 2:
            a = nx * ndx + ny * ndy + nz * ndz
            if kind == 0:
                g = abs(a)
                slope = 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)
            else:
                g = -a if a < 0.0 else 0.0
                slope = -1.0 if a < 0.0 else 0.0
            value += g * w_over_d
            w = slope * w_over_d
            mx += w * nx
            my += w * ny
            mz += w * nz
            w3 = g * w_over_d / d2
            gx -= w3 * vx
            gy -= w3 * vy
            gz -= w3 * vz
        else:
            vn = vx * nx + vy * ny + vz * nz
            if vn > 0.0:
                w_over_d3 = w_over_d / d2
                value += vn * w_over_d3
                w5 = 3.0 * vn * w_over_d3 / d2
                gx += nx * w_over_d3 - w5 * vx
                gy += ny * w_over_d3 - w5 * vy
                gz += nz * w_over_d3 - w5 * vz
    if kind < 2:
        dm = ndx * mx + ndy * my + ndz * mz
        gx -= (mx - dm * ndx) / r
        gy -= (my - dm * ndy) / r
        gz -= (mz - dm * ndz) / r
    if total <= 0.0:
        return 0.0, grad
    k = scale / total
    grad[0], grad[1], grad[2] = gx * k, gy * k, gz * k
    return value * k, grad


@numba.njit(cache=True)
def _retract(q, anchor, radius, min_z):  # pragma: no cover - compiled
    """Push q out of the safety sphere and up to the floor; True when the result is feasible."""
    for _ in range(3):
        ex, ey, ez = q[0] - anchor[0], q[1] - anchor[1], q[2] - anchor[2]
        de = math.sqrt(ex * ex + ey * ey + ez * ez)
        if de < radius:
            if de == 0.0:
                return False
            s = radius / de
            q[0], q[1], q[2] = anchor[0] + ex * s, anchor[1] + ey * s, anchor[2] + ez * s
        q[2] = max(q[2], min_z)
    ex, ey, ez = q[0] - anchor[0], q[1] - anchor[1], q[2] - anchor[2]
    return math.sqrt(ex * ex + ey * ey + ez * ez) >= radius * (1.0 - 1e-12) and q[2] >= min_z - 1e-12


@numba.njit(cache=True)
def _tangent(g, p, anchor, radius, min_z):  # pragma: no cover - compiled
    """The gradient with the components that would cross an active constraint removed."""
    d = g.copy()
    active = 0
    ex, ey, ez = p[0] - anchor[0], p[1] - anchor[1], p[2] - anchor[2]
    e2 = ex * ex + ey * ey + ez * ez
    on_sphere = e2 > 0.0 and math.sqrt(e2) <= radius * (1.0 + 1e-9)
    at_floor = p[2] <= min_z + 1e-9
    for _ in range(2):
        if on_sphere:
            de = d[0] * ex + d[1] * ey + d[2] * ez
            if de < 0.0:
                d[0] -= de * ex / e2
                d[1] -= de * ey / e2
                d[2] -= de * ez / e2
                active |= 1
        if at_floor and d[2] < 0.0:
            d[2] = 0.0
            active |= 2
    if on_sphere and at_floor and d[0] * ex + d[1] * ey + d[2] * ez < -1e-15:
        # Both active and still pointing inward: slide along the horizontal circle only.
        h2 = ex * ex + ey * ey
        if h2 == 0.0:
            d[:] = 0.0
        else:
            dh = (d[0] * ex + d[1] * ey) / h2
            d[0] -= dh * ex
            d[1] -= dh * ey
            d[2] = 0.0
    return d, active


@numba.njit(cache=True)
def _local_vp(
    p0, centres, normals, weights, look_at, kind, scale, anchor, radius, min_z, max_step, min_sub_step, max_evaluations
):  # pragma: no cover - compiled
    p = p0.copy()
    f, g = _value_grad(p, centres, normals, weights, look_at, kind, scale)
    f0 = f
    evaluations = 1
    used = 0.0
    length = max_step
    active = 0
    reason = 3
    while evaluations < max_evaluations:
        remaining = max_step - used
        if remaining < 0.5 * min_sub_step:
            reason = 0
            break
        d, bits = _tangent(g, p, anchor, radius, min_z)
        norm = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        if norm <= 1e-300 or norm <= 1e-12 * (abs(f) + 1e-300):
            reason = 2
            break
        length = min(length, remaining)
        q = p + d * (length / norm)
        ok = _retract(q, anchor, radius, min_z)
        if ok:
            dx, dy, dz = q[0] - p0[0], q[1] - p0[1], q[2] - p0[2]
            ok = math.sqrt(dx * dx + dy * dy + dz * dz) <= max_step
        if ok:
            fq, gq = _value_grad(q, centres, normals, weights, look_at, kind, scale)
            evaluations += 1
            predicted = g[0] * (q[0] - p[0]) + g[1] * (q[1] - p[1]) + g[2] * (q[2] - p[2])
            ok = fq > f and fq - f >= 0.5 * predicted
        if ok:
            sx, sy, sz = q[0] - p[0], q[1] - p[1], q[2] - p[2]
            used += math.sqrt(sx * sx + sy * sy + sz * sz)
            p, f, g = q, fq, gq
            active |= bits
            length *= 2.0
        else:
            length *= 0.5
            if length < min_sub_step:
                reason = 1
                break
    ex, ey, ez = p[0] - anchor[0], p[1] - anchor[1], p[2] - anchor[2]
    if math.sqrt(ex * ex + ey * ey + ez * ez) <= radius * (1.0 + 1e-9):
        active |= 1
    if p[2] <= min_z + 1e-9:
        active |= 2
    return p, f0, f, evaluations, active, reason


def objective_scale(objective: Objective, focal_px: float) -> float:
    """The constant factor of an objective: f^2 for the pixel density, 1 for the cosines."""
    return focal_px * focal_px if objective is Objective.PIXEL_DENSITY else 1.0


def _kernel_arrays(patches: Patches) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (
        np.ascontiguousarray(patches.centres_m, dtype=np.float64),
        np.ascontiguousarray(patches.normals, dtype=np.float64),
        np.ascontiguousarray(patches.areas_m2, dtype=np.float64),
    )


def ppa_value_and_gradient(
    drone_m: np.ndarray, patches: Patches, *, look_at_m: np.ndarray, objective: Objective, focal_px: float = 1.0
) -> tuple[float, np.ndarray]:
    """Area-weighted mean PPA of the patches seen from camera position (3,), and its gradient (3,).

    Patches at exactly the camera position contribute nothing; zero patches give (0, 0).
    """
    return _value_grad(
        np.ascontiguousarray(drone_m, dtype=np.float64),
        *_kernel_arrays(patches),
        np.ascontiguousarray(look_at_m, dtype=np.float64),
        objective.code,
        objective_scale(objective, focal_px),
    )


def ppa_values(drones_m: np.ndarray, patches: Patches, *, look_at_m: np.ndarray, objective: Objective, focal_px: float = 1.0) -> np.ndarray:
    """Area-weighted mean PPA (K,) from each of K camera positions (K, 3)."""
    arrays = _kernel_arrays(patches)
    look_at = np.ascontiguousarray(look_at_m, dtype=np.float64)
    scale = objective_scale(objective, focal_px)
    drones = np.ascontiguousarray(drones_m, dtype=np.float64).reshape(-1, 3)
    return np.array([_value_grad(p, *arrays, look_at, objective.code, scale)[0] for p in drones])


@dataclass(frozen=True)
class StepResult:
    """One Local_VP step: where the optimizer's sub-steps ended and why."""

    position_m: np.ndarray
    value_before: float
    value_after: float
    evaluations: int
    active: int
    """ACTIVE_SAFETY | ACTIVE_ALTITUDE bits; the step bound is active when ``reason`` is BUDGET."""
    reason: StopReason


def local_vp_step(
    drone_m: np.ndarray,
    patches: Patches,
    *,
    look_at_m: np.ndarray,
    anchor_m: np.ndarray,
    safe_radius_m: float,
    min_altitude_m: float,
    max_step_m: float,
    min_sub_step_m: float,
    objective: Objective,
    focal_px: float = 1.0,
    max_evaluations: int = 64,
) -> StepResult:
    """Projected gradient ascent of the mean PPA from a feasible camera position.

    Sub-steps follow the gradient, with the inward component removed on the safety sphere
    (centred at ``anchor_m``) and the downward one at the altitude floor, and end points pushed
    back onto them. A sub-step is kept when it gains at least half of what the gradient
    predicts; then the next one doubles, else it halves. The sub-steps stop when their lengths
    add up to ``max_step_m`` (so the displacement never exceeds it), when a sub-step shorter
    than ``min_sub_step_m`` would be needed, or at a stationary point. Adapting the length keeps
    the path on the gradient flow with far fewer evaluations than fixed sub-steps.
    """
    p, before, after, evaluations, active, reason = _local_vp(
        np.ascontiguousarray(drone_m, dtype=np.float64),
        *_kernel_arrays(patches),
        np.ascontiguousarray(look_at_m, dtype=np.float64),
        objective.code,
        objective_scale(objective, focal_px),
        np.ascontiguousarray(anchor_m, dtype=np.float64),
        float(safe_radius_m),
        float(min_altitude_m),
        float(max_step_m),
        float(min_sub_step_m),
        int(max_evaluations),
    )
    return StepResult(p, float(before), float(after), int(evaluations), int(active), StopReason(int(reason)))
