"""Heading MLP accuracy by view class, on held-out simulated keypoints, for two weight files.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. The examples come
from ``simulate_keypoints`` with a seed training never uses, with train-heading's noise and
dropout and no left/right swaps unless --swap-rate gives their rate. Each model is fed
the same examples two ways: ``in-image`` flags (a keypoint inside the image enters with its
position, what any detector delivers; the inputs of format /2) and ``unoccluded`` flags (only
keypoints the ray cast sees, hidden ones at zero: the truth detector's ``visible``, the inputs of
format /1). View classes by the true heading relative to the line of sight: back |theta| < 45
degrees (the actor faces away), front |theta| > 135, side in between. Names:
``heading-<model>-<flags>-<view>-<mae|median>`` in degrees, and ``...-count``.

    python benchmarks/heading.py --old OLD.npz [--new NEW.npz] [--samples 12000] [--seed 1000]

The old weights of format /1 are read as arrays (HeadingModel.load refuses them), e.g.
``git show <commit>:ppacap/perception/heading_mlp.npz > old.npz``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ppacap.perception.heading import HeadingModel, SimulatedKeypoints, TrainHeadingParams, feature_array, gives_heading, simulate_keypoints

VIEWS = {"front": (135.0, 180.1), "side": (45.0, 135.0), "back": (0.0, 45.0)}


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 4), "unit": unit}))


def arrays_model(path: Path) -> HeadingModel:
    """Weights of any format, read as arrays (the layer shapes are the same in /1 and /2)."""
    with np.load(path, allow_pickle=False) as data:
        return HeadingModel(tuple((data[f"w{i}"].astype(np.float64), data[f"b{i}"].astype(np.float64)) for i in range(3)), {})


def inputs(examples: SimulatedKeypoints, flags_name: str) -> tuple[np.ndarray, np.ndarray]:
    """Features for one way of flagging, and which examples give a heading with it."""
    flags = examples.placed if flags_name == "in-image" else examples.placed & examples.unoccluded
    return feature_array(examples.uv_px, flags, examples.boxes_px), gives_heading(flags)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", type=Path, required=True, help="weights to compare with (any format)")
    parser.add_argument("--new", type=Path, default=None, help="weights (default: the shipped ones)")
    parser.add_argument("--samples", type=int, default=12000)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--swap-rate", type=float, default=0.0)
    args = parser.parse_args()
    params = TrainHeadingParams(samples=args.samples, shapes=4, poses_per_shape=100, swap_rate=args.swap_rate, seed=args.seed)
    examples = simulate_keypoints(params)
    theta = np.degrees(np.abs(examples.heading_rad))
    models = {"old": arrays_model(args.old), "new": HeadingModel.load(args.new)}
    for model_name, model in models.items():
        for flags_name in ("unoccluded", "in-image"):
            x, usable = inputs(examples, flags_name)
            error = np.degrees(np.abs(np.angle(np.exp(1j * (model.relative_heading(x) - examples.heading_rad)))))
            for view, (low, high) in VIEWS.items():
                chosen = usable & (theta >= low) & (theta < high)
                name = f"heading-{model_name}-{flags_name}-{view}"
                emit(f"{name}-mae", float(error[chosen].mean()), "deg")
                emit(f"{name}-median", float(np.median(error[chosen])), "deg")
                emit(f"{name}-count", float(chosen.sum()), "examples")


if __name__ == "__main__":
    main()
